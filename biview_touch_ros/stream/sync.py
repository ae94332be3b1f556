"""TimeSynchronizer: pair left and right glove frames by stamp (DESIGN.md §4 "Time sync").

Pure Python, no ROS: the inference node, the offline window builder and the tests share it.

Matching rule (deterministic, stated once): a left frame at stamp ``l`` and a right frame at stamp
``r`` form a pair iff each is the other's **nearest** frame on the opposite side (mutual nearest
neighbours over the whole streams; equal distances go to the earlier frame) **and**
``|l - r| <= slop_ns`` (inclusive: ``|dt| == slop`` pairs, ``slop + 1`` ns does not). Pairs never
cross, so emitted pairs are strictly increasing in both stamps.

Online, a pair is released only once it is *settled*, i.e. no frame that can still arrive could
change it. What can still arrive on a side is bounded below by that side's **earliest admissible
stamp** ``lo``: every frame stamped ``<= known = max_seen - reorder_ns`` has arrived (``max_seen``:
the side's newest stamp so far), and consecutive frames of one side are at least ``min_spacing_ns``
apart (the glove's nominal period minus its jitter bound; ``StreamSettings.min_spacing_ns``), so
``lo = max(known + 1, s + min_spacing_ns)`` with ``s`` the side's newest seen stamp ``<= known``
(``lo = max_seen + min_spacing_ns`` for ``reorder_ns`` = 0). The nearest frame on a side to a stamp
``x`` is settled once ``lo > x`` and the best seen candidate (distance ``d``) cannot be beaten by a
frame at ``lo``: ``lo - x > d``, or ``lo - x == d`` with the candidate earlier than ``lo`` (ties go to
the earlier frame). Hence for in-order streams that respect the bound the output is identical for
every arrival interleaving (as long as no queue overflows), and equal to the offline
mutual-nearest matching (recorded streams are fed in stamp order by
:func:`biview_touch_ros.stream.pipeline.stream_recording`).

Latency: with ``min_spacing_ns`` = 1 (the default, no rate knowledge) a pair is released when each
side has a frame at or after the other's stamp, i.e. usually on the *next* frame of the side that is
behind in stamp, one frame period later (immediately when both stamps are equal). Rate-aware
(``min_spacing_ns`` = period - jitter), a pair whose stamps are at most ``min_spacing_ns / 2`` apart
(gloves within a fraction of a period of each other) is released on the arrival of its second frame,
with no wait; a wider pair waits for the frame that settles it, as before. ``reorder_ns`` adds up
to that much.

Spacing violations: a frame closer than ``min_spacing_ns`` to a neighbouring frame of its side
(a faster glove, more jitter than declared) breaks the assumption. It is counted
(``SyncStats.spacing_violations``, per side) and processed like any other frame; the bound of
*both* sides is lowered to the spacing just seen (:attr:`SyncStats.min_spacing_ns`, kept for the
synchronizer's lifetime, resets included: stamps that broke the bound once are not trusted to it
again, and a burst, e.g. of stamps taken on arrival after a stall, compresses both gloves at once),
so later decisions hold again for a glove that is faster than declared. Pairs released before the
violation stay released (they may differ from the offline matching near the violating frame), and
since pairs are only ever taken from the queue fronts they never cross.

Entries that can no longer pair are dropped and counted by :class:`DropReason`; per-side queues
hold at most ``queue_size`` entries (a stopped partner stream makes the other queue fill and drop
its oldest entries as OVERFLOW, so memory stays bounded under any rate mismatch).

A stamp older than the newest one of its side by more than ``regression_tolerance_ns`` (a bag loop,
a clock reset) resets both queues (entries counted as RESET) and calls ``on_reset(reason)`` so
windows and downstream state can reset too; pair order is then non-decreasing within each such
epoch. Smaller out-of-order steps are inserted in order, or dropped as LATE when that side already
decided past them; with ``reorder_ns`` > 0, decisions wait until each side has moved that far past
them, so frames arriving up to ``reorder_ns`` out of stamp order pair exactly as if in order.

:class:`StampGate` screens each side's stamps before they reach the synchronizer (the
:class:`~biview_touch_ros.stream.pipeline.StreamPipeline` puts one in front of it): a stamp equal to its
side's previous one is a duplicate, and a single frame far from its side's stamps (stamped 0, or
+1 h) is dropped as an outlier instead of resetting everything; a regression only reaches the
synchronizer (and resets it) once a few consecutive frames confirm the new timeline.
:func:`screen_stamps` gives the same verdicts for a recorded stream.

Thread safety: every method of :class:`TimeSynchronizer` may be called from any thread (a
:class:`StampGate` from one thread). ``on_pair`` / ``on_reset`` run outside the internal lock, in
emission order; a callback may call :meth:`TimeSynchronizer.add` (its pairs are delivered after the
current ones). When several threads add concurrently, the thread already
delivering callbacks delivers the others' too, so :meth:`add` may return before the callbacks for
its own pairs have run; its return value always holds exactly the pairs its call emitted.
"""

