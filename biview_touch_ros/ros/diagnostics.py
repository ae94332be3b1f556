"""``/diagnostics`` of the inference node: bounded-memory meters, fault monitors and the DiagnosticArray they become.

Meters (thread-safe, bounded memory, no ROS): :class:`RateMeter` (events per second over a sliding
window), :class:`SampleStats` (p50 / p99 over the last N samples), :class:`WindowedCounts`
(cumulative counters -> their increase over the last ``window_s``), :class:`StallTimer` (how long an
output has not followed inputs that keep arriving), :class:`KeyedThrottle` (log throttling per key,
e.g. per drop reason, not per call site). :class:`FaultMonitor` combines them into the node's
fault picture, judged against :class:`FaultLimits` (the ``diagnostics.*`` parameters).

:func:`build_diagnostics` turns a :class:`NodeHealth` snapshot into one ``DiagnosticArray`` with four
statuses, each named ``<node>: <part>``; every status lists each problem it sees (what, how many,
since when), most severe first, and takes the level of the worst one:

* ``inputs``    per glove: rate (Hz) vs nominal, frames received, dropped by reason (since start and
  over the last ``drop_window_s``); the paired input rate vs the model's frame rate; publishers of
  another message type on the input topics.
  WARN: a glove's drop fraction over the window > ``drop_fraction_warn`` (ERROR once that lasted
  ``drop_error_after_s``; ``downsampled`` frames are counted but are no fault), a raw glove's
  saturated fraction of taxel readings over ``input.saturation_window_frames`` above
  ``input.saturation_warn_fraction`` (naming the hand and the fraction), a rate below
  ``min_rate_fraction`` x nominal, a paired rate off the
  model's beyond ``frame_rate_tolerance``, a publisher of the wrong type (ERROR while that glove
  sends nothing the node can read).
* ``sync``      pairs, synchronizer drops by reason per side, resets, queued entries, pair dt
  (left - right stamp) statistics, per side the minimum frame spacing in force (``min_spacing_ms``,
  rate-aware settling) and the frames that violated it (``spacing_violations``). WARN: both gloves
  send but no pair formed for ``stall_warn_s`` (ERROR after ``stall_error_s``); a glove's
  synchronizer drop fraction over the window above ``drop_fraction_warn`` (ERROR when sustained, as
  for inputs); spacing violations over the last ``drop_window_s`` (the declared jitter bound or
  frame rate does not hold).
* ``inference`` model id, inferences, windows dropped by the latest-only slot, window buffer fill,
  inference ms p50/p99, stamp->publish latency ms p50/p99, stamp->publish minus inference ms
  p50/p99 (``latency_minus_inference_ms``: what the node and transport add) and where it goes, per
  window, p50/p99 of each stage of :data:`LATENCY_STAGES` (``stage_ms.<stage>.p50``), pipeline
  resets, last model (re)load.
  ERROR: no model; a prediction with a NaN / inf value withheld (never published) less than
  ``output_error_hold_s`` ago (``withheld_non_finite`` counts them). WARN: frames arrive but no
  prediction went out for ``stall_warn_s`` beyond the time a window takes to fill, or beyond the
  first unanswered frame once ``window + stride`` pairs formed without one (ERROR at
  ``stall_error_s``); the last reload was refused.
* ``staleness`` per glove: stale flag, waiting flag (no frame yet since activation, for longer than
  the stale timeout), seconds since its last frame, policy. WARN: a glove stale or still awaited.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from biview_touch_ros.core.frame_faults import EXPECTED_REASONS
from biview_touch_ros.ros.messages import ns_to_stamp

HANDS = ("left", "right")
OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR
LEVEL_NAMES = {OK[0]: "OK", WARN[0]: "WARN", ERROR[0]: "ERROR"}
#: synchronizer drop reasons that count towards its drop fraction (``reset`` drops come with a logged reset)
SYNC_FRACTION_REASONS = ("unmatched", "duplicate", "late", "overflow")
#: where a window's stamp -> publish latency goes, in path order (ms each; monotonic clock except ``transport``):
#: ``transport`` stamp -> callback entry of the later-arriving frame of the window's last pair (sensor, DDS,
#: executor; the ROS clock of the stamp against the node's monotonic clock); ``sync_wait`` that frame's arrival
#: -> the callback entry of the frame whose arrival released the pair (0: released by its own second frame);
#: ``callback`` -> the pipeline returned the window (decoding, stamp gate, synchronizer, windows);
#: ``queue`` -> the window is in the worker's latest-only slot; ``handoff`` -> the worker thread started
#: on it (the thread wake-up, plus the wait for the window before when the worker was still busy);
#: ``prepare`` -> inference starts; ``inference``; ``message`` -> the JointState is built;
#: ``publish`` -> ``publish()`` returned. They add up to the stamp -> publish latency.
LATENCY_STAGES = ("transport", "sync_wait", "callback", "queue", "handoff", "prepare", "inference", "message",
                  "publish")


def level_int(level: bytes | int) -> int:
    """A ``DiagnosticStatus`` level (bytes as rclpy holds it, or int) as an int."""
    return level[0] if isinstance(level, (bytes, bytearray)) else int(level)


def wall_clock(t: float) -> str:
    """``time.time()`` seconds -> ``HH:MM:SS.mmm UTC`` (the "since when" of messages)."""
    ms = int((t % 1.0) * 1000)
    return time.strftime("%H:%M:%S", time.gmtime(t)) + f".{ms:03d} UTC"


class RateMeter:
    """Events per second over the last ``window_s`` seconds (monotonic clock), bounded memory.

    Args:
        window_s: averaging window (s).
        max_events: upper bound on remembered events (older ones are forgotten first).
    """

    def __init__(self, window_s: float = 2.0, max_events: int = 10000) -> None:
        if not window_s > 0:
            raise ValueError(f"RateMeter: window_s must be > 0, got {window_s}")
        self.window_s = float(window_s)
        self._events: collections.deque[float] = collections.deque(maxlen=int(max_events))
        self._lock = threading.Lock()
        self.total = 0

    def tick(self, now: float | None = None) -> None:
        """Record one event at ``now`` (default: ``time.monotonic()``)."""
        t = time.monotonic() if now is None else now
        with self._lock:
            self._events.append(t)
            self.total += 1

    def rate(self, now: float | None = None) -> float:
        """Events per second over the window ending at ``now``."""
        t = time.monotonic() if now is None else now
        with self._lock:
            while self._events and self._events[0] < t - self.window_s:
                self._events.popleft()
            return len(self._events) / self.window_s


class SampleStats:
    """The last ``capacity`` samples in a preallocated ring; percentiles over them."""

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"SampleStats: capacity must be >= 1, got {capacity}")
        self._buf = np.zeros(int(capacity), dtype=np.float64)
        self._n = 0
        self._lock = threading.Lock()

    def add(self, value: float) -> None:
        """Record one sample."""
        with self._lock:
            self._buf[self._n % self._buf.size] = value
            self._n += 1

    @property
    def count(self) -> int:
        """Samples recorded in total (not only those kept)."""
        return self._n

    def percentiles(self, *qs: float) -> tuple[float, ...]:
        """Percentiles (0..100) of the kept samples; NaN each when empty."""
        with self._lock:
            kept = self._buf[: min(self._n, self._buf.size)].copy()
        if kept.size == 0:
            return tuple(float("nan") for _ in qs)
        return tuple(float(v) for v in np.percentile(kept, qs))


class WindowedCounts:
    """Cumulative counters sampled over time -> how much each grew over the last ``window_s`` seconds.

    Samples closer together than ``window_s / 32`` replace the newest one, and at most ``max_samples``
    are kept, so memory is bounded whatever the sampling rate. Not thread-safe (one sampling thread).
    """

    def __init__(self, window_s: float, max_samples: int = 256) -> None:
        if not window_s > 0:
            raise ValueError(f"WindowedCounts: window_s must be > 0, got {window_s}")
        self.window_s = float(window_s)
        self._samples: collections.deque[tuple[float, dict[str, int]]] = collections.deque(maxlen=int(max_samples))

    def sample(self, now: float, counts: Mapping[str, int]) -> None:
        """Record the counters' values at ``now`` (monotonic s)."""
        snap = {str(k): int(v) for k, v in counts.items()}
        s = self._samples
        if len(s) >= 2 and now - s[-2][0] < self.window_s / 32:
            s[-1] = (now, snap)
        else:
            s.append((now, snap))
        while len(s) >= 2 and s[1][0] <= now - self.window_s:  # keep one baseline at or before the window start
            s.popleft()

    def delta(self) -> tuple[dict[str, int], float]:
        """``({counter: increase}, span_s)`` between the baseline and the newest sample (a counter that went
        down, e.g. restarted, counts from 0); ``({}, 0.0)`` before two samples."""
        if len(self._samples) < 2:
            return {}, 0.0
        (t0, first), (t1, last) = self._samples[0], self._samples[-1]
        out = {}
        for k, v in last.items():
            old = first.get(k, 0)
            out[k] = v - old if v >= old else v
        return out, t1 - t0


