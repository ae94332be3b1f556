"""Glove frames -> synchronized pairs -> rolling windows: the one implementation of that path.

Used by the live inference node (frames arrive over DDS), the offline replay
(:func:`biview_touch_ros.train.replay.replay_bag`) and the window-cache builder
(:func:`biview_touch_ros.data.cache_writer.build_cache`), so all three form exactly the same windows;
all three configure it with one :class:`~biview_touch_ros.stream.settings.StreamSettings`
(:meth:`StreamPipeline.from_settings`), built from ``config/node.yaml``.

Shapes: C taxels per frame, T frames per window, S stride (pairs between two emitted windows),
P pairs pushed so far, N_L / N_R frames of a recorded left / right stream. Stamps are int64 ns.

:class:`StreamPipeline`: each glove frame first passes a :class:`~biview_touch_ros.stream.sync.StampGate`
(a stamp equal to its side's previous one is dropped as ``duplicate``; a single frame stamped far
from its side's stamps -- 0, +1 h -- is dropped as ``bad_stamp`` and resets nothing; a stamp jump
that the next ``outlier_confirm_frames`` frames confirm is a new timeline and passes on; counts in
:attr:`StreamPipeline.drops`), then is offered to the shared
:class:`~biview_touch_ros.stream.sync.TimeSynchronizer` (rate-aware when ``StreamSettings.min_spacing_ns``
> 1: a pair is released as soon as no frame that can still arrive could change it); each pair it
releases is pushed into two :class:`~biview_touch_ros.stream.window.RollingWindow` rings (one per hand,
(T, C) float32) plus one
(T, 3) int64 ring (each pair's left frame stamp, right frame stamp and pair index), and every S pairs a
:class:`WindowJob` with copies of both (T, C) windows is emitted. A stamp regression seen by the
synchronizer (bag loop, clock reset), an explicit :meth:`StreamPipeline.reset`,
:meth:`~StreamPipeline.restart_windows` or :meth:`~StreamPipeline.end_epoch` clears both windows and
starts a new *generation*; a gap between pair stamps above ``stale_gap_ns`` makes the rings restart
themselves. No window ever mixes frames from before and after a restart. Every pipeline reset is
logged in :attr:`StreamPipeline.reset_log` and reported to :attr:`StreamPipeline.on_reset`.

Resampling (``StreamSettings.resample``, the pipeline given the model's frame rate): every frame
the stamp gate passes on goes through its side's :class:`StreamResampler` before the synchronizer,
which turns a glove of any rate (100 Hz, 200 Hz, ...) into frames at the model's rate, on one time
grid shared by both sides (:class:`ResampleGrid`: multiples of the model's period from t = 0 ns,
rounded to integer ns by one rule), so resampled left and right frames carry identical stamps and
pair exactly (on arrival, with no wait: equal stamps settle at once; a rate-aware pipeline gives
the synchronizer the grid's spacing, which the resampled streams respect exactly). Each grid
stamp's frame is the linear interpolation of the two input frames around it,
emitted as soon as the input frame after it arrives; there is no extrapolation, and a gap above
``stale_gap_ns`` (or a stamp regression) is never interpolated across: the side's grid restarts.
Since both the live :meth:`StreamPipeline.add` and :func:`stream_recording` (both orders) pass
through the same step, the node, ``replay`` and the window cache resample identically; a frame
dropped before (decoding, the stamp gate) never reaches the resampler. Memory: one frame per side.

Stamp statistics: :attr:`StreamPipeline.pair_dt` (left - right stamp difference of the pairs: a
constant offset between the gloves shows here) and :meth:`StreamPipeline.pair_rate_hz` (the paired
input rate), checked against the model's frame rate by :func:`rate_mismatch`, the one rate rule of
the node, ``replay`` and ``windows``.

Recorded streams (:func:`stream_recording`) are fed in one of two orders:

* ``"arrival"`` (:func:`merged_frames`): both streams merged by stamp, each keeping its own
  recording order, as a live node would receive them. The replay uses it, so its predictions equal
  the node's on the same bag.
* ``"epochs"`` (:func:`epoch_frames`): offline only. Each stream is first split into epochs at its
  own stamp regressions (:func:`~biview_touch_ros.stream.sync.stream_epochs`, the synchronizer's rule);
  the k-th epochs of both streams are merged by stamp and, at the end of each epoch,
  :meth:`StreamPipeline.end_epoch` pairs what can still pair before the windows restart. A live
  synchronizer instead discards its queues at a regression, and loses the pairs interleaved
  around it. The window cache uses this order with an unbounded synchronizer queue (the whole
  recording is at hand, so the live memory bound is lifted). For in-order streams without a
  regression both orders give the same pairs and windows.

Both orders apply the live stamp gate's rule to each recorded stream first
(:func:`~biview_touch_ros.stream.sync.screen_stamps`: a side's verdicts depend only on its own frames, in
recording order, so they are the live ones): a dropped frame is merged where it was recorded, not
where its bad stamp would sort it, and in ``"epochs"`` order only confirmed regressions start an epoch.

No ROS import here: this module is part of the ML core.
"""

from __future__ import annotations

import collections
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from fractions import Fraction
from typing import Any, Literal

import numpy as np