from __future__ import annotations

import bisect
import collections
import copy
import numbers
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import numpy as np

from biview_touch_ros.stream.settings import ms_to_ns

SIDES: tuple[str, str] = ("left", "right")
_OTHER = {"left": "right", "right": "left"}

#: Default per-side queue bound (entries): 2 s of frames at 60 Hz.
DEFAULT_QUEUE_SIZE = 120
#: Default tolerance for backwards stamps before they count as a regression (bag loop / clock reset).
DEFAULT_REGRESSION_TOLERANCE_NS = 500_000_000
#: Default minimum spacing of one side's consecutive stamps (ns): 1 = no rate knowledge (any two distinct stamps).
DEFAULT_MIN_SPACING_NS = 1


class DropReason(str, Enum):
    """Why an incoming frame never became part of a pair."""

    UNMATCHED = "unmatched"  #: settled with no mutual-nearest partner within slop
    DUPLICATE = "duplicate"  #: same side, same stamp as a queued or recently removed frame (first one kept)
    LATE = "late"  #: older than what its side already decided (last emitted / dropped frame)
    OVERFLOW = "overflow"  #: oldest entry evicted because the side's queue exceeded queue_size
    RESET = "reset"  #: discarded from the queues by a reset (stamp regression or reset())


@dataclass(frozen=True)
class Pair:
    """Two frames judged simultaneous.

    Attributes:
        stamp_ns: the pair's time = the LATER of the two frame stamps (the moment both views
            exist); strictly increasing over the pairs of one epoch.
        left_stamp_ns, right_stamp_ns: the frames' own stamps (ns).
        left, right: the payloads given to :meth:`TimeSynchronizer.add`.
    """

    stamp_ns: int
    left_stamp_ns: int
    right_stamp_ns: int
    left: Any
    right: Any

    @property
    def dt_ns(self) -> int:
        """right_stamp_ns - left_stamp_ns (|dt_ns| <= slop)."""
        return self.right_stamp_ns - self.left_stamp_ns


def _zero_drops() -> dict[str, dict[DropReason, int]]:
    return {s: {r: 0 for r in DropReason} for s in SIDES}