class StallTimer:
    """How long an output has not followed inputs that keep arriving.

    :meth:`feed` marks an input (per key, e.g. per glove), :meth:`done` an output. A stall starts at the
    first input after the last output, or after the inputs paused for more than ``idle_s`` (a pause is
    staleness, not a stall), and lasts while inputs keep coming. Thread-safe.
    """

    def __init__(self, idle_s: float) -> None:
        if not idle_s > 0:
            raise ValueError(f"StallTimer: idle_s must be > 0, got {idle_s}")
        self.idle_s = float(idle_s)
        self._lock = threading.Lock()
        self._since: float | None = None
        self._last: float | None = None
        self._frames: dict[str, int] = {}
        self.last_output: float | None = None

    def feed(self, now: float, key: str = "") -> None:
        """An input at ``now`` (monotonic s)."""
        with self._lock:
            if self._since is None or self._last is None or now - self._last > self.idle_s:
                self._since, self._frames = now, {}
            self._last = now
            self._frames[key] = self._frames.get(key, 0) + 1

    def done(self, now: float) -> None:
        """An output at ``now``: the stall (if any) is over."""
        with self._lock:
            self._since, self._frames = None, {}
            self.last_output = now

    def stall(self, now: float) -> tuple[float, dict[str, int]] | None:
        """``(age_s, inputs since it began per key)`` of the current stall; None without one (or inputs paused)."""
        with self._lock:
            if self._since is None or self._last is None or now - self._last > self.idle_s:
                return None
            return now - self._since, dict(self._frames)