from biview_touch_ros.core.frame_faults import DropCounts
from biview_touch_ros.stream.glove_input import reading_fault
from biview_touch_ros.stream.settings import StreamSettings
from biview_touch_ros.stream.sync import (
    DEFAULT_MIN_SPACING_NS,
    DEFAULT_OUTLIER_CONFIRM_FRAMES,
    DEFAULT_OUTLIER_NS,
    DEFAULT_QUEUE_SIZE,
    DEFAULT_REGRESSION_TOLERANCE_NS,
    SIDES,
    Pair,
    StampGate,
    TimeSynchronizer,
    screen_stamps,
    stream_epochs,
)
from biview_touch_ros.stream.window import RollingWindow

FeedOrder = Literal["arrival", "epochs"]
FEED_ORDERS: tuple[str, ...] = ("arrival", "epochs")


def rate_mismatch(measured_hz: float | None, model_hz: float, tolerance: float) -> str | None:
    """The one rate rule (node, ``replay``, ``windows``): a message when the paired input rate is not the model's.

    Args:
        measured_hz: the measured paired input rate (:meth:`StreamPipeline.pair_rate_hz`), None when
            too few pairs were seen to tell.
        model_hz: the rate the model was trained at (the checkpoint's frame rate), Hz > 0.
        tolerance: largest accepted relative deviation ``|measured / model - 1|`` (``StreamSettings.rate_tolerance``).

    Returns:
        None when ``measured_hz`` is None or within the tolerance; else a message naming both rates,
        e.g. ``"paired input rate 100.0 Hz differs from the model's 60.0 Hz by 67 % (tolerance 5 %)"``.
    """
    if measured_hz is None:
        return None
    if not model_hz > 0:
        raise ValueError(f"rate_mismatch: model_hz must be > 0, got {model_hz!r}")
    deviation = abs(float(measured_hz) / float(model_hz) - 1.0)
    if deviation <= tolerance + 1e-12:  # a deviation of exactly the tolerance is accepted (despite rounding)
        return None
    return (f"paired input rate {float(measured_hz):.1f} Hz differs from the model's {float(model_hz):.1f} Hz"
            f" by {deviation * 100:.0f} % (tolerance {tolerance * 100:g} %)")


#: pair stamps kept for :meth:`StreamPipeline.pair_rate_hz` (about 4 s at 60 Hz)
RATE_RING = 256
#: intervals per span of the rate estimate (spans of k intervals average out per-frame jitter)
RATE_SPAN = 8
#: fewest pairs :meth:`StreamPipeline.pair_rate_hz` measures a rate from
MIN_RATE_PAIRS = 3
#: entries kept in :attr:`StreamPipeline.reset_log`
RESET_LOG_LEN = 32
#: recent stamp spacings per side whose median is the usual spacing of ``count_lost``
LOST_SPACINGS = 32
#: fewest spacings seen before a gap counts lost frames
LOST_MIN_SPACINGS = 8


def span_rate_hz(stamps: np.ndarray) -> float | None:
    """Rate (Hz) of increasing stamps (ns): 1e9 / median over ``(t[i + k] - t[i]) / k``, k = min(8, n - 1).

    Spans over gaps, drops or resets are a minority and fall out of the median (spans <= 0 are
    ignored). None for fewer than :data:`MIN_RATE_PAIRS` stamps.
    """
    st = np.asarray(stamps, dtype=np.int64)
    n = st.size
    if n < MIN_RATE_PAIRS:
        return None
    k = min(RATE_SPAN, n - 1)
    spans = (st[k:] - st[:-k]) / k
    spans = spans[spans > 0]
    return 1e9 / float(np.median(spans)) if spans.size else None


#: largest denominator of a model rate written as a fraction (59.94 Hz -> 2997 / 50 Hz)
RATE_DENOMINATOR = 1_000_000


class ResampleGrid:
    """The resampling time grid: stamp k is ``k`` model periods after t = 0 ns, rounded to integer ns.

    ``stamp(k) = round(k * 1e9 / rate_hz)`` (halves up), computed exactly in integers with the rate
    as a fraction (denominator <= :data:`RATE_DENOMINATOR`), so every side, every run and every
    machine gets the same grid stamps.

    Args:
        rate_hz: the model's frame rate (Hz), > 0 and at most 1e9 (a period of at least 1 ns).
    """

    def __init__(self, rate_hz: float) -> None:
        rate = float(rate_hz)
        if not (np.isfinite(rate) and 0 < rate <= 1e9):
            raise ValueError(f"ResampleGrid: rate_hz must be a finite rate in (0, 1e9] Hz, got {rate_hz!r}")
        frac = Fraction(rate).limit_denominator(RATE_DENOMINATOR)
        if frac <= 0:
            raise ValueError(f"ResampleGrid: rate_hz {rate_hz!r} is too small")
        self.rate_hz = rate
        self._num = frac.numerator  # rate = num / den Hz, so the period is 1e9 * den / num ns
        self._den = frac.denominator

    @property
    def period_ns(self) -> float:
        """The grid period (ns, not rounded)."""
        return 1e9 * self._den / self._num

    @property
    def min_spacing_ns(self) -> int:
        """The least spacing of two grid stamps (ns): the period rounded down (stamps are rounded to ns)."""
        return (10**9 * self._den) // self._num

    def stamp(self, k: int) -> int:
        """Grid stamp ``k`` (ns)."""
        return (2 * int(k) * 10**9 * self._den + self._num) // (2 * self._num)

    def index_at_or_after(self, stamp_ns: int) -> int:
        """The smallest ``k`` with ``stamp(k) >= stamp_ns``."""
        t = int(stamp_ns)
        k = (t * self._num) // (10**9 * self._den)
        while self.stamp(k) < t:
            k += 1
        while self.stamp(k - 1) >= t:
            k -= 1
        return k


