"""Glove frames -> synchronized pairs -> rolling windows: the one implementation of that path.

Used by the live inference node (frames arrive over DDS), the offline replay
(:func:`biview_touch_ros.replay.replay_bag`) and the window-cache builder
(:func:`biview_touch_ros.data.cache_writer.build_cache`), so all three form exactly the same windows;
all three configure it with one :class:`~biview_touch_ros.stream_settings.StreamSettings`
(:meth:`StreamPipeline.from_settings`), built from ``config/node.yaml``.

Shapes: C taxels per frame, T frames per window, S stride (pairs between two emitted windows),
P pairs pushed so far, N_L / N_R frames of a recorded left / right stream. Stamps are int64 ns.

:class:`StreamPipeline`: each glove frame is offered to the shared
:class:`~biview_touch_ros.sync.TimeSynchronizer`; each pair it releases is pushed into two
:class:`~biview_touch_ros.window.RollingWindow` rings (one per hand, (T, C) float32) plus one
(T, 3) int64 ring (each pair's left frame stamp, right frame stamp and pair index), and every S pairs a
:class:`WindowJob` with copies of both (T, C) windows is emitted. A stamp regression seen by the
synchronizer (bag loop, clock reset), an explicit :meth:`StreamPipeline.reset`,
:meth:`~StreamPipeline.restart_windows` or :meth:`~StreamPipeline.end_epoch` clears both windows and
starts a new *generation*; a gap between pair stamps above ``stale_gap_ns`` makes the rings restart
themselves. No window ever mixes frames from before and after a restart.

Recorded streams (:func:`stream_recording`) are fed in one of two orders:

* ``"arrival"`` (:func:`merged_frames`): both streams merged by stamp, each keeping its own
  recording order, as a live node would receive them. The replay uses it, so its predictions equal
  the node's on the same bag.
* ``"epochs"`` (:func:`epoch_frames`): offline only. Each stream is first split into epochs at its
  own stamp regressions (:func:`~biview_touch_ros.sync.stream_epochs`, the synchronizer's rule);
  the k-th epochs of both streams are merged by stamp and, at the end of each epoch,
  :meth:`StreamPipeline.end_epoch` pairs what can still pair before the windows restart. A live
  synchronizer instead discards its queues at a regression, and loses the pairs interleaved
  around it. The window cache uses this order with an unbounded synchronizer queue (the whole
  recording is at hand, so the live memory bound is lifted). For in-order streams without a
  regression both orders give the same pairs and windows.

No ROS import here: this module is part of the ML core.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Literal

import numpy as np

from biview_touch_ros.stream_settings import StreamSettings
from biview_touch_ros.sync import (
    DEFAULT_QUEUE_SIZE,
    DEFAULT_REGRESSION_TOLERANCE_NS,
    SIDES,
    Pair,
    TimeSynchronizer,
    stream_epochs,
)
from biview_touch_ros.window import RollingWindow

FeedOrder = Literal["arrival", "epochs"]
FEED_ORDERS: tuple[str, ...] = ("arrival", "epochs")


@dataclass(frozen=True)
class WindowJob:
    """One bimanual window ready for the Predictor.

    Attributes:
        index: windows emitted by the pipeline so far (0-based, over all generations).
        generation: pipeline epoch; increments on every reset.
        stamp_ns: stamp of the window's last pair (``Pair.stamp_ns``: the later of its two frame stamps).
        left, right: (T, C) float32 copies of the two windows, oldest frame first.
        left_stamps, right_stamps: (T,) int64 each frame's own stamp (ns) on its side.
        pair_index: (T,) int64 index of each frame's pair among all pairs the pipeline pushed
            (a row of :meth:`StreamPipeline.pair_stamps`).
        stale: whether the left / right frames were held (stale glove under the ``flag`` policy).
    """

    index: int
    generation: int
    stamp_ns: int
    left: np.ndarray
    right: np.ndarray
    left_stamps: np.ndarray
    right_stamps: np.ndarray
    pair_index: np.ndarray
    stale: tuple[bool, bool] = (False, False)


class StreamPipeline:
    """Glove frames (per side, stamped) -> synchronized pairs -> rolling windows -> :class:`WindowJob`.

    Not thread-safe: call it from one thread (the node's executor thread, or an offline loop).

    Args:
        num_taxels: C.
        window: T, frames per window.
        stride: S, pairs between two emitted windows (the first one when the windows first fill).
        slop_ns: synchronizer pairing tolerance (inclusive), ns.
        queue_size: synchronizer per-side queue bound (frames).
        regression_tolerance_ns: backward stamp step that counts as a regression (reset), ns.
        stale_gap_ns: a gap between consecutive pair stamps larger than this restarts the windows
            (a stalled glove's old frames are never glued to new ones); None disables it.
        keep_pairs: remember every pushed pair's stamps (:meth:`pair_stamps`; for offline labels).
    """

    def __init__(
        self,
        num_taxels: int,
        window: int,
        stride: int,
        slop_ns: int,
        queue_size: int = DEFAULT_QUEUE_SIZE,
        regression_tolerance_ns: int = DEFAULT_REGRESSION_TOLERANCE_NS,
        stale_gap_ns: int | None = None,
        keep_pairs: bool = False,
    ) -> None:
        self.num_taxels = int(num_taxels)
        self.window = int(window)
        self.stride = int(stride)
        self.sync = TimeSynchronizer(slop_ns, queue_size=queue_size, on_reset=self._on_sync_reset,
                                     regression_tolerance_ns=regression_tolerance_ns)
        self._frames = {s: RollingWindow(window, num_taxels, stride, stale_after_ns=stale_gap_ns) for s in SIDES}
        # per pair: [left frame stamp, right frame stamp, pair index]; same stamps, so always in step
        self._pair_ring = RollingWindow(window, 3, stride, dtype=np.int64, stale_after_ns=stale_gap_ns)
        self.pairs_pushed = 0
        self.keep_pairs = bool(keep_pairs)
        self._pair_log: list[tuple[int, int, int]] = []
        self._last_frame: dict[str, np.ndarray | None] = {s: None for s in SIDES}
        self.generation = 0
        self.emitted = 0
        self.resets = 0
        self.sync_resets = 0
        self.last_reset_reason = ""
        self._clears = 0  # _clear_windows calls (each also counts in the rings' own reset counters)
        self._clears_nonempty = 0
        self._held_pairs = 0

    @classmethod
    def from_settings(cls, settings: StreamSettings, num_taxels: int, *, queue_size: int | None = None,
                      keep_pairs: bool = False) -> StreamPipeline:
        """The pipeline ``settings`` describe (T, S, slop, queue bound, regression tolerance, restart gap; ns).

        Args:
            settings: the stream settings.
            num_taxels: C.
            queue_size: replaces ``settings.queue_size`` (offline: the whole recording, i.e. no bound).
            keep_pairs: remember every pair's stamps (:meth:`pair_stamps`).
        """
        return cls(num_taxels, settings.window, settings.stride, settings.slop_ns,
                   settings.queue_size if queue_size is None else queue_size, settings.regression_tolerance_ns,
                   settings.stale_gap_ns, keep_pairs=keep_pairs)

    # ------------------------------------------------------------------ state
    @property
    def fill(self) -> dict[str, int]:
        """Frames currently held per hand window (0..T)."""
        return {s: self._frames[s].count for s in SIDES}

    @property
    def window_resets(self) -> int:
        """Restarts the windows did on their own: a pair-stamp gap above ``stale_gap_ns`` or a backward step."""
        return self._frames["left"].resets - self._clears

    @property
    def window_restarts(self) -> int:
        """Times the windows dropped frames they held and started over, whatever the cause.

        :attr:`window_resets` plus the pipeline resets (:attr:`resets`) that found frames in the windows.
        """
        return self.window_resets + self._clears_nonempty

    def pair_stamps(self) -> np.ndarray:
        """(P, 3) int64 ``[left_stamp, right_stamp, pair_stamp]`` of every pushed pair (``keep_pairs`` only).

        Row ``p`` describes the pair whose index is ``p`` in :attr:`WindowJob.pair_index`.
        """
        if not self.keep_pairs:
            raise RuntimeError("StreamPipeline.pair_stamps: construct the pipeline with keep_pairs=True")
        return np.asarray(self._pair_log, dtype=np.int64).reshape(-1, 3)

    def last_frame(self, side: str) -> np.ndarray | None:
        """The newest frame seen on ``side`` (held for the ``flag`` staleness policy), or None."""
        return self._last_frame[side]

    def _on_sync_reset(self, reason: str) -> None:
        self.sync_resets += 1
        self._clear_windows(reason)

    def restart_windows(self, reason: str) -> None:
        """Clear both windows (new generation) but keep the synchronizer's queues (glove stale / back)."""
        self._clear_windows(reason)

    def _clear_windows(self, reason: str) -> None:
        if self._frames["left"].count:
            self._clears_nonempty += 1
        for w in (*self._frames.values(), self._pair_ring):
            w.reset(reason)
        self._clears += 1
        self.generation += 1
        self.resets += 1
        self.last_reset_reason = reason

    def reset(self, reason: str) -> None:
        """Drop queued frames and both windows; a new generation starts."""
        self.sync.reset(reason)  # calls _on_sync_reset

    def end_epoch(self, reason: str) -> list[WindowJob]:
        """Offline epoch boundary: pair what the queues can still pair, emit its windows, then :meth:`reset`.

        Unlike a regression seen live (which discards the queued frames), nothing that can pair is
        lost; the frames after the boundary start a new generation. Returns the windows emitted
        before the reset.
        """
        jobs = self.flush()
        self.reset(reason)
        return jobs

    # ------------------------------------------------------------------ input
    def add(self, side: str, stamp_ns: int, frame: np.ndarray) -> list[WindowJob]:
        """Offer one validated (C,) float32 frame; returns the windows that became due (usually 0 or 1)."""
        self._last_frame[side] = frame
        jobs = []
        for pair in self.sync.add(side, stamp_ns, frame):
            job = self._push(pair)
            if job is not None:
                jobs.append(job)
        return jobs

    def add_held(self, live_side: str, stamp_ns: int, frame: np.ndarray) -> list[WindowJob]:
        """Pair a frame of ``live_side`` with the other side's last frame, bypassing the synchronizer.

        Used while the other glove is stale under the ``flag`` policy; the emitted windows carry
        ``stale = True`` for the held side. The frame is also offered to the synchronizer, so that
        when the stale glove returns its first frames pair as usual. Returns [] when the other side
        never sent a frame.
        """
        other = "right" if live_side == "left" else "left"
        held = self._last_frame[other]
        jobs = self.add(live_side, stamp_ns, frame)  # normally no pair: the other side sends nothing
        if held is None:
            return jobs
        stamp = int(stamp_ns)
        left, right = (frame, held) if live_side == "left" else (held, frame)
        pair = Pair(stamp_ns=stamp, left_stamp_ns=stamp, right_stamp_ns=stamp, left=left, right=right)
        self._held_pairs += 1
        job = self._push(pair, stale=(other == "left", other == "right"))
        return jobs + ([job] if job is not None else [])

    def flush(self) -> list[WindowJob]:
        """End of stream: pair what can still be paired."""
        jobs = [self._push(p) for p in self.sync.flush()]
        return [j for j in jobs if j is not None]

    def _push(self, pair: Pair, stale: tuple[bool, bool] = (False, False)) -> WindowJob | None:
        stamp = pair.stamp_ns
        due = self._frames["left"].push(pair.left, stamp)
        due_r = self._frames["right"].push(pair.right, stamp)
        self._pair_ring.push(np.array([pair.left_stamp_ns, pair.right_stamp_ns, self.pairs_pushed], np.int64), stamp)
        if self.keep_pairs:
            self._pair_log.append((pair.left_stamp_ns, pair.right_stamp_ns, stamp))
        self.pairs_pushed += 1
        if due != due_r:  # both rings see the same stamps, so this cannot happen unless misused
            raise RuntimeError(f"StreamPipeline: left/right windows out of step at stamp {stamp} ns")
        if not due:
            return None
        meta = self._pair_ring.latest().T  # (3, T) view
        job = WindowJob(
            index=self.emitted,
            generation=self.generation,
            stamp_ns=stamp,
            left=np.array(self._frames["left"].latest()),
            right=np.array(self._frames["right"].latest()),
            left_stamps=np.array(meta[0]),
            right_stamps=np.array(meta[1]),
            pair_index=np.array(meta[2]),
            stale=stale,
        )
        self.emitted += 1
        return job


# ================================================================================ recorded streams


def _stamp_array(given: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(given)
    if a.ndim != 1 or not (a.size == 0 or np.issubdtype(a.dtype, np.integer)):
        raise ValueError(f"{name} must be a 1-D integer array of stamps (ns), got shape {a.shape} dtype {a.dtype}")
    return a.astype(np.int64, copy=False)


def merged_frames(left_stamps: np.ndarray, right_stamps: np.ndarray) -> Iterator[tuple[str, int]]:
    """Live arrival order: both streams interleaved by stamp, each keeping its own order (left first on ties).

    Args:
        left_stamps, right_stamps: (N_L,), (N_R,) int stamps (ns) in recording order.

    Yields:
        ``(side, index)`` into the given stream, N_L + N_R items.
    """
    i = j = 0
    nl, nr = len(left_stamps), len(right_stamps)
    while i < nl or j < nr:
        if j >= nr or (i < nl and left_stamps[i] <= right_stamps[j]):
            yield "left", i
            i += 1
        else:
            yield "right", j
            j += 1


def epoch_frames(left_stamps: np.ndarray, right_stamps: np.ndarray,
                 regression_tolerance_ns: int) -> Iterator[tuple[str, int, int]]:
    """Offline order: by epoch, then stamp, then side (left first), then recording order.

    Each stream's epochs come from :func:`~biview_touch_ros.sync.stream_epochs` (a new epoch at every
    stamp regression of that stream); the k-th epochs of both streams are merged. Among equal stamps
    of one side the recording order is kept, so the later copy of a duplicate is the one dropped.

    Args:
        left_stamps, right_stamps: (N_L,), (N_R,) int stamps (ns) in recording order.
        regression_tolerance_ns: the synchronizer's regression threshold.

    Yields:
        ``(side, index, epoch)``, N_L + N_R items, epochs non-decreasing.
    """
    ls = _stamp_array(left_stamps, "epoch_frames: left_stamps")
    rs = _stamp_array(right_stamps, "epoch_frames: right_stamps")
    stamps = np.concatenate([ls, rs])
    side_of = np.concatenate([np.zeros(ls.size, np.int64), np.ones(rs.size, np.int64)])
    index = np.concatenate([np.arange(ls.size), np.arange(rs.size)])
    epochs = np.concatenate([stream_epochs(ls, regression_tolerance_ns), stream_epochs(rs, regression_tolerance_ns)])
    for k in np.lexsort((index, side_of, stamps, epochs)).tolist():
        yield SIDES[side_of[k]], int(index[k]), int(epochs[k])


def stream_recording(pipe: StreamPipeline, left_stamps: np.ndarray, left_frames: np.ndarray,
                     right_stamps: np.ndarray, right_frames: np.ndarray,
                     order: FeedOrder = "arrival") -> Iterator[WindowJob]:
    """Feed two recorded streams through ``pipe`` in the given order (module docstring); yield its windows.

    Args:
        pipe: the pipeline (fresh, or continuing a previous recording).
        left_stamps, right_stamps: (N_L,), (N_R,) int stamps (ns) in recording order.
        left_frames, right_frames: (N_L, C), (N_R, C) float32 frames.
        order: ``"arrival"`` (as a live node receives them) or ``"epochs"`` (offline, flush at each
            stream's stamp regression).

    Yields:
        every :class:`WindowJob`, in emission order, ending with the ones the final flush releases.
    """
    if order not in FEED_ORDERS:
        raise ValueError(f"stream_recording: order must be one of {FEED_ORDERS}, got {order!r}")
    ls = _stamp_array(left_stamps, "stream_recording: left_stamps")
    rs = _stamp_array(right_stamps, "stream_recording: right_stamps")
    for side, st, fr in (("left", ls, left_frames), ("right", rs, right_frames)):
        if len(fr) != st.size:
            raise ValueError(f"stream_recording: {side} has {st.size} stamps but {len(fr)} frames")
    frames = {"left": left_frames, "right": right_frames}
    stamps = {"left": ls, "right": rs}
    if order == "arrival":
        for side, i in merged_frames(ls, rs):
            yield from pipe.add(side, int(stamps[side][i]), frames[side][i])
    else:
        current = 0
        for side, i, epoch in epoch_frames(ls, rs, pipe.sync.regression_tolerance_ns):
            if epoch != current:
                yield from pipe.end_epoch(f"recording epoch {epoch}: a stream's stamps went back (clock reset)")
                current = epoch
            yield from pipe.add(side, int(stamps[side][i]), frames[side][i])
    yield from pipe.flush()