class KeyedThrottle:
    """A log throttle per key (``("left", "wrong_width")``, ``"rate_mismatch"``, ...), not per call site.

    :meth:`allow` says whether a message of ``key`` may be logged now (at most one per ``period_s`` per
    key) and how many of that key were held back since its last one. At most ``max_keys`` keys are
    remembered (the least recently used is forgotten). Thread-safe.
    """

    def __init__(self, period_s: float, max_keys: int = 1024) -> None:
        self.period_s = float(period_s)
        self.max_keys = int(max_keys)
        self._last: collections.OrderedDict[Any, tuple[float, int]] = collections.OrderedDict()
        self._lock = threading.Lock()

    def allow(self, key: Any, now: float | None = None) -> int | None:
        """None if ``key`` was logged less than ``period_s`` ago (counted as held back), else the number
        held back since its last message (0 the first time)."""
        t = time.monotonic() if now is None else now
        with self._lock:
            last = self._last.get(key)
            if last is not None and t - last[0] < self.period_s:
                self._last[key] = (last[0], last[1] + 1)
                return None
            self._last[key] = (t, 0)
            self._last.move_to_end(key)
            while len(self._last) > self.max_keys:
                self._last.popitem(last=False)
            return 0 if last is None else last[1]


# ================================================================================ faults


@dataclass(frozen=True)
class FaultLimits:
    """When a fault becomes WARN / ERROR (the ``diagnostics.*`` parameters of ``config/node.yaml``).

    Attributes:
        min_rate_fraction: a glove's valid-frame rate below this x nominal -> WARN.
        stall_warn_s: both gloves send but no pair / prediction for this long -> WARN (s).
        stall_error_s: ... for this long -> ERROR (s).
        drop_window_s: window of the drop fractions (s).
        drop_fraction_warn: a glove's drop fraction over the window above this -> WARN.
        drop_error_after_s: a drop fraction above the threshold for this long -> ERROR (s).
    """

    min_rate_fraction: float = 0.5
    stall_warn_s: float = 0.5
    stall_error_s: float = 5.0
    drop_window_s: float = 1.0
    drop_fraction_warn: float = 0.1
    drop_error_after_s: float = 5.0

    @classmethod
    def from_params(cls, p: Mapping[str, Any]) -> FaultLimits:
        """From the node's parameter values (``diagnostics.<name>``)."""
        return cls(**{k: float(p[f"diagnostics.{k}"]) for k in cls.__dataclass_fields__})