class StreamResampler:
    """One glove's frames, at any rate, -> frames on a :class:`ResampleGrid` (the model's rate).

    Linear interpolation on stamps: for each grid stamp g with ``t_a < g <= t_b`` between two
    consecutive input frames (t_a, x_a), (t_b, x_b), the output is
    ``(1 - w) * x_a + w * x_b`` with ``w = (g - t_a) / (t_b - t_a)`` (computed in float64, returned as
    (C,) float32; exactly ``x_b`` when ``g == t_b``). A grid stamp is emitted as soon as the input
    frame after it (or at it) arrives. No extrapolation: grid stamps before the first frame of a
    run or after its last are not produced. The grid *restarts* (the previous frame is forgotten,
    nothing is interpolated across) at a forward gap ``t_b - t_a > max_gap_ns`` and at a stamp
    regression ``t_b < t_a - regression_tolerance_ns`` (a new timeline); a frame stamped at or before
    the previous one but within the tolerance (out of order, or a repeated stamp) is discarded and
    counted in :attr:`late`. Memory: the previous frame only. Not thread-safe.

    Unused frames are counted when the next frame arrives (or at :meth:`reset` / a restart): a frame
    no grid frame depends on (no grid stamp in ``(t_prev, t]`` nor in ``(t, t_next]`` of its run) is
    :attr:`downsampled` while such frames number at most ``accepted - 2 * emitted`` (each grid frame
    uses at most two input frames, so a glove faster than the grid must leave that many out), else
    :attr:`resampled_away` (frames the rate ratio does not explain: bursts of frames stamped on
    arrival, whose stamps crowd together); :attr:`late` frames are resampled away too.

    Args:
        grid: the time grid (shared by both sides of a pipeline, so their stamps coincide).
        max_gap_ns: largest input gap that is interpolated across, ns > 0.
        regression_tolerance_ns: a backward step larger than this is a new timeline, ns >= 0.

    Attributes:
        received, emitted: input frames offered / grid frames returned.
        late: input frames discarded as older than (or as old as) the previous one.
        restarts: grid restarts after a gap or a regression (not counting the first frame).
        downsampled: unused frames the rate ratio explains (the glove is faster than the grid).
        resampled_away: unused frames beyond those, plus the :attr:`late` ones.
    """

    def __init__(self, grid: ResampleGrid, max_gap_ns: int,
                 regression_tolerance_ns: int = DEFAULT_REGRESSION_TOLERANCE_NS) -> None:
        if int(max_gap_ns) <= 0:
            raise ValueError(f"StreamResampler: max_gap_ns must be > 0, got {max_gap_ns!r}")
        self.grid = grid
        self.max_gap_ns = int(max_gap_ns)
        self.regression_tolerance_ns = int(regression_tolerance_ns)
        self.received = 0
        self.emitted = 0
        self.late = 0
        self.restarts = 0
        self.downsampled = 0
        self.resampled_away = 0
        self._t: int | None = None
        self.reset()

    def reset(self) -> None:
        """Forget the previous frame: the next frame starts the grid anew (counters are kept)."""
        if self._t is not None and not self._prev_emitted:
            self._unused()
        self._t = None
        self._x: np.ndarray | None = None
        self._k = 0  # index of the next grid stamp to emit
        self._prev_emitted = False  # whether the previous frame's arrival emitted a grid frame

    def _unused(self) -> None:
        """Count one frame no grid frame depends on: downsampled within the rate ratio's share, else resampled away."""
        if self.downsampled < (self.received - self.late) - 2 * self.emitted:
            self.downsampled += 1
        else:
            self.resampled_away += 1

    def add(self, stamp_ns: int, frame: np.ndarray) -> list[tuple[int, np.ndarray]]:
        """Offer one (C,) frame stamped ``stamp_ns`` (ns); returns the grid frames now due.

        Returns:
            ``[(grid stamp ns, (C,) float32 frame)]``, stamps increasing (usually 0 or 1 items; more
            when the input is slower than the grid).
        """
        t = int(stamp_ns)
        x = np.array(frame, dtype=np.float32)  # a copy: the caller may reuse its buffer
        self.received += 1
        grid = self.grid
        out: list[tuple[int, np.ndarray]] = []
        if self._t is None or t < self._t - self.regression_tolerance_ns or t - self._t > self.max_gap_ns:
            if self._t is not None:
                self.restarts += 1
                if not self._prev_emitted:
                    self._unused()
            self._k = grid.index_at_or_after(t)
            if grid.stamp(self._k) == t:
                out.append((t, x.copy()))
                self._k += 1
        elif t <= self._t:
            self.late += 1
            self.resampled_away += 1
            return out
        else:
            g = grid.stamp(self._k)
            if g <= t:
                ta, span = self._t, t - self._t
                xa, xb = self._x.astype(np.float64), x.astype(np.float64)
                while g <= t:
                    if g == t:
                        out.append((g, x.copy()))
                    else:
                        w = (g - ta) / span
                        out.append((g, ((1.0 - w) * xa + w * xb).astype(np.float32)))
                    self._k += 1
                    g = grid.stamp(self._k)
            if not out and not self._prev_emitted:
                self._unused()  # the previous frame: no grid stamp before it, none after it
        self._t, self._x = t, x
        self.emitted += len(out)
        self._prev_emitted = bool(out)
        return out

    def stats(self) -> dict[str, int]:
        """``{"received", "emitted", "late", "restarts", "downsampled", "resampled_away"}``."""
        return {"received": self.received, "emitted": self.emitted, "late": self.late, "restarts": self.restarts,
                "downsampled": self.downsampled, "resampled_away": self.resampled_away}