@dataclass
class SyncStats:
    """Counters of a :class:`TimeSynchronizer` (a snapshot; see :attr:`TimeSynchronizer.stats`).

    Attributes:
        received: frames given to add(), per side.
        pairs: pairs emitted.
        dropped: per side, per :class:`DropReason`, frames that never became part of a pair.
        resets: queue resets (stamp regressions and explicit reset() calls).
        queued: entries waiting in each side's queue at snapshot time.
        spacing_violations: per side, frames that arrived closer than the side's minimum spacing to a
            neighbouring frame of that side (module docstring, "Spacing violations"); 0 with ``min_spacing_ns`` = 1.
        min_spacing_ns: per side, the minimum spacing in force at snapshot time (ns): the declared one,
            or lower after a violation.
    """

    received: dict[str, int] = field(default_factory=lambda: {s: 0 for s in SIDES})
    pairs: int = 0
    dropped: dict[str, dict[DropReason, int]] = field(default_factory=_zero_drops)
    resets: int = 0
    queued: dict[str, int] = field(default_factory=lambda: {s: 0 for s in SIDES})
    spacing_violations: dict[str, int] = field(default_factory=lambda: {s: 0 for s in SIDES})
    min_spacing_ns: dict[str, int] = field(default_factory=lambda: {s: DEFAULT_MIN_SPACING_NS for s in SIDES})

    def dropped_total(self, reason: DropReason | None = None, side: str | None = None) -> int:
        """Dropped frames, summed over sides and/or reasons not given."""
        sides = SIDES if side is None else (side,)
        reasons = list(DropReason) if reason is None else [reason]
        return sum(self.dropped[s][r] for s in sides for r in reasons)

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON-friendly dict (reason names as strings), e.g. for /diagnostics."""
        return {
            "received": dict(self.received),
            "pairs": self.pairs,
            "dropped": {s: {r.value: n for r, n in self.dropped[s].items()} for s in SIDES},
            "resets": self.resets,
            "queued": dict(self.queued),
            "spacing_violations": dict(self.spacing_violations),
            "min_spacing_ns": dict(self.min_spacing_ns),
        }


class _SideQueue:
    """One side's state: stamp-sorted pending entries plus what was already decided."""

    __slots__ = ("stamps", "data", "max_seen", "floor", "recent", "recent_set")

    def __init__(self, recent_len: int) -> None:
        self.stamps: list[int] = []
        self.data: list[Any] = []
        self.max_seen: int | None = None  # newest stamp received in this epoch
        self.floor: int | None = None  # newest stamp removed from the queue (emitted or dropped)
        self.recent: collections.deque[int] = collections.deque(maxlen=recent_len)
        self.recent_set: set[int] = set()

    def contains(self, stamp: int) -> bool:
        i = bisect.bisect_left(self.stamps, stamp)
        return (i < len(self.stamps) and self.stamps[i] == stamp) or stamp in self.recent_set

    def remember(self, stamp: int) -> None:
        if len(self.recent) == self.recent.maxlen:
            self.recent_set.discard(self.recent[0])
        self.recent.append(stamp)
        self.recent_set.add(stamp)
        self.floor = stamp

    def pop_front(self, k: int = 1) -> list[tuple[int, Any]]:
        out = list(zip(self.stamps[:k], self.data[:k], strict=True))
        del self.stamps[:k]
        del self.data[:k]
        for stamp, _ in out:
            self.remember(stamp)
        return out


def _check_int(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"TimeSynchronizer: {name} must be an integer, got {value!r} ({type(value).__name__})")
    if value < minimum:
        raise ValueError(f"TimeSynchronizer: {name} must be >= {minimum}, got {value}")
    return int(value)