@dataclass(frozen=True)
class Stall:
    """An output (pairs, predictions) that has not followed the gloves' frames.

    Attributes:
        age_s: seconds since the first frame that went unanswered.
        since_wall_s: that moment on the wall clock (``time.time()`` s).
        frames: messages received per glove since then.
        allowance_s: the delay that is normal before the output (a window filling), s.
        pairs: pairs formed since the last output (predictions only).
        window_pairs: pairs after which an output is due whatever the time (window + stride; 0: no such rule).
    """

    age_s: float
    since_wall_s: float
    frames: dict[str, int]
    allowance_s: float = 0.0
    pairs: int = 0
    window_pairs: int = 0

    @property
    def pairs_overdue(self) -> bool:
        """A whole window of pairs (and a stride) formed since the last output, and still none."""
        return 0 < self.window_pairs <= self.pairs

    @property
    def excess_s(self) -> float:
        """How long the output is overdue: its age once a window of pairs went by, else its age beyond the
        allowance, s."""
        return self.age_s if self.pairs_overdue else max(0.0, self.age_s - self.allowance_s)


@dataclass(frozen=True)
class DropWindow:
    """One glove's frames dropped over the last ``span_s`` seconds.

    Attributes:
        span_s: the window actually covered (shorter right after start), s.
        offered: frames offered (received by the node, or given to the synchronizer).
        dropped: frames dropped per reason (non-zero only).
        high_for_s: how long the drop fraction has been above the threshold (0: it is not), s.
    """

    span_s: float = 0.0
    offered: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    high_for_s: float = 0.0

    @property
    def total(self) -> int:
        """Frames dropped, every reason."""
        return sum(self.dropped.values())

    @property
    def fraction(self) -> float:
        """Dropped / offered (0..1; 1 when nothing was offered but something was dropped)."""
        if self.offered <= 0:
            return 1.0 if self.total else 0.0
        return min(1.0, self.total / self.offered)

    def describe(self, side: str) -> str:
        """``"left 30 of 60 frames in 1.0 s (50%: wrong_width 30)"``."""
        reasons = ", ".join(f"{r} {n}" for r, n in sorted(self.dropped.items(), key=lambda kv: -kv[1]))
        return (f"{side} {self.total} of {self.offered} frames in {self.span_s:.1f} s "
                f"({100 * self.fraction:.0f}%: {reasons})")


