"""Window-pair batches for pretraining: deterministic data order, directions and Delta sources.

Everything a step draws is a pure function of ``(seed, step)``, so a resumed run sees exactly the
batches the uninterrupted run would have seen, whatever the number of DDP ranks:

* **data order**: epoch ``e`` visits the training windows in ``permutation(seed, e)``; global batch
  ``s`` is positions ``[s*G, (s+1)*G)`` of the concatenated epochs (G = global batch size); rank
  ``r`` of ``W`` takes its contiguous slice of ``G / W`` windows.
* **direction**: window ``j`` of the global batch predicts the left hand (target L, source R) when
  ``(j + s)`` is even and the right hand otherwise, so both directions alternate with shared
  parameters and every step is balanced.
* **Delta source** (the temporally shifted within-session source of L_sync), one of two samplers
  (``delta_source`` in the train settings):

  - ``independent`` (the default; what every run before it drew): for each window, a window of
    the *same session* whose end frame is at least ``min_shift`` frames away, uniformly among
    those, drawn per step independently of the batch; it costs one more encoder pass per window
    (the encoder runs over 3B windows). If the session has none (too short), the window of that
    session farthest in time is used and counted in :attr:`PairBatch.delta_fallback`.
  - ``batch_partner`` ("no wasted work"): each epoch visits the training windows as shuffled
    *pairs* of windows of the same session whose end frames are at least ``min_shift`` apart (a
    random maximal matching per session, :func:`session_pairs`); both members of a pair sit next
    to each other in the batch with the same direction, and each one's Delta source is its
    partner's synchronized (+) source, which the step encodes anyway, so the encoder runs over
    2B windows instead of 3B. The constraint is the same (same session, >= ``min_shift`` away,
    the source hand of the same direction); what changes is the *distribution*: the Delta source
    is drawn jointly with the batch (it is another window of the same step, the relation is
    symmetric, and it is fixed for the epoch instead of redrawn per step) rather than uniformly
    and independently. Windows the matching leaves unpaired (a session with an odd number of
    windows, or windows with no partner far enough away) are *fillers*: their Delta source is
    drawn as in ``independent`` and encoded separately (:attr:`PairBatch.partner` = -1, counted
    in :attr:`PairBatch.delta_unpaired`; a farthest-window fallback also in ``delta_fallback``).
    Epoch ``e``'s order is a pure function of (seed, e): pairs (and filler couples) occupy even
    global positions (an odd epoch length puts its one leftover filler last in even epochs and
    first in odd epochs, so the parity never shifts), so with an even per-rank batch no pair is
    ever split between steps or ranks. Directions are assigned per pair: position ``j`` of
    global batch ``s`` predicts the left hand when ``(j // 2 + s)`` is even.

Shapes: G global batch, B = G / W per-rank batch, T frames, C taxels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from biview_touch_ros.train.config import DELTA_SOURCES  # the samplers below (see the module docstring)

__all__ = ["DELTA_SOURCES", "PairBatch", "WindowPairSampler", "gather_windows", "session_pairs", "shifted_partner",
           "step_rng"]

# stream ids mixed into the per-step seeds so different uses never share a random stream
STREAM_ORDER, STREAM_DELTA, STREAM_MASK, STREAM_PERM, STREAM_TORCH, STREAM_PAIRS = 1, 2, 3, 4, 5, 6


def step_rng(seed: int, step: int, stream: int, rank: int = 0) -> np.random.Generator:
    """Independent numpy generator for one (seed, step, stream, rank)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(stream), int(step), int(rank)]))


def step_seed(seed: int, step: int, stream: int, rank: int = 0) -> int:
    """A 63-bit integer seed for torch generators, derived like :func:`step_rng`."""
    return int(step_rng(seed, step, stream, rank).integers(0, 2**63 - 1))