class TimeSynchronizer:
    """Pairs left/right frames by stamp; see the module docstring for the exact rule.

    Args:
        slop_ns: largest |left - right| stamp difference that may pair (inclusive), ns >= 0.
        queue_size: bound on each side's pending queue (entries >= 1).
        on_pair: called with each emitted :class:`Pair`, in order, outside the lock.
        on_reset: called with a reason string after each reset, outside the lock.
        regression_tolerance_ns: a stamp more than this older than its side's newest one is a
            regression (reset); smaller backward steps are out-of-order arrivals.
        reorder_ns: how far out of stamp order a frame may arrive (a frame arrives before its side
            has shown a stamp more than this newer) and still be paired exactly as if in order.
            Decisions wait that much longer; 0 (default) assumes in-order streams, the lowest latency.
        min_spacing_ns: the least spacing of two consecutive stamps of one side, ns >= 1 (rate-aware
            settling, module docstring: the nominal period minus the jitter bound). 1 (default) knows
            nothing of the rate: a pair waits for the next frame of the side behind in stamp.
    """

    def __init__(
        self,
        slop_ns: int,
        queue_size: int = DEFAULT_QUEUE_SIZE,
        on_pair: Callable[[Pair], None] | None = None,
        on_reset: Callable[[str], None] | None = None,
        regression_tolerance_ns: int = DEFAULT_REGRESSION_TOLERANCE_NS,
        reorder_ns: int = 0,
        min_spacing_ns: int = DEFAULT_MIN_SPACING_NS,
    ) -> None:
        self.slop_ns = _check_int("slop_ns", slop_ns, 0)
        self.min_spacing_ns = _check_int("min_spacing_ns", min_spacing_ns, 1)
        self.queue_size = _check_int("queue_size", queue_size, 1)
        self.regression_tolerance_ns = _check_int("regression_tolerance_ns", regression_tolerance_ns, 0)
        self.reorder_ns = _check_int("reorder_ns", reorder_ns, 0)
        if self.reorder_ns > self.regression_tolerance_ns:
            raise ValueError(
                f"TimeSynchronizer: reorder_ns ({self.reorder_ns}) must not exceed regression_tolerance_ns"
                f" ({self.regression_tolerance_ns}): a frame that late would count as a regression"
            )
        for name, cb in (("on_pair", on_pair), ("on_reset", on_reset)):
            if cb is not None and not callable(cb):
                raise TypeError(f"TimeSynchronizer: {name} must be callable or None, got {cb!r}")
        self._on_pair = on_pair
        self._on_reset = on_reset
        self._lock = threading.Lock()
        self._stats = SyncStats(min_spacing_ns={s: self.min_spacing_ns for s in SIDES})
        self._spacing = self._stats.min_spacing_ns  # per side, in force (lowered by a violation)
        self._q = {s: _SideQueue(self.queue_size) for s in SIDES}
        self._outbox: collections.deque[tuple[str, Any]] = collections.deque()
        self._delivering = False

    @classmethod
    def from_config(
        cls,
        cfg: Mapping[str, Any],
        on_pair: Callable[[Pair], None] | None = None,
        on_reset: Callable[[str], None] | None = None,
    ) -> TimeSynchronizer:
        """Build from a config mapping (e.g. the ``sync:`` block of a YAML file).

        Keys: ``slop_ms`` (float, required), ``queue_size`` (int), ``regression_tolerance_ms``
        (float), ``reorder_ms`` (float), ``min_spacing_ms`` (float > 0; rounded to ns, at least 1 ns);
        absent optional keys take the constructor defaults.
        """
        if not isinstance(cfg, Mapping):
            raise TypeError(f"TimeSynchronizer.from_config: expected a mapping, got {type(cfg).__name__}")
        known = {"slop_ms", "queue_size", "regression_tolerance_ms", "reorder_ms", "min_spacing_ms"}
        unknown = sorted(set(cfg) - known)
        if unknown:
            raise ValueError(
                f"TimeSynchronizer.from_config: unknown key(s) {unknown} (expected some of {sorted(known)})"
            )
        if "slop_ms" not in cfg:
            raise ValueError("TimeSynchronizer.from_config: missing required key 'slop_ms'")

        def checked_ns(key: str) -> int:
            v = cfg[key]
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not np.isfinite(v) or v < 0:
                raise ValueError(f"TimeSynchronizer.from_config: '{key}' must be a finite number >= 0 (ms), got {v!r}")
            return ms_to_ns(v)

        kwargs: dict[str, Any] = {"slop_ns": checked_ns("slop_ms")}
        if "queue_size" in cfg:
            kwargs["queue_size"] = cfg["queue_size"]
        if "regression_tolerance_ms" in cfg:
            kwargs["regression_tolerance_ns"] = checked_ns("regression_tolerance_ms")
        if "reorder_ms" in cfg:
            kwargs["reorder_ns"] = checked_ns("reorder_ms")
        if "min_spacing_ms" in cfg:
            kwargs["min_spacing_ns"] = max(DEFAULT_MIN_SPACING_NS, checked_ns("min_spacing_ms"))
        return cls(on_pair=on_pair, on_reset=on_reset, **kwargs)

    # ------------------------------------------------------------------ public API
    @property
    def stats(self) -> SyncStats:
        """A copy of the counters."""
        with self._lock:
            snap = copy.deepcopy(self._stats)
            snap.queued = {s: len(self._q[s].stamps) for s in SIDES}
        return snap

    def add(self, side: str, stamp_ns: int, data: Any) -> list[Pair]:
        """Offer one frame; returns the pairs this call emitted (possibly empty), oldest first.

        Args:
            side: ``"left"`` or ``"right"``.
            stamp_ns: the frame's stamp, integer nanoseconds >= 0.
            data: any payload; handed back unchanged in :class:`Pair`.
        """
        if side not in _OTHER:
            raise ValueError(f"TimeSynchronizer.add: side must be 'left' or 'right', got {side!r}")
        if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, numbers.Integral):
            raise TypeError(
                f"TimeSynchronizer.add: stamp_ns must be an integer number of nanoseconds, got {stamp_ns!r}"
                f" ({type(stamp_ns).__name__})"
            )
        stamp = int(stamp_ns)
        if stamp < 0:
            raise ValueError(f"TimeSynchronizer.add: stamp_ns must be >= 0, got {stamp} ({side})")
        with self._lock:
            pairs = self._add_locked(side, stamp, data)
        self._deliver()
        return pairs

    def flush(self) -> list[Pair]:
        """End of stream: emit every pair that can still be made, drop the rest as UNMATCHED.

        The queues are empty afterwards. What was decided stays decided: a frame that arrives later
        and is older than the last emitted or dropped frame of its side is LATE; call :meth:`reset`
        to start an unrelated stream.
        """
        with self._lock:
            pairs = self._resolve(final=True)  # with nothing left to arrive, every entry is settled
        self._deliver()
        return pairs

    def reset(self, reason: str) -> None:
        """Discard all pending entries (counted as RESET) and forget the stamp history."""
        with self._lock:
            self._reset_locked(str(reason))
        self._deliver()

    # ------------------------------------------------------------------ internals (lock held)
    def _reset_locked(self, reason: str) -> None:
        for s in SIDES:
            self._stats.dropped[s][DropReason.RESET] += len(self._q[s].stamps)
            self._q[s] = _SideQueue(self.queue_size)
        self._stats.resets += 1
        if self._on_reset is not None:
            self._outbox.append(("reset", reason))

    def _add_locked(self, side: str, stamp: int, data: Any) -> list[Pair]:
        stats = self._stats
        stats.received[side] += 1
        q = self._q[side]
        if q.max_seen is not None and stamp < q.max_seen - self.regression_tolerance_ns:
            self._reset_locked(
                f"{side} stamp regression: {stamp} ns is {(q.max_seen - stamp) / 1e6:.3f} ms older than the"
                f" newest {side} stamp {q.max_seen} ns (tolerance {self.regression_tolerance_ns / 1e6:g} ms)"
            )
            q = self._q[side]
        if q.contains(stamp):
            stats.dropped[side][DropReason.DUPLICATE] += 1
            return []
        if q.floor is not None and stamp < q.floor:
            stats.dropped[side][DropReason.LATE] += 1
            return []
        i = bisect.bisect_right(q.stamps, stamp)
        spacing = self._spacing[side]
        if spacing > 1:
            prev = q.stamps[i - 1] if i > 0 else q.floor  # the side's seen neighbours (floor: newest removed)
            gap = min(stamp - prev if prev is not None else spacing,
                      q.stamps[i] - stamp if i < len(q.stamps) else spacing)
            if gap < spacing:  # the bound does not hold: count it; both sides settle on the spacing seen
                stats.spacing_violations[side] += 1
                for s in SIDES:
                    self._spacing[s] = min(self._spacing[s], max(DEFAULT_MIN_SPACING_NS, gap))
        q.stamps.insert(i, stamp)
        q.data.insert(i, data)
        if q.max_seen is None or stamp > q.max_seen:
            q.max_seen = stamp
        excess = len(q.stamps) - self.queue_size
        if excess > 0:
            q.pop_front(excess)
            stats.dropped[side][DropReason.OVERFLOW] += excess
        return self._resolve(final=False)

    def _earliest_unseen(self, side: str) -> int | None:
        """The earliest stamp a frame of ``side`` that has not arrived yet can have (``lo``, ns; module
        docstring); None before the side's first frame (anything may still arrive)."""
        q = self._q[side]
        if q.max_seen is None:
            return None
        known = q.max_seen - self.reorder_ns  # every frame stamped <= known has arrived
        spacing = self._spacing[side]
        if spacing <= 1:
            return known + 1
        if self.reorder_ns == 0:
            return known + spacing  # the newest seen stamp <= known is max_seen itself
        # the newest seen stamp <= known (a removed one above the floor cannot be told: then known + 1)
        j = bisect.bisect_right(q.stamps, known)
        newest = q.stamps[j - 1] if j > 0 else None
        if q.floor is not None and q.floor <= known and (newest is None or q.floor > newest):
            newest = q.floor
        return known + 1 if newest is None else max(known + 1, newest + spacing)

    def _nearest(self, x: int, side: str, final: bool) -> tuple[bool, int | None]:
        """Nearest frame to stamp ``x`` on ``side``: (settled, queue index or None if it is gone).

        A frame that has not arrived yet is stamped >= ``lo`` (:meth:`_earliest_unseen`), so the
        answer is settled only if no frame at or after ``lo`` could win (final: nothing can arrive).
        """
        q = self._q[side]
        lo = None
        if not final:
            lo = self._earliest_unseen(side)
            if lo is None or lo <= x:
                return False, None  # a frame at or before x may still arrive
        if q.floor is not None and q.floor >= x:
            return True, None  # both neighbours of x were already removed
        st = q.stamps
        j = bisect.bisect_left(st, x)
        after = st[j] if j < len(st) else None
        before = st[j - 1] if j > 0 else q.floor
        if after is None and before is None:
            return final, None
        if after is None or (before is not None and x - before <= after - x):
            best, dist, index = before, x - before, (j - 1 if j > 0 else None)
        else:
            best, dist, index = after, after - x, j
        # an unseen frame at lo > x wins if nearer, or as near and earlier (an unseen frame at a seen
        # stamp counts as earlier: conservative, and exactly the rule of min_spacing_ns = 1)
        if lo is not None and (lo - x < dist or (lo - x == dist and lo <= best)):
            return False, None
        return True, index

    def _resolve(self, final: bool) -> list[Pair]:
        """Emit every settled mutual-nearest pair and drop every settled loser, fronts first."""
        emitted: list[Pair] = []
        stats = self._stats
        progressed = True
        while progressed:
            progressed = False
            for side in SIDES:
                q = self._q[side]
                if not q.stamps:
                    continue
                other = _OTHER[side]
                oq = self._q[other]
                x = q.stamps[0]
                settled, p = self._nearest(x, other, final)
                if not settled:
                    continue
                if p is None or abs(oq.stamps[p] - x) > self.slop_ns:
                    q.pop_front(1)
                    stats.dropped[side][DropReason.UNMATCHED] += 1
                    progressed = True
                    break
                settled, back = self._nearest(oq.stamps[p], side, final)
                if not settled:
                    continue
                if back != 0:  # x's nearest prefers another frame: x can never pair
                    q.pop_front(1)
                    stats.dropped[side][DropReason.UNMATCHED] += 1
                    progressed = True
                    break
                if p > 0:  # older opposite entries lie between matched pairs: unmatched
                    oq.pop_front(p)
                    stats.dropped[other][DropReason.UNMATCHED] += p
                (xs, xd), = q.pop_front(1)
                (ys, yd), = oq.pop_front(1)
                (ls, ld), (rs, rd) = ((xs, xd), (ys, yd)) if side == "left" else ((ys, yd), (xs, xd))
                pair = Pair(stamp_ns=max(ls, rs), left_stamp_ns=ls, right_stamp_ns=rs, left=ld, right=rd)
                emitted.append(pair)
                stats.pairs += 1
                if self._on_pair is not None:
                    self._outbox.append(("pair", pair))
                progressed = True
                break
        return emitted

    # ------------------------------------------------------------------ callbacks (lock not held)
    def _deliver(self) -> None:
        """Run queued callbacks in order, outside the lock; one thread delivers at a time."""
        with self._lock:
            if self._delivering or not self._outbox:
                return
            self._delivering = True
        try:
            while True:
                with self._lock:
                    if not self._outbox:
                        self._delivering = False
                        return
                    kind, item = self._outbox.popleft()
                if kind == "pair":
                    self._on_pair(item)  # type: ignore[misc]
                else:
                    self._on_reset(item)  # type: ignore[misc]
        except BaseException:
            with self._lock:
                self._delivering = False
            raise