class FaultMonitor:
    """The node's fault picture: stalls of pairs and predictions, drop fractions over a window.

    The node calls :meth:`received` for every glove message (before decoding), :meth:`paired` when the
    pipeline formed a pair, :meth:`published` when a prediction went out (worker thread), and
    :meth:`sample` with its cumulative counters from a periodic timer. Times are monotonic seconds.

    Args:
        limits: the thresholds.
        active_s: a glove that sent a message within this long is sending (the stale timeout), s.
        now: start time.
    """

    def __init__(self, limits: FaultLimits, active_s: float, now: float) -> None:
        self.limits = limits
        self.pairs = StallTimer(active_s)
        self.predictions = StallTimer(active_s)
        self._last_msg: dict[str, float | None] = {s: None for s in HANDS}
        self._windows = WindowedCounts(limits.drop_window_s)
        self._high_since: dict[tuple[str, str], float] = {}
        self._pairs_since_output = 0
        self.frame_window: dict[str, DropWindow] = {s: DropWindow() for s in HANDS}
        self.sync_window: dict[str, DropWindow] = {s: DropWindow() for s in HANDS}
        self.spacing_window: dict[str, int] = {s: 0 for s in HANDS}  # synchronizer spacing violations
        self.set_limits(limits, active_s)

    def set_limits(self, limits: FaultLimits, active_s: float) -> None:
        """Apply changed thresholds (parameter change)."""
        self.limits = limits
        self.active_s = float(active_s)
        self.pairs.idle_s = self.predictions.idle_s = self.active_s
        self._windows.window_s = limits.drop_window_s

    def sending(self, now: float) -> dict[str, bool]:
        """Per glove: a message within ``active_s``."""
        return {s: (t := self._last_msg[s]) is not None and now - t <= self.active_s for s in HANDS}

    def received(self, side: str, now: float, held: bool = False) -> None:
        """A message of ``side`` arrived. Pairs and predictions are due while both gloves send; predictions
        also when ``held`` (the other glove is stale and its last frame is held: ``flag`` policy)."""
        self._last_msg[side] = now
        both = all(self.sending(now).values())
        if both:
            self.pairs.feed(now, side)
        if both or held:
            self.predictions.feed(now, side)

    def paired(self, now: float, n: int = 1) -> None:
        """The pipeline formed ``n`` pair(s)."""
        self.pairs.done(now)
        self._pairs_since_output += int(n)

    def published(self, now: float) -> None:
        """A prediction was published."""
        self.predictions.done(now)
        self._pairs_since_output = 0

    def sample(self, now: float, received: Mapping[str, int], frame_drops: Mapping[str, Mapping[str, int]],
               sync: Mapping[str, Any]) -> None:
        """Record the cumulative counters (per glove: messages received, frame drops by reason; the
        synchronizer's ``SyncStats.as_dict()``) and update the windows and how long each was too high."""
        counts: dict[str, int] = {}
        for s in HANDS:
            counts[f"in.{s}"] = int(received.get(s, 0))
            for reason, n in frame_drops.get(s, {}).items():
                if reason not in EXPECTED_REASONS:  # counted (values), never a fault (downsampled)
                    counts[f"drop.{s}.{reason}"] = int(n)
            counts[f"sync_in.{s}"] = int(sync.get("received", {}).get(s, 0))
            for reason, n in sync.get("dropped", {}).get(s, {}).items():
                if reason in SYNC_FRACTION_REASONS:
                    counts[f"sync_drop.{s}.{reason}"] = int(n)
            counts[f"spacing.{s}"] = int(sync.get("spacing_violations", {}).get(s, 0))
        self._windows.sample(now, counts)
        delta, span = self._windows.delta()
        for s in HANDS:
            self.frame_window[s] = self._window(now, (s, "frames"), span, delta.get(f"in.{s}", 0),
                                                _with_prefix(delta, f"drop.{s}."))
            self.sync_window[s] = self._window(now, (s, "sync"), span, delta.get(f"sync_in.{s}", 0),
                                               _with_prefix(delta, f"sync_drop.{s}."))
            self.spacing_window[s] = delta.get(f"spacing.{s}", 0)

    def _window(self, now: float, key: tuple[str, str], span: float, offered: int,
                dropped: dict[str, int]) -> DropWindow:
        w = DropWindow(span, offered, dropped)
        if w.fraction > self.limits.drop_fraction_warn:
            since = self._high_since.setdefault(key, now)
            return DropWindow(span, offered, dropped, max(now - since, 1e-9))
        self._high_since.pop(key, None)
        return w

    def stalls(self, now: float, fill_s: float, window_pairs: int) -> tuple[Stall | None, Stall | None]:
        """``(pairs, predictions)`` stalls now.

        Args:
            now: monotonic s.
            fill_s: the normal delay before a prediction (a window filling), s.
            window_pairs: pairs after which a prediction is due whatever the time (window + stride).
        """
        wall = time.time()
        pair, pred = self.pairs.stall(now), self.predictions.stall(now)
        return (None if pair is None else Stall(pair[0], wall - pair[0], pair[1]),
                None if pred is None else Stall(pred[0], wall - pred[0], pred[1], fill_s, self._pairs_since_output,
                                                int(window_pairs)))


def _with_prefix(d: Mapping[str, int], prefix: str) -> dict[str, int]:
    return {k[len(prefix):]: v for k, v in d.items() if k.startswith(prefix) and v > 0}


# ================================================================================ the DiagnosticArray


@dataclass
class NodeHealth:
    """Everything the node reports, gathered once per diagnostics period."""

    node_name: str
    stamp_ns: int
    nominal_rate_hz: float
    min_rate_fraction: float
    rates_hz: dict[str, float]
    received: dict[str, int]
    frame_drops: dict[str, dict[str, int]]
    sync: dict[str, Any]
    buffer_fill: dict[str, int]
    window: int
    stride: int
    model_id: str | None
    inferences: int
    slot_dropped: int
    discarded_after_reset: int
    inference_failures: int
    inference_ms: tuple[float, float]
    latency_ms: tuple[float, float]
    stale: dict[str, bool]
    waiting: dict[str, bool]
    since_last_frame_s: dict[str, float | None]
    stale_policy: str
    pipeline_resets: int
    last_reset_reason: str
    last_reload: str
    reload_failed: bool
    extra: dict[str, str] = field(default_factory=dict)
    limits: FaultLimits = field(default_factory=FaultLimits)
    frame_window: dict[str, DropWindow] = field(default_factory=lambda: {s: DropWindow() for s in HANDS})
    sync_window: dict[str, DropWindow] = field(default_factory=lambda: {s: DropWindow() for s in HANDS})
    pair_stall: Stall | None = None
    inference_stall: Stall | None = None
    pair_rate_hz: float | None = None
    model_rate_hz: float | None = None
    rate_tolerance: float | None = None
    rate_problem: str | None = None
    pair_dt: dict[str, Any] = field(default_factory=dict)
    type_mismatches: dict[str, list[str]] = field(default_factory=dict)
    last_failure: str = ""
    #: stamp -> publish latency minus inference time, per window: (p50, p99) ms
    overhead_ms: tuple[float, float] = (float("nan"), float("nan"))
    #: per stage of :data:`LATENCY_STAGES`: (p50, p99) ms over the recent windows
    stage_ms: dict[str, tuple[float, float]] = field(default_factory=dict)
    #: per glove: synchronizer spacing violations over the last ``drop_window_s``
    spacing_window: dict[str, int] = field(default_factory=dict)
    #: per raw glove: (saturated fraction of its live readings, frames measured, persistent, WARN threshold)
    saturation: dict[str, tuple[float, int, bool, float]] = field(default_factory=dict)
    #: windows whose prediction had a NaN / inf value (never published), and seconds since the last one
    outputs_withheld: int = 0
    withheld_age_s: float | None = None
    #: the inference status is ERROR while the last withheld window is younger than this (s)
    output_error_hold_s: float = 2.0