@dataclass(frozen=True)
class PairBatch:
    """One rank's share of a global batch.

    Attributes:
        step: optimizer step the batch belongs to.
        index: (B,) int64 cache window indices (the synchronized pair: target and + source).
        hand_t: (B,) int64 target hand, 0 = left, 1 = right (source hand = 1 - hand_t).
        shifted: (B,) int64 cache window indices of the Delta source (same session, shifted); with
            ``batch_partner`` the partner's window for paired samples.
        delta_fallback: how many of the B Delta sources fell back to the farthest window.
        partner: ``batch_partner`` only: (B,) int64 position (in this rank's batch) of the sample
            whose + source is this sample's Delta source, or -1 for an unpaired filler (its Delta
            source ``shifted`` is encoded separately); None with ``independent``.
        delta_unpaired: how many of the B samples are unpaired fillers (0 with ``independent``,
            where every Delta source is encoded separately).
    """

    step: int
    index: np.ndarray
    hand_t: np.ndarray
    shifted: np.ndarray
    delta_fallback: int
    partner: np.ndarray | None = None
    delta_unpaired: int = 0


def shifted_partner(
    index: np.ndarray,
    session_of: np.ndarray,
    frame_end: np.ndarray,
    min_shift: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Delta-source window for each of ``index`` (uniform among same-session windows >= ``min_shift`` away).

    Args:
        index: (B,) window indices into the cache.
        session_of: (N,) session code per cache window.
        frame_end: (N,) end-frame index of each window within its session's frame stream.
        min_shift: minimum |frame_end difference| in frames.
        rng: random source.

    Returns:
        ((B,) partner indices, (B,) bool fallback flags).
    """
    index = np.asarray(index, dtype=np.int64)
    out = np.empty_like(index)
    fallback = np.zeros(index.shape, dtype=bool)
    sess = session_of[index]
    for s in np.unique(sess):
        members = np.nonzero(session_of == s)[0]
        order = np.argsort(frame_end[members], kind="mergesort")
        members, frames = members[order], frame_end[members][order]
        rows = np.nonzero(sess == s)[0]
        f = frame_end[index[rows]]
        lo = np.searchsorted(frames, f - min_shift, side="right")  # [0, lo): frames <= f - min_shift
        hi = np.searchsorted(frames, f + min_shift, side="left")  # [hi, n): frames >= f + min_shift
        n_valid = lo + (len(frames) - hi)
        u = np.floor(rng.random(len(rows)) * np.maximum(n_valid, 1)).astype(np.int64)
        pick = np.where(u < lo, u, hi + (u - lo))
        none = n_valid == 0
        if none.any():
            far = np.where(np.abs(frames[0] - f) >= np.abs(frames[-1] - f), 0, len(frames) - 1)
            pick = np.where(none, far, pick)
            fallback[rows[none]] = True
        out[rows] = members[np.clip(pick, 0, len(frames) - 1)]
    return out, fallback


def session_pairs(
    windows: np.ndarray,
    session_of: np.ndarray,
    frame_end: np.ndarray,
    min_shift: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """A random maximal matching of ``windows`` into same-session pairs >= ``min_shift`` frames apart.

    Per session (in sorted session order), greedily: the unmatched window with the fewest unmatched
    valid partners left (ties broken at random) is matched with one of them chosen uniformly; this
    "hardest first" rule leaves unmatched only what the session forces (an odd count, or windows
    with no partner far enough away) in all but contrived cases. Which window of a pair comes first
    is random.

    Args:
        windows: (M,) distinct cache indices.
        session_of: (N,) session code per cache window.
        frame_end: (N,) end frame of each window within its session.
        min_shift: minimum |frame_end difference| of a pair.
        rng: random source (the only one used).

    Returns:
        ((n_pairs, 2) int64 cache-index pairs, (M - 2 n_pairs,) int64 unmatched cache indices).
    """
    windows = np.asarray(windows, dtype=np.int64)
    pairs: list[np.ndarray] = []
    single: list[np.ndarray] = []
    sess = session_of[windows]
    for s in np.unique(sess):
        members = windows[sess == s]
        f = frame_end[members]
        n = members.size
        valid = np.abs(f[:, None] - f[None, :]) >= min_shift
        np.fill_diagonal(valid, False)
        free = np.ones(n, dtype=bool)
        tie = rng.random(n)
        while True:
            deg = (valid & free[None, :]).sum(axis=1)
            open_ = free & (deg > 0)
            if not open_.any():
                break
            cand = np.nonzero(open_)[0]
            i = cand[np.lexsort((tie[cand], deg[cand]))[0]]
            options = np.nonzero(valid[i] & free)[0]
            j = options[int(rng.integers(options.size))]
            free[i] = free[j] = False
            pairs.append(np.array([members[i], members[j]] if rng.random() < 0.5 else [members[j], members[i]]))
        single.append(members[free])
    return (np.stack(pairs).astype(np.int64) if pairs else np.zeros((0, 2), dtype=np.int64),
            np.concatenate(single).astype(np.int64) if single else np.zeros(0, dtype=np.int64))


class WindowPairSampler:
    """Deterministic, resumable global-batch sampler over a set of training windows.

    Args:
        train_index: (M,) cache indices eligible for pretraining (e.g. the train split).
        session_of: (N,) session code of every cache window.
        frame_end: (N,) end-frame index of every window within its session.
        global_batch: G windows per optimizer step (over all ranks).
        seed: base seed.
        min_shift: Delta-source minimum shift in frames.
        rank, world_size: this process's share of each global batch.
        delta_source: ``independent`` or ``batch_partner`` (see the module docstring).

    Raises:
        ValueError: empty ``train_index``, G not divisible by the world size, bad array shapes,
            an unknown ``delta_source``, or (``batch_partner``) an odd per-rank batch.
    """

    def __init__(
        self,
        train_index: np.ndarray,
        session_of: np.ndarray,
        frame_end: np.ndarray,
        global_batch: int,
        seed: int,
        min_shift: int,
        rank: int = 0,
        world_size: int = 1,
        delta_source: str = "independent",
    ) -> None:
        self.train_index = np.asarray(train_index, dtype=np.int64)
        self.session_of = np.asarray(session_of)
        self.frame_end = np.asarray(frame_end, dtype=np.int64)
        if self.train_index.size == 0:
            raise ValueError("WindowPairSampler: no training windows (the selected split is empty)")
        if self.session_of.shape != self.frame_end.shape or self.session_of.ndim != 1:
            raise ValueError(
                f"WindowPairSampler: session_of {self.session_of.shape} and frame_end {self.frame_end.shape}"
                " must be equal-length 1-D arrays (one entry per cache window)"
            )
        if self.train_index.max() >= self.session_of.size or self.train_index.min() < 0:
            raise ValueError(f"WindowPairSampler: train_index outside [0, {self.session_of.size})")
        if global_batch % world_size:
            raise ValueError(
                f"global batch {global_batch} is not divisible by the number of ranks {world_size};"
                " choose a batch_size that is a multiple of --nproc-per-node"
            )
        self.global_batch = int(global_batch)
        self.seed, self.min_shift = int(seed), int(min_shift)
        self.rank, self.world_size = int(rank), int(world_size)
        self.local_batch = self.global_batch // self.world_size
        if delta_source not in DELTA_SOURCES:
            raise ValueError(f"WindowPairSampler: unknown delta_source {delta_source!r}; choose from {DELTA_SOURCES}")
        if delta_source == "batch_partner" and self.local_batch % 2:
            raise ValueError(
                f"delta_source batch_partner needs an even batch per rank (pairs are never split), got"
                f" {self.local_batch} (global batch {self.global_batch} over {self.world_size} rank(s));"
                " choose a batch_size that is a multiple of 2 x --nproc-per-node"
            )
        self.delta_source = delta_source
        self._perms: dict[int, np.ndarray] = {}
        self._orders: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def __len__(self) -> int:
        """Number of eligible windows M."""
        return int(self.train_index.size)

    def epoch_permutation(self, epoch: int) -> np.ndarray:
        """(M,) the order in which epoch ``epoch`` visits the training windows (cached)."""
        if epoch not in self._perms:
            if len(self._perms) > 4:
                self._perms.pop(min(self._perms))
            self._perms[epoch] = step_rng(self.seed, epoch, STREAM_ORDER).permutation(self.train_index.size)
        return self._perms[epoch]

    def epoch_pairs(self, epoch: int) -> tuple[np.ndarray, np.ndarray]:
        """``batch_partner``: epoch ``epoch``'s visiting order and pairing (cached).

        Returns:
            ((M,) cache indices in visiting order, (M,) bool: the window at this position and the
            one at ``position ^ 1`` (in global positions) are partners). Pairs and filler couples
            sit at even global positions ``epoch * M + offset`` (see the module docstring).
        """
        if epoch not in self._orders:
            if len(self._orders) > 4:
                self._orders.pop(min(self._orders))
            rng = step_rng(self.seed, epoch, STREAM_PAIRS)
            pairs, single = session_pairs(self.train_index, self.session_of, self.frame_end, self.min_shift, rng)
            single = single[rng.permutation(single.size)]
            M = self.train_index.size
            leftover = single[:1] if M % 2 else single[:0]
            rest = single[leftover.size:].reshape(-1, 2)
            units = np.concatenate([pairs, rest])
            paired = np.concatenate([np.ones(len(pairs), dtype=bool), np.zeros(len(rest), dtype=bool)])
            perm = rng.permutation(len(units))
            order, flag = units[perm].reshape(-1), np.repeat(paired[perm], 2)
            if leftover.size:  # keep pairs at even global positions: epoch e starts at e * M
                first = epoch % 2 == 1
                order = np.concatenate([leftover, order] if first else [order, leftover])
                flag = np.concatenate([[False], flag] if first else [flag, [False]])
            self._orders[epoch] = (order, flag)
        return self._orders[epoch]

    def global_indices(self, step: int) -> np.ndarray:
        """(G,) cache indices of global batch ``step``."""
        return self._global(step)[0]

    def _global(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """(G,) cache indices of global batch ``step`` and (G,) bool paired-with-``j ^ 1`` flags."""
        M = self.train_index.size
        pos = step * self.global_batch + np.arange(self.global_batch, dtype=np.int64)
        epochs, offsets = pos // M, pos % M
        out = np.empty(self.global_batch, dtype=np.int64)
        paired = np.zeros(self.global_batch, dtype=bool)
        for e in np.unique(epochs):
            sel = epochs == e
            if self.delta_source == "batch_partner":
                order, flag = self.epoch_pairs(int(e))
                out[sel], paired[sel] = order[offsets[sel]], flag[offsets[sel]]
            else:
                out[sel] = self.train_index[self.epoch_permutation(int(e))[offsets[sel]]]
        return out, paired

    def batch(self, step: int) -> PairBatch:
        """This rank's :class:`PairBatch` for optimizer step ``step``."""
        glob, paired = self._global(step)
        j = np.arange(self.global_batch, dtype=np.int64)
        sl = slice(self.rank * self.local_batch, (self.rank + 1) * self.local_batch)
        if self.delta_source == "independent":
            hand = (j + step) % 2
            shifted, fb = shifted_partner(glob, self.session_of, self.frame_end, self.min_shift,
                                          step_rng(self.seed, step, STREAM_DELTA))
            return PairBatch(step=int(step), index=glob[sl], hand_t=hand[sl], shifted=shifted[sl],
                             delta_fallback=int(fb[sl].sum()))
        hand = (j // 2 + step) % 2
        shifted = glob[j ^ 1].copy()
        fb = np.zeros(self.global_batch, dtype=bool)
        alone = np.nonzero(~paired)[0]
        if alone.size:
            shifted[alone], fb[alone] = shifted_partner(glob[alone], self.session_of, self.frame_end,
                                                        self.min_shift, step_rng(self.seed, step, STREAM_DELTA))
        partner = np.where(paired, (j ^ 1) - self.rank * self.local_batch, -1)
        return PairBatch(step=int(step), index=glob[sl], hand_t=hand[sl], shifted=shifted[sl],
                         delta_fallback=int(fb[sl].sum()), partner=partner[sl].astype(np.int64),
                         delta_unpaired=int((~paired[sl]).sum()))

    def epoch_of(self, step: int) -> float:
        """Fractional epoch reached after ``step`` optimizer steps."""
        return step * self.global_batch / self.train_index.size


def gather_windows(array: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``array[index]`` for a (N, T, C) memmap, reading rows in sorted order (fast on disk), as float32.

    Returns:
        (len(index), T, C) float32 in the order of ``index`` (a copy, writable).
    """
    index = np.asarray(index, dtype=np.int64)
    uniq, inverse = np.unique(index, return_inverse=True)
    rows = np.asarray(array[uniq], dtype=np.float32)
    return rows[inverse]