#: Default forward stamp jump (ns) beyond which a frame is suspect (:class:`StampGate`).
DEFAULT_OUTLIER_NS = 1_000_000_000
#: Default number of consecutive frames that confirm a new timeline (:class:`StampGate`).
DEFAULT_OUTLIER_CONFIRM_FRAMES = 3
#: The drop reasons a :class:`StampGate` gives (from :data:`biview_touch_ros.core.frame_faults.FRAME_DROP_REASONS`).
GATE_DUPLICATE = "duplicate"
GATE_BAD_STAMP = "bad_stamp"


class StampGate:
    """Screens each side's stamps ahead of the synchronizer: duplicates and single-frame outliers.

    Per side, in arrival order (one side's decisions never depend on the other side's frames):

    1. A stamp equal to the side's previous stamp is dropped as ``"duplicate"``.
    2. A stamp more than ``regression_tolerance_ns`` older (a regression; a stamp of 0 in a stream
       on a real clock) or more than ``outlier_ns`` newer (e.g. +1 h) than the side's newest
       *accepted* stamp is a **jump**. A jump is held back, not passed on. Consecutive jumps of the
       side that continue each other (each newer than the previous one by at most ``outlier_ns``)
       form a chain; once the chain holds ``confirm_frames`` frames the new timeline is confirmed
       and the whole chain is released in order (a confirmed regression then resets the
       synchronizer as before: a bag loop, a clock reset). A frame that is not a jump, or a jump
       that does not continue the chain, ends the chain: its frames are dropped as ``"bad_stamp"``
       (an outlier costs nothing but itself: no reset, no other frame lost).
    3. Everything else is accepted at once (out-of-order steps smaller than the regression
       tolerance are left to the synchronizer, as before).

    The side's first frame (no accepted stamp yet) is always accepted. ``confirm_frames == 1``
    passes every jump on at once (no outlier rule). :func:`screen_stamps` applies the same rule
    to a recorded stream.

    Args:
        outlier_ns: forward jump bound, ns >= 0.
        regression_tolerance_ns: backward jump bound (the synchronizer's regression rule), ns >= 0.
        confirm_frames: consecutive frames that confirm a jump (>= 1).
    """

    def __init__(self, outlier_ns: int = DEFAULT_OUTLIER_NS,
                 regression_tolerance_ns: int = DEFAULT_REGRESSION_TOLERANCE_NS,
                 confirm_frames: int = DEFAULT_OUTLIER_CONFIRM_FRAMES) -> None:
        self.outlier_ns = _check_int("outlier_ns", outlier_ns, 0)
        self.regression_tolerance_ns = _check_int("regression_tolerance_ns", regression_tolerance_ns, 0)
        self.confirm_frames = _check_int("confirm_frames", confirm_frames, 1)
        self._previous: dict[str, int | None] = {}
        self._newest: dict[str, int | None] = {}
        self._chain: dict[str, list[tuple[int, Any]]] = {}
        self.clear()

    def clear(self) -> list[tuple[str, int, Any, str]]:
        """Forget every side's stamps (a new, unrelated stream); returns the held frames, dropped as bad_stamp."""
        dropped = [(side, st, d, GATE_BAD_STAMP) for side, chain in self._chain.items() for st, d in chain]
        self._previous = {s: None for s in SIDES}
        self._newest = {s: None for s in SIDES}
        self._chain = {s: [] for s in SIDES}
        return dropped

    def newest(self, side: str) -> int | None:
        """The side's newest accepted stamp (None before its first frame)."""
        return self._newest[side]

    def held(self, side: str) -> int:
        """Frames of ``side`` held back as an unconfirmed jump."""
        return len(self._chain[side])

    def _is_jump(self, ref: int, stamp: int) -> bool:
        return stamp < ref - self.regression_tolerance_ns or stamp > ref + self.outlier_ns

    def offer(self, side: str, stamp: int, data: Any) -> tuple[list[tuple[int, Any]], list[tuple[int, Any, str]]]:
        """One frame of ``side``: (released ``[(stamp, data)]``, in order; dropped ``[(stamp, data, reason)]``)."""
        if stamp == self._previous[side]:
            return [], [(stamp, data, GATE_DUPLICATE)]
        self._previous[side] = stamp
        ref = self._newest[side]
        chain = self._chain[side]
        if ref is None or not self._is_jump(ref, stamp):
            dropped = [(st, d, GATE_BAD_STAMP) for st, d in chain]
            chain.clear()
            self._newest[side] = stamp if ref is None else max(ref, stamp)
            return [(stamp, data)], dropped
        dropped = []
        if chain and not chain[-1][0] < stamp <= chain[-1][0] + self.outlier_ns:
            dropped = [(st, d, GATE_BAD_STAMP) for st, d in chain]
            chain.clear()
        chain.append((stamp, data))
        if len(chain) < self.confirm_frames:
            return [], dropped
        released = list(chain)
        chain.clear()
        self._newest[side] = released[-1][0]  # the new timeline
        return released, dropped

    def flush(self) -> list[tuple[str, int, Any, str]]:
        """End of stream: drop the held (unconfirmed) frames, as ``(side, stamp, data, "bad_stamp")``."""
        dropped = [(side, st, d, GATE_BAD_STAMP) for side, chain in self._chain.items() for st, d in chain]
        for chain in self._chain.values():
            chain.clear()
        return dropped