def _kv(values: Mapping[str, Any]) -> list[KeyValue]:
    out = []
    for k, v in values.items():
        if isinstance(v, float):
            text = "nan" if v != v else f"{v:.3f}"
        elif v is None:
            text = "n/a"
        else:
            text = str(v)
        out.append(KeyValue(key=str(k), value=text))
    return out


def _status(name: str, problems: list[tuple[bytes, str]], ok_message: str, values: Mapping[str, Any],
            hardware_id: str) -> DiagnosticStatus:
    """One status: the worst problem's level; the message lists every problem, most severe first."""
    if problems:
        ranked = sorted(problems, key=lambda p: -level_int(p[0]))
        level, message = ranked[0][0], "; ".join(text for _, text in ranked)
    else:
        level, message = OK, ok_message
    return DiagnosticStatus(level=level, name=name, message=message, hardware_id=hardware_id, values=_kv(values))


def _drop_problems(windows: Mapping[str, DropWindow], limits: FaultLimits, what: str) -> list[tuple[bytes, str]]:
    out = []
    for s in HANDS:
        w = windows[s]
        if w.high_for_s <= 0:
            continue
        level = ERROR if w.high_for_s >= limits.drop_error_after_s else WARN
        since = wall_clock(time.time() - w.high_for_s)
        out.append((level, f"{what} {w.describe(s)} > {100 * limits.drop_fraction_warn:g}% for "
                           f"{w.high_for_s:.1f} s (since {since})"))
    return out


def _stall_problem(st: Stall | None, limits: FaultLimits, what: str, during: str) -> list[tuple[bytes, str]]:
    if st is None or st.excess_s < limits.stall_warn_s:
        return []
    level = ERROR if st.excess_s >= limits.stall_error_s else WARN
    frames = ", ".join(f"{s} {st.frames.get(s, 0)}" for s in HANDS)
    text = (f"no {what} for {st.age_s:.1f} s while {during} (since {wall_clock(st.since_wall_s)}; "
            f"{sum(st.frames.values())} frames since: {frames})")
    if st.pairs_overdue:
        text += f"; {st.pairs} pairs formed since, a window needs {st.window_pairs}"
    elif st.allowance_s > 0:
        text += f"; a window fills in {st.allowance_s:.1f} s"
    return [(level, text)]


def _window_values(prefix: str, w: DropWindow) -> dict[str, Any]:
    # ".drop." / "drop_total", never ".dropped.": consumers sum the "<side>.dropped.<reason>" totals
    v: dict[str, Any] = {f"{prefix}.offered": w.offered, f"{prefix}.drop_total": w.total,
                         f"{prefix}.drop_fraction": w.fraction, f"{prefix}.high_for_s": w.high_for_s}
    for reason, n in w.dropped.items():
        v[f"{prefix}.drop.{reason}"] = n
    return v


_HW = "biview_touch_gloves"
Problems = list[tuple[bytes, str]]


def _recent(h: NodeHealth) -> str:
    return f"last_{h.limits.drop_window_s:g}s"