class PairDtStats:
    """left - right stamp difference of the synchronized pairs, in bounded memory.

    Mean and largest |dt| run over every pair; median and p95 of |dt| over the last ``recent`` pairs.

    Args:
        recent: pairs kept for the median / p95 (>= 1).
    """

    def __init__(self, recent: int = 1000) -> None:
        self._recent: collections.deque[int] = collections.deque(maxlen=max(1, int(recent)))
        self.n = 0
        self._sum = 0
        self._max_abs = 0

    def add(self, dt_ns: int) -> None:
        """Count one pair's left - right stamp difference (ns)."""
        dt = int(dt_ns)
        self._recent.append(dt)
        self.n += 1
        self._sum += dt
        self._max_abs = max(self._max_abs, abs(dt))

    def summary(self) -> dict[str, float | int | None]:
        """``{"n", "mean_ms", "median_ms", "p95_abs_ms", "max_abs_ms"}`` (ms; None when no pair was seen).

        ``n``, ``mean_ms`` and ``max_abs_ms`` cover every pair; ``median_ms`` (signed) and
        ``p95_abs_ms`` the most recent ones.
        """
        if not self.n:
            return {"n": 0, "mean_ms": None, "median_ms": None, "p95_abs_ms": None, "max_abs_ms": None}
        recent = np.fromiter(self._recent, dtype=np.int64, count=len(self._recent))
        return {
            "n": self.n,
            "mean_ms": self._sum / self.n / 1e6,
            "median_ms": float(np.median(recent)) / 1e6,
            "p95_abs_ms": float(np.percentile(np.abs(recent), 95)) / 1e6,
            "max_abs_ms": self._max_abs / 1e6,
        }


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
    Everything after ``stride`` is a keyword (the settings' one way in: :meth:`from_settings`).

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
        outlier_ns: forward stamp jump that makes a frame suspect (:class:`~.sync.StampGate`), ns.
        outlier_confirm_frames: consecutive frames that confirm a stamp jump as a new timeline; a
            shorter jump is dropped as ``bad_stamp`` (1: every jump is passed on, the old behaviour).
        resample_hz: None (default): frames pair as they come. A rate (Hz, the model's): every frame
            the stamp gate passes on is first resampled onto the one :class:`ResampleGrid` of that
            rate by its side's :class:`StreamResampler` (a gap above ``stale_gap_ns``, or above
            ``outlier_ns`` when that is None, is not interpolated across).
        reading_range: ``(lo, hi)``: a frame with a reading outside it (or NaN / inf) is dropped before the
            stamp gate as ``out_of_range`` (``non_finite``; :func:`~.glove_input.reading_fault`);
            None: only NaN / inf are.
        count_lost: the stamps are sample times: a gap of more than 1.5 of the side's usual spacing (the
            median of its last :data:`LOST_SPACINGS` spacings), up to the restart gap, counts the frames
            missing in it as ``lost`` (``round(gap / spacing) - 1``).
        min_spacing_ns: least spacing of two consecutive stamps of one glove (ns >= 1), the
            synchronizer's rate-aware settling (:mod:`biview_touch_ros.stream.sync`); 1 (default): none.
            When resampling, a rate-aware pipeline (``min_spacing_ns`` > 1) gives the synchronizer the
            grid's own spacing (:attr:`ResampleGrid.min_spacing_ns`) instead: the grid is exactly
            periodic whatever the glove's rate and jitter.

    Attributes:
        drops: frames the pipeline itself dropped, per side (``"left"`` / ``"right"``): ``out_of_range`` /
            ``non_finite`` (readings no glove reports), ``duplicate`` (stamp equal to the side's previous one),
            ``bad_stamp`` (stamp outliers, never confirmed), ``downsampled`` / ``resampled_away`` (frames the
            resampler did not use) and ``lost`` (frames missing in a stamp gap, ``count_lost``).
            Frames the synchronizer drops are in ``sync.stats``.
        pair_dt: :class:`PairDtStats` of the synchronized pairs' left - right stamp difference.
        on_reset: None, or called with the reason once per pipeline reset (each :attr:`resets`
            increment: a confirmed stamp regression, :meth:`reset`, :meth:`end_epoch`, :meth:`restart_windows`).
        reset_log: the last :data:`RESET_LOG_LEN` resets as ``(stamp_ns, reason)``, oldest first
            (stamp: the frame that caused it, else the last stamp passed to the synchronizer; 0 before any).
        resample_hz: the resampling rate (Hz), None when not resampling.
        resamplers: ``{"left": StreamResampler, "right": StreamResampler}`` sharing one grid, or None.
    """

    def __init__(
        self,
        num_taxels: int,
        window: int,
        stride: int,
        *,
        slop_ns: int,
        queue_size: int = DEFAULT_QUEUE_SIZE,
        regression_tolerance_ns: int = DEFAULT_REGRESSION_TOLERANCE_NS,
        stale_gap_ns: int | None = None,
        keep_pairs: bool = False,
        outlier_ns: int = DEFAULT_OUTLIER_NS,
        outlier_confirm_frames: int = DEFAULT_OUTLIER_CONFIRM_FRAMES,
        resample_hz: float | None = None,
        min_spacing_ns: int = DEFAULT_MIN_SPACING_NS,
        reading_range: tuple[float, float] | None = None,
        count_lost: bool = False,
    ) -> None:
        self.num_taxels = int(num_taxels)
        self.reading_range = (-np.inf, np.inf) if reading_range is None else tuple(map(float, reading_range))
        self.count_lost = bool(count_lost)
        self._spacings: dict[str, collections.deque[int]] = {s: collections.deque(maxlen=LOST_SPACINGS) for s in SIDES}
        self._last_stamp: dict[str, int | None] = {s: None for s in SIDES}
        self._unusable = {s: 0 for s in SIDES}  # frames received but dropped before the pipeline, since the last
        self.last_drop = ""  # why the frame last offered was dropped ("" if it passed; its text for logs)
        self.window = int(window)
        self.stride = int(stride)
        grid = None if resample_hz is None else ResampleGrid(float(resample_hz))
        if grid is not None and int(min_spacing_ns) > DEFAULT_MIN_SPACING_NS:
            min_spacing_ns = grid.min_spacing_ns  # the resampled stream's spacing, not the glove's
        self.sync = TimeSynchronizer(slop_ns, queue_size=queue_size, on_reset=self._on_sync_reset,
                                     regression_tolerance_ns=regression_tolerance_ns, min_spacing_ns=min_spacing_ns)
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
        self.gate = StampGate(outlier_ns, regression_tolerance_ns, outlier_confirm_frames)
        self.drops = DropCounts(SIDES)
        self.pair_dt = PairDtStats()
        self._pair_times: collections.deque[int] = collections.deque(maxlen=RATE_RING)
        self.on_reset: Callable[[str], None] | None = None
        self.reset_log: list[tuple[int, str]] = []
        self._stamp_now = 0  # the stamp being offered (or the newest one): reset_log's stamp
        self.resample_hz = None if resample_hz is None else float(resample_hz)
        self.resamplers: dict[str, StreamResampler] | None = None
        self._max_gap_ns = max(1, int(outlier_ns if stale_gap_ns is None else stale_gap_ns))
        if grid is not None:
            self.resamplers = {s: StreamResampler(grid, self._max_gap_ns, regression_tolerance_ns) for s in SIDES}

    @classmethod
    def from_settings(cls, settings: StreamSettings, num_taxels: int, *, queue_size: int | None = None,
                      keep_pairs: bool = False, model_rate_hz: float | None = None) -> StreamPipeline:
        """The pipeline ``settings`` describe (T, S, slop, queue bound, regression tolerance, restart gap, outliers,
        minimum frame spacing, resampling).

        Args:
            settings: the stream settings.
            num_taxels: C.
            queue_size: replaces ``settings.queue_size`` (offline: the whole recording, i.e. no bound).
            keep_pairs: remember every pair's stamps (:meth:`pair_stamps`).
            model_rate_hz: the model's frame rate (Hz: the node's Predictor's ``frame_rate_hz``, the
                replayed checkpoint's, the window cache's ``rate_hz``): the resampling rate when
                ``settings.resample``; required then, unused otherwise.

        Raises:
            ValueError: ``settings.resample`` without a ``model_rate_hz``.
        """
        if settings.resample and model_rate_hz is None:
            raise ValueError("StreamPipeline.from_settings: resample is on but no model_rate_hz was given "
                             "(the rate to resample the gloves to)")
        return cls(num_taxels, settings.window, settings.stride, slop_ns=settings.slop_ns,
                   queue_size=settings.queue_size if queue_size is None else queue_size,
                   regression_tolerance_ns=settings.regression_tolerance_ns, stale_gap_ns=settings.stale_gap_ns,
                   keep_pairs=keep_pairs, outlier_ns=settings.outlier_ns,
                   outlier_confirm_frames=settings.outlier_confirm_frames,
                   resample_hz=model_rate_hz if settings.resample else None, min_spacing_ns=settings.min_spacing_ns,
                   reading_range=(settings.reading_min, settings.reading_max), count_lost=settings.sample_stamped)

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
        """The newest frame passed on for ``side`` (held for the ``flag`` staleness policy), or None."""
        return self._last_frame[side]

    def resample_stats(self) -> dict[str, dict[str, int]] | None:
        """Per side :meth:`StreamResampler.stats`, or None when not resampling."""
        if self.resamplers is None:
            return None
        return {s: r.stats() for s, r in self.resamplers.items()}

    def pair_rate_hz(self) -> float | None:
        """Measured paired input rate (Hz) over the recent pairs (:func:`span_rate_hz`); None with too few pairs."""
        return span_rate_hz(np.fromiter(self._pair_times, dtype=np.int64, count=len(self._pair_times)))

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
        self.reset_log.append((self._stamp_now, reason))
        del self.reset_log[:-RESET_LOG_LEN]
        if self.on_reset is not None:
            self.on_reset(reason)

    def reset(self, reason: str) -> None:
        """Drop queued frames and both windows, forget the stamp history; a new generation starts.

        Frames the stamp gate still held back (an unconfirmed jump) are dropped as ``bad_stamp``;
        the resamplers forget their previous frames (their grids restart).
        """
        self._count_drops(self.gate.clear())
        if self.resamplers is not None:
            for side, r in self.resamplers.items():
                before = (r.downsampled, r.resampled_away)
                r.reset()
                self._count_resampled(side, r, before)
        for side in SIDES:
            self._spacings[side].clear()
            self._last_stamp[side] = None
            self._unusable[side] = 0
        self.sync.reset(reason)  # calls _on_sync_reset

    def _count_drops(self, dropped: list) -> None:
        for side, *_, reason in dropped:
            self.drops.add(side, reason)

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
        """Offer one validated (C,) float32 frame; returns the windows that became due (usually 0 or 1).

        The frame first passes the stamp gate (:class:`~biview_touch_ros.stream.sync.StampGate`): a
        duplicate stamp or an outlier is dropped (:attr:`drops`), a stamp jump is held back until
        the next frames confirm it; what passes is resampled (when :attr:`resample_hz` is set) and
        reaches the synchronizer.
        """
        return self._offer(side, stamp_ns, frame)[0]

    def _offer(self, side: str, stamp_ns: int,
               frame: np.ndarray) -> tuple[list[WindowJob], list[tuple[int, np.ndarray]]]:
        """:meth:`add`, also returning the ``(stamp, frame)`` passed on to the synchronizer (resampled, if so)."""
        if side not in SIDES:
            raise ValueError(f"StreamPipeline.add: side must be 'left' or 'right', got {side!r}")
        stamp = int(stamp_ns)
        self.last_drop = ""
        if self._refused(side, frame):
            self._unusable[side] += 1
            return [], []
        released, dropped = self.gate.offer(side, stamp, frame)
        for _, _, reason in dropped:
            self.drops.add(side, reason)
            self._unusable[side] += 1
        jobs: list[WindowJob] = []
        passed: list[tuple[int, np.ndarray]] = []
        for st, fr in released:
            if self.count_lost:
                self._count_lost(side, st)  # the frames the stamp gate passes on, in the side's order
            j, p = self._screened(side, st, fr)
            jobs += j
            passed += p
        return jobs, passed

    def _refused(self, side: str, frame: np.ndarray) -> bool:
        """A frame no glove can report (:func:`reading_fault`): counted, :attr:`last_drop` says why."""
        lo, hi = self.reading_range
        fault = reading_fault(frame, lo, hi)
        if fault is None:
            return False
        self.drops.add(side, fault[0])
        self.last_drop = f"{fault[0]}: {fault[1]}"
        return True

    def _count_lost(self, side: str, stamp: int) -> None:
        """``count_lost``: the frames missing in the gap before ``stamp`` (a frame the stamp gate passed on).

        Frames received since the last one but dropped (reading range, stamp gate, decoding:
        :meth:`note_unusable`) are no loss. A step back starts the spacing history anew (a new timeline).
        """
        last, self._last_stamp[side] = self._last_stamp[side], stamp
        if last is None or stamp <= last:
            if last is not None and stamp < last:
                self._spacings[side].clear()  # a new timeline
            return
        dt, spacings = stamp - last, self._spacings[side]
        unusable, self._unusable[side] = self._unusable[side], 0
        if len(spacings) >= LOST_MIN_SPACINGS and dt <= self._max_gap_ns:
            ordered = sorted(spacings)  # <= LOST_SPACINGS ints: sorting in Python is ~10x cheaper than np.median
            usual = (ordered[len(ordered) // 2] + ordered[(len(ordered) - 1) // 2]) / 2.0
            if dt > 1.5 * usual:
                missing = int(round(dt / usual)) - 1 - unusable  # frames dropped before us are no loss
                if missing > 0:
                    self.drops.add(side, "lost", missing)
                return  # a gap is not a spacing
        spacings.append(dt)

    def note_unusable(self, side: str, n: int = 1) -> None:
        """``n`` frames of ``side`` were received but dropped before the pipeline (decoding): the next stamp gap
        does not count them as ``lost``."""
        self._unusable[side] += int(n)

    def _count_resampled(self, side: str, r: StreamResampler, before: tuple[int, int]) -> None:
        for reason, was, now in (("downsampled", before[0], r.downsampled),
                                 ("resampled_away", before[1], r.resampled_away)):
            if now != was:
                self.drops.add(side, reason, now - was)

    def _add_screened(self, side: str, stamp: int, frame: np.ndarray) -> list[WindowJob]:
        """One frame that passed the stamp gate: resample it (if so), hand the result to the synchronizer."""
        return self._screened(side, stamp, frame)[0]

    def _screened(self, side: str, stamp: int,
                  frame: np.ndarray) -> tuple[list[WindowJob], list[tuple[int, np.ndarray]]]:
        """:meth:`_add_screened`, also returning the ``(stamp, frame)`` handed to the synchronizer."""
        if self.resamplers is None:
            return self._to_sync(side, stamp, frame), [(stamp, frame)]
        self._stamp_now = stamp
        r = self.resamplers[side]
        before = (r.downsampled, r.resampled_away)
        samples = r.add(stamp, frame)
        self._count_resampled(side, r, before)
        jobs = []
        for st, fr in samples:
            jobs += self._to_sync(side, st, fr)
        return jobs, samples

    def _to_sync(self, side: str, stamp: int, frame: np.ndarray) -> list[WindowJob]:
        """Hand one frame to the synchronizer; push its pairs."""
        self._last_frame[side] = frame
        self._stamp_now = stamp
        jobs = []
        for pair in self.sync.add(side, stamp, frame):
            job = self._push(pair)
            if job is not None:
                jobs.append(job)
        return jobs

    def add_held(self, live_side: str, stamp_ns: int, frame: np.ndarray) -> list[WindowJob]:
        """Pair a frame of ``live_side`` with the other side's last frame, bypassing the synchronizer.

        Used while the other glove is stale under the ``flag`` policy; the emitted windows carry
        ``stale = True`` for the held side. The frame is also offered to the synchronizer, so that
        when the stale glove returns its first frames pair as usual. When resampling, each grid
        frame of ``live_side`` makes one held pair. Returns [] when the other side never sent a frame.
        """
        other = "right" if live_side == "left" else "left"
        held = self._last_frame[other]
        # normally no pair: the other side sends nothing. A frame the stamp gate drops or holds
        # back makes no held pair either (a confirmed jump's frames all make one); resampled, the
        # grid frames it completes do.
        jobs, passed = self._offer(live_side, stamp_ns, frame)
        if held is None or not passed:
            return jobs
        for stamp, live in passed:
            left, right = (live, held) if live_side == "left" else (held, live)
            pair = Pair(stamp_ns=stamp, left_stamp_ns=stamp, right_stamp_ns=stamp, left=left, right=right)
            self._held_pairs += 1
            job = self._push(pair, stale=(other == "left", other == "right"))
            if job is not None:
                jobs.append(job)
        return jobs

    def flush(self) -> list[WindowJob]:
        """End of stream: pair what can still be paired (held-back stamp jumps are dropped as ``bad_stamp``)."""
        self._count_drops(self.gate.flush())
        jobs = [self._push(p) for p in self.sync.flush()]
        return [j for j in jobs if j is not None]

    def _push(self, pair: Pair, stale: tuple[bool, bool] = (False, False)) -> WindowJob | None:
        stamp = pair.stamp_ns
        due = self._frames["left"].push(pair.left, stamp)
        due_r = self._frames["right"].push(pair.right, stamp)
        self._pair_ring.push(np.array([pair.left_stamp_ns, pair.right_stamp_ns, self.pairs_pushed], np.int64), stamp)
        if self.keep_pairs:
            self._pair_log.append((pair.left_stamp_ns, pair.right_stamp_ns, stamp))
        if stale == (False, False):
            self.pair_dt.add(pair.left_stamp_ns - pair.right_stamp_ns)
        self._pair_times.append(stamp)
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

    Each stream's epochs come from :func:`~biview_touch_ros.stream.sync.stream_epochs` (a new epoch at every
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
                     order: FeedOrder = "arrival", sources: Mapping[str, Any] | None = None) -> Iterator[WindowJob]:
    """Feed two recorded streams through ``pipe`` in the given order (module docstring); yield its windows.

    Args:
        pipe: the pipeline (fresh, or continuing a previous recording).
        left_stamps, right_stamps: (N_L,), (N_R,) int stamps (ns) in recording order.
        left_frames, right_frames: (N_L, C), (N_R, C) float32 frames.
        order: ``"arrival"`` (as a live node receives them) or ``"epochs"`` (offline, flush at each
            stream's stamp regression).
        sources: per side the decoded topic the frames come from (a
            :class:`~biview_touch_ros.data.bagio.TopicStream`: ``stamp_source``, ``read``, ``dropped_index``):
            stamp gaps count ``lost`` frames only for header stamps, and never for messages the reader dropped.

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
    before = {side: np.zeros(stamps[side].size, np.int64) for side in SIDES}  # frames the reader dropped
    if sources is not None:
        pipe.count_lost = pipe.count_lost and all(sources[side].stamp_source == "header" for side in SIDES)
        before = {side: unusable_before(sources[side].read, sources[side].dropped_index) for side in SIDES}
    if order == "arrival":
        yield from _feed_arrival(pipe, stamps, frames, before)
    else:
        yield from _feed_epochs(pipe, stamps, frames, before)
    yield from pipe.flush()


def _feed_arrival(pipe: StreamPipeline, stamps: dict[str, np.ndarray], frames: dict[str, np.ndarray],
                  before: dict[str, np.ndarray]) -> Iterator[WindowJob]:
    """``"arrival"`` order: frame by frame through :meth:`StreamPipeline.add`, as live."""
    g = pipe.gate
    keys = {}
    for side in SIDES:  # a dropped frame arrives where it was recorded, not where its bad stamp would sort it
        verdict = screen_stamps(stamps[side], g.outlier_ns, g.regression_tolerance_ns, g.confirm_frames)
        keys[side] = _arrival_keys(stamps[side], verdict == "")
    for side, i in merged_frames(keys["left"], keys["right"]):
        if before[side][i]:
            pipe.note_unusable(side, int(before[side][i]))
        yield from pipe.add(side, int(stamps[side][i]), frames[side][i])


def _feed_epochs(pipe: StreamPipeline, stamps: dict[str, np.ndarray], frames: dict[str, np.ndarray],
                 before: dict[str, np.ndarray]) -> Iterator[WindowJob]:
    """``"epochs"`` order: the live rules applied per stream up front (reading range, stamp gate, losses), then
    the kept frames by epoch, flushing at each epoch's end."""
    fault_free = {side: _reading_ok(pipe, frames[side]) for side in SIDES}
    frames, stamps = _screen_readings(pipe, stamps, frames)  # live, such frames never reach the stamp gate
    g = pipe.gate
    kept = {}
    for side in SIDES:
        verdict = screen_stamps(stamps[side], g.outlier_ns, g.regression_tolerance_ns, g.confirm_frames)
        for reason in verdict[verdict != ""].tolist():
            pipe.drops.add(side, reason)
        ok = verdict == ""
        kept[side] = np.flatnonzero(ok)
        if pipe.count_lost:  # the live rule, on each side's kept frames in recording (= arrival) order
            unusable = _fold_unusable(_fold_unusable(before[side], fault_free[side]), ok)
            for st, n in zip(stamps[side][ok].tolist(), unusable.tolist(), strict=True):
                pipe.note_unusable(side, n)
                pipe._count_lost(side, st)
            pipe._last_stamp[side] = None  # counted up front: what follows starts its own history
            pipe._spacings[side].clear()
    ls, rs = stamps["left"], stamps["right"]
    current = 0
    for side, k, epoch in epoch_frames(ls[kept["left"]], rs[kept["right"]], pipe.sync.regression_tolerance_ns):
        if epoch != current:
            yield from pipe.end_epoch(f"recording epoch {epoch}: a stream's stamps went back (clock reset)")
            current = epoch
        i = int(kept[side][k])
        yield from pipe._add_screened(side, int(stamps[side][i]), frames[side][i])


def unusable_before(read: int, dropped_index: np.ndarray) -> np.ndarray:
    """(N_kept,) int64: how many dropped messages of a topic of ``read`` messages came right before each kept one."""
    kept = np.setdiff1d(np.arange(int(read), dtype=np.int64), np.asarray(dropped_index, np.int64))
    return np.diff(kept, prepend=-1) - 1


def _reading_ok(pipe: StreamPipeline, frames: np.ndarray) -> np.ndarray:
    """(N,) bool: the recorded frames a glove can report (finite, inside ``pipe.reading_range``)."""
    fr = np.asarray(frames)
    if not fr.size:
        return np.ones(len(fr), bool)
    lo, hi = pipe.reading_range
    with np.errstate(invalid="ignore"):
        return np.isfinite(fr).all(axis=1) & (fr >= lo).all(axis=1) & (fr <= hi).all(axis=1)


def _fold_unusable(before: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Per kept frame (``keep``), the unusable frames right before it: its own ``before`` plus the dropped frames
    (and theirs) since the previous kept one."""
    total = np.asarray(before, np.int64) + (~keep).astype(np.int64)  # a dropped frame is itself one
    csum = np.concatenate([[0], np.cumsum(total)])
    idx = np.flatnonzero(keep)
    prev = np.concatenate([[-1], idx[:-1]])
    return csum[idx + 1] - csum[prev + 1]


def _screen_readings(pipe: StreamPipeline, stamps: dict[str, np.ndarray],
                     frames: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Drop (and count in ``pipe.drops``) the recorded frames no glove reports, as live before the stamp gate."""
    lo, hi = pipe.reading_range
    for side in SIDES:
        fr = np.asarray(frames[side])
        good = _reading_ok(pipe, fr)
        if good.all():
            continue
        for i in np.flatnonzero(~good).tolist():
            pipe.drops.add(side, reading_fault(fr[i], lo, hi)[0])
        stamps[side], frames[side] = stamps[side][good], fr[good]
    return frames, stamps


def _arrival_keys(stamps: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Merge keys of one stream: its stamps, a dropped frame's replaced by its recording neighbour's (previous kept)."""
    keys = stamps.copy()
    if keep.all():
        return keys
    idx = np.where(keep, np.arange(keys.size), -1)
    prev = np.maximum.accumulate(idx)  # latest kept index at or before each frame
    has = prev >= 0
    keys[has] = stamps[prev[has]]
    if not has.all() and keep.any():
        keys[~has] = stamps[int(np.flatnonzero(keep)[0])]  # leading dropped frames: the first kept one's
    return keys
