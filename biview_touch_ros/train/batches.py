"""Window-pair batches for pretraining: deterministic data order, directions and Delta sources.

Everything a step draws is a pure function of ``(seed, step)``, so a resumed run sees exactly the
batches the uninterrupted run would have seen, whatever the number of DDP ranks:

* **data order**: epoch ``e`` visits the training windows in ``permutation(seed, e)``; global batch
  ``s`` is positions ``[s*G, (s+1)*G)`` of the concatenated epochs (G = global batch size); rank
  ``r`` of ``W`` takes its contiguous slice of ``G / W`` windows.
* **direction**: window ``j`` of the global batch predicts the left hand (target L, source R) when
  ``(j + s)`` is even and the right hand otherwise, so both directions alternate with shared
  parameters and every step is balanced.
* **Delta source** (the temporally shifted within-session source of L_sync): for each window, a
  window of the *same session* whose end frame is at least ``min_shift`` frames away, uniformly
  among those; if the session has none (too short), the window of that session farthest in time
  is used and counted in :attr:`PairBatch.delta_fallback`.

Shapes: G global batch, B = G / W per-rank batch, T frames, C taxels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["PairBatch", "WindowPairSampler", "gather_windows", "shifted_partner", "step_rng"]

# stream ids mixed into the per-step seeds so different uses never share a random stream
STREAM_ORDER, STREAM_DELTA, STREAM_MASK, STREAM_PERM, STREAM_TORCH = 1, 2, 3, 4, 5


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
        shifted: (B,) int64 cache window indices of the Delta source (same session, shifted).
        delta_fallback: how many of the B Delta sources fell back to the farthest window.
    """

    step: int
    index: np.ndarray
    hand_t: np.ndarray
    shifted: np.ndarray
    delta_fallback: int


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

    Raises:
        ValueError: empty ``train_index``, G not divisible by the world size, bad array shapes.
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
        self._perms: dict[int, np.ndarray] = {}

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

    def global_indices(self, step: int) -> np.ndarray:
        """(G,) cache indices of global batch ``step``."""
        M = self.train_index.size
        pos = step * self.global_batch + np.arange(self.global_batch, dtype=np.int64)
        epochs, offsets = pos // M, pos % M
        out = np.empty(self.global_batch, dtype=np.int64)
        for e in np.unique(epochs):
            sel = epochs == e
            out[sel] = self.train_index[self.epoch_permutation(int(e))[offsets[sel]]]
        return out

    def batch(self, step: int) -> PairBatch:
        """This rank's :class:`PairBatch` for optimizer step ``step``."""
        glob = self.global_indices(step)
        j = np.arange(self.global_batch, dtype=np.int64)
        hand = (j + step) % 2
        shifted, fb = shifted_partner(glob, self.session_of, self.frame_end, self.min_shift,
                                      step_rng(self.seed, step, STREAM_DELTA))
        sl = slice(self.rank * self.local_batch, (self.rank + 1) * self.local_batch)
        return PairBatch(step=int(step), index=glob[sl], hand_t=hand[sl], shifted=shifted[sl],
                         delta_fallback=int(fb[sl].sum()))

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