def _inputs_status(h: NodeHealth) -> DiagnosticStatus:
    """``inputs``: per glove rate, received, drops (total and recent); paired vs model rate; wrong-type publishers."""
    values: dict[str, Any] = {"nominal_rate_hz": h.nominal_rate_hz, "pair_rate_hz": h.pair_rate_hz,
                              "model_rate_hz": h.model_rate_hz, "rate_tolerance": h.rate_tolerance}
    for s in HANDS:
        values[f"{s}.rate_hz"] = h.rates_hz[s]
        values[f"{s}.received"] = h.received[s]
        for reason, n in h.frame_drops[s].items():
            values[f"{s}.dropped.{reason}"] = n
        values.update(_window_values(f"{s}.{_recent(h)}", h.frame_window[s]))
    problems: Problems = []
    for topic, found in h.type_mismatches.items():
        side = next((s for s in HANDS if topic.rstrip("/").endswith(f"{s}/taxels")), "")
        level = ERROR if side and h.frame_window.get(side, DropWindow()).offered == 0 else WARN
        problems.append((level, f"type mismatch on {topic}: {'; '.join(found)}"))
        values[f"type_mismatch.{topic}"] = "; ".join(found)
    problems += _drop_problems(h.frame_window, h.limits, "dropped")
    for s, (fraction, frames, persistent, warn) in h.saturation.items():
        values[f"{s}.saturated_fraction"] = fraction
        if persistent:
            problems.append((WARN, f"persistent saturation: {s} glove {100 * fraction:.0f}% of its taxel readings "
                                   f"saturated over its last {frames} frames (> {100 * warn:g}%, "
                                   "input.saturation_warn_fraction)"))
    if h.rate_problem:
        problems.append((WARN, h.rate_problem))
    low = [s for s in HANDS if h.rates_hz[s] < h.min_rate_fraction * h.nominal_rate_hz]
    if low:
        problems.append((WARN, "low input rate: " + ", ".join(f"{s} {h.rates_hz[s]:.1f} Hz" for s in low)
                         + f" (nominal {h.nominal_rate_hz:g} Hz)"))
    ok = "inputs at nominal rate"
    if h.pair_rate_hz is not None and h.model_rate_hz is not None:
        ok += f" (paired {h.pair_rate_hz:.1f} Hz, model {h.model_rate_hz:g} Hz)"
    return _status(f"{h.node_name}: inputs", problems, ok, values, _HW)


def _sync_values(h: NodeHealth) -> dict[str, Any]:
    sv: dict[str, Any] = {"pairs": h.sync.get("pairs", 0), "resets": h.sync.get("resets", 0)}
    for s in HANDS:
        for reason, n in h.sync.get("dropped", {}).get(s, {}).items():
            sv[f"{s}.dropped.{reason}"] = n
        sv[f"{s}.queued"] = h.sync.get("queued", {}).get(s, 0)
        sv.update(_window_values(f"{s}.{_recent(h)}", h.sync_window[s]))
    for k, v in h.pair_dt.items():
        sv[f"pair_dt.{k}"] = v
    spacing = h.sync.get("min_spacing_ns", {})
    for s in HANDS:
        sv[f"{s}.spacing_violations"] = h.sync.get("spacing_violations", {}).get(s, 0)
        sv[f"{s}.min_spacing_ms"] = spacing[s] / 1e6 if s in spacing else None
    return sv


def _sync_status(h: NodeHealth) -> DiagnosticStatus:
    """``sync``: pairs, synchronizer drops, queues, pair dt, spacing; pair stalls and recent spacing violations."""
    lim = h.limits
    sv = _sync_values(h)
    spacing = h.sync.get("min_spacing_ns", {})
    problems = _stall_problem(h.pair_stall, lim, "pair", "both gloves send")
    problems += _drop_problems(h.sync_window, lim, "synchronizer dropped")
    recent_violations = {s: n for s in HANDS if (n := h.spacing_window.get(s, 0)) > 0}
    if recent_violations:
        problems.append((WARN, "frames closer than the minimum spacing in the last "
                         f"{lim.drop_window_s:g} s: " + ", ".join(
                             f"{s} {n} (now settling on {spacing.get(s, 0) / 1e6:.3f} ms)"
                             for s, n in recent_violations.items())
                         + "; the gloves jitter more than sync.jitter_ms or run faster than frame_rate_hz"))
    ok = f"{sv['pairs']} pairs"
    if h.pair_dt.get("n"):
        ok += f", dt (left - right) median {h.pair_dt.get('median_ms', float('nan')):.2f} ms"
    return _status(f"{h.node_name}: sync", problems, ok, sv, _HW)