def screen_stamps(stamps: Sequence[int] | np.ndarray, outlier_ns: int = DEFAULT_OUTLIER_NS,
                  regression_tolerance_ns: int = DEFAULT_REGRESSION_TOLERANCE_NS,
                  confirm_frames: int = DEFAULT_OUTLIER_CONFIRM_FRAMES) -> np.ndarray:
    """(N,) the :class:`StampGate` verdict on one recorded stream: ``""`` kept, ``"duplicate"`` or ``"bad_stamp"``.

    The frames of one side reach the gate in recording order, so this is exactly what a live
    :class:`StampGate` (and :class:`~biview_touch_ros.stream.pipeline.StreamPipeline`) decides for them.
    """
    gate = StampGate(outlier_ns, regression_tolerance_ns, confirm_frames)
    verdict = np.full(len(stamps), "", dtype=object)
    for i, t in enumerate(np.asarray(stamps).tolist()):
        for _, j, reason in gate.offer("left", int(t), i)[1]:
            verdict[j] = reason
    for _, _, j, reason in gate.flush():
        verdict[j] = reason
    return verdict


def stream_epochs(stamps: Sequence[int] | np.ndarray, regression_tolerance_ns: int) -> np.ndarray:
    """(N,) int64 epoch of each frame: +1 at every stamp regression, with the synchronizer's rule.

    A frame starts a new epoch when its stamp is more than ``regression_tolerance_ns`` older than the
    newest stamp of the current epoch (a bag loop or clock reset inside a recording).
    """
    epochs = np.zeros(len(stamps), dtype=np.int64)
    epoch, newest = 0, None
    for i, t in enumerate(np.asarray(stamps).tolist()):
        if newest is not None and t < newest - regression_tolerance_ns:
            epoch, newest = epoch + 1, t
        elif newest is None or t > newest:
            newest = t
        epochs[i] = epoch
    return epochs