def _inference_values(h: NodeHealth) -> dict[str, Any]:
    iv: dict[str, Any] = {
        "model_id": h.model_id or "(none)",
        "inferences": h.inferences,
        "window_dropped_latest_only": h.slot_dropped,
        "discarded_after_reset": h.discarded_after_reset,
        "failures": h.inference_failures,
        "withheld_non_finite": h.outputs_withheld,
        "last_failure": h.last_failure or "(none)",
        "buffer_fill.left": f"{h.buffer_fill['left']}/{h.window}",
        "buffer_fill.right": f"{h.buffer_fill['right']}/{h.window}",
        "stride": h.stride,
        "inference_ms.p50": h.inference_ms[0],
        "inference_ms.p99": h.inference_ms[1],
        "latency_ms.p50": h.latency_ms[0],
        "latency_ms.p99": h.latency_ms[1],
        "latency_minus_inference_ms.p50": h.overhead_ms[0],
        "latency_minus_inference_ms.p99": h.overhead_ms[1],
        **{f"stage_ms.{k}.p{q}": v[i] for k, v in h.stage_ms.items() for i, q in enumerate((50, 99))},
        "pipeline_resets": h.pipeline_resets,
        "last_reset_reason": h.last_reset_reason or "(none)",
        "last_reload": h.last_reload or "(none)",
        "stall_s": h.inference_stall.age_s if h.inference_stall is not None else 0.0,
    }
    iv.update(h.extra)
    return iv


def _withheld_problem(h: NodeHealth) -> Problems:
    """ERROR while the last window withheld for a non-finite model output is younger than the hold."""
    age = h.withheld_age_s
    if age is None or age >= h.output_error_hold_s:
        return []
    return [(ERROR, f"model output non-finite: {h.outputs_withheld} windows withheld (not published), the last "
                    f"{age:.1f} s ago; ERROR until {h.output_error_hold_s:g} s after the last")]


def _inference_status(h: NodeHealth) -> DiagnosticStatus:
    """``inference``: model, counts, latency and its stages; no model, prediction stalls, refused reloads."""
    problems: Problems = []
    if h.model_id is None:
        problems.append((ERROR, "no model loaded"))
    else:
        stall = _stall_problem(h.inference_stall, h.limits, "prediction", "frames arrive")
        if stall and h.inference_failures:
            stall[0] = (stall[0][0], f"{stall[0][1]}; {h.inference_failures} inference failure(s), last: "
                        f"{h.last_failure}")
        problems += stall
        problems += _withheld_problem(h)
        if h.reload_failed:
            problems.append((WARN, f"model reload refused, still serving {h.model_id}"))
    return _status(f"{h.node_name}: inference", problems, f"serving {h.model_id}", _inference_values(h), _HW)


def _staleness_status(h: NodeHealth) -> DiagnosticStatus:
    """``staleness``: per glove stale / waiting / seconds since its last frame; the policy."""
    stv: dict[str, Any] = {"policy": h.stale_policy}
    for s in HANDS:
        stv[f"{s}.stale"] = h.stale[s]
        stv[f"{s}.waiting"] = h.waiting[s]
        since = h.since_last_frame_s[s]
        stv[f"{s}.since_last_frame_s"] = float("nan") if since is None else since
    stale = [s for s in HANDS if h.stale[s]]
    waiting = [s for s in HANDS if h.waiting[s]]
    problems: Problems = []
    if stale:
        action = "outputs stopped" if h.stale_policy == "stop" else "outputs flagged"
        problems.append((WARN, f"stale glove(s): {', '.join(stale)} ({action})"))
    elif waiting:
        problems.append((WARN, f"no frame yet from: {', '.join(waiting)}"))
    return _status(f"{h.node_name}: staleness", problems, "both gloves live", stv, _HW)


def build_diagnostics(h: NodeHealth) -> DiagnosticArray:
    """The node's ``DiagnosticArray`` for one snapshot (see the module docstring for the contents)."""
    out = DiagnosticArray()
    out.header.stamp = ns_to_stamp(max(0, h.stamp_ns))
    out.status.extend([_inputs_status(h), _sync_status(h), _inference_status(h), _staleness_status(h)])
    return out


def diagnostics_to_dict(msg: DiagnosticArray) -> dict[str, dict[str, Any]]:
    """``DiagnosticArray`` -> ``{status name: {"level": int, "message": str, <key>: <value str>}}`` (consumers)."""
    out: dict[str, dict[str, Any]] = {}
    for st in msg.status:
        entry: dict[str, Any] = {"level": level_int(st.level), "message": st.message}
        entry.update({kv.key: kv.value for kv in st.values})
        out[st.name] = entry
    return out
