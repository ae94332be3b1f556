"""``/diagnostics`` of the inference node: bounded-memory meters and the DiagnosticArray they become.

:class:`RateMeter` (events per second over a sliding time window) and :class:`SampleStats`
(p50 / p99 over the last N samples, a preallocated ring) are thread-safe and never grow.
:func:`build_diagnostics` turns a :class:`NodeHealth` snapshot into one ``DiagnosticArray`` with four
statuses, each named ``<node>: <part>``:

* ``inputs``    per glove: rate (Hz) vs nominal, frames received, frames dropped by reason;
* ``sync``      pairs, synchronizer drops by reason per side, resets, queued entries;
* ``inference`` model id, inferences, windows dropped by the latest-only slot, window buffer fill,
  inference ms p50/p99, stamp->publish latency ms p50/p99, last model (re)load outcome;
* ``staleness`` per glove: stale flag, waiting flag (no frame yet since activation, for longer than
  the stale timeout), seconds since its last frame, policy.

Levels: ERROR when no model serves; WARN when a glove is stale or still awaited, an input rate is below
``min_rate_fraction`` x nominal, or the last reload was refused; OK otherwise.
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

from biview_touch_ros.ros.messages import ns_to_stamp

HANDS = ("left", "right")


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


def _kv(values: Mapping[str, Any]) -> list[KeyValue]:
    out = []
    for k, v in values.items():
        if isinstance(v, float):
            text = "nan" if v != v else f"{v:.3f}"
        else:
            text = str(v)
        out.append(KeyValue(key=str(k), value=text))
    return out


def _status(name: str, level: bytes, message: str, values: Mapping[str, Any], hardware_id: str) -> DiagnosticStatus:
    return DiagnosticStatus(level=level, name=name, message=message, hardware_id=hardware_id, values=_kv(values))


def build_diagnostics(h: NodeHealth) -> DiagnosticArray:
    """The node's ``DiagnosticArray`` for one snapshot (see the module docstring for the contents)."""
    hw = "biview_touch_gloves"
    out = DiagnosticArray()
    out.header.stamp = ns_to_stamp(max(0, h.stamp_ns))

    # inputs
    low = [s for s in HANDS if h.rates_hz[s] < h.min_rate_fraction * h.nominal_rate_hz]
    values: dict[str, Any] = {"nominal_rate_hz": h.nominal_rate_hz}
    for s in HANDS:
        values[f"{s}.rate_hz"] = h.rates_hz[s]
        values[f"{s}.received"] = h.received[s]
        for reason, n in h.frame_drops[s].items():
            values[f"{s}.dropped.{reason}"] = n
    level, msg = DiagnosticStatus.OK, "inputs at nominal rate"
    if low:
        level = DiagnosticStatus.WARN
        msg = "low input rate: " + ", ".join(f"{s} {h.rates_hz[s]:.1f} Hz" for s in low)
        msg += f" (nominal {h.nominal_rate_hz:g} Hz)"
    out.status.append(_status(f"{h.node_name}: inputs", level, msg, values, hw))

    # sync
    sv: dict[str, Any] = {"pairs": h.sync.get("pairs", 0), "resets": h.sync.get("resets", 0)}
    for s in HANDS:
        for reason, n in h.sync.get("dropped", {}).get(s, {}).items():
            sv[f"{s}.dropped.{reason}"] = n
        sv[f"{s}.queued"] = h.sync.get("queued", {}).get(s, 0)
    out.status.append(_status(f"{h.node_name}: sync", DiagnosticStatus.OK, f"{sv['pairs']} pairs", sv, hw))

    # inference
    iv: dict[str, Any] = {
        "model_id": h.model_id or "(none)",
        "inferences": h.inferences,
        "window_dropped_latest_only": h.slot_dropped,
        "discarded_after_reset": h.discarded_after_reset,
        "failures": h.inference_failures,
        "buffer_fill.left": f"{h.buffer_fill['left']}/{h.window}",
        "buffer_fill.right": f"{h.buffer_fill['right']}/{h.window}",
        "stride": h.stride,
        "inference_ms.p50": h.inference_ms[0],
        "inference_ms.p99": h.inference_ms[1],
        "latency_ms.p50": h.latency_ms[0],
        "latency_ms.p99": h.latency_ms[1],
        "pipeline_resets": h.pipeline_resets,
        "last_reset_reason": h.last_reset_reason or "(none)",
        "last_reload": h.last_reload or "(none)",
    }
    iv.update(h.extra)
    if h.model_id is None:
        level, msg = DiagnosticStatus.ERROR, "no model loaded"
    elif h.reload_failed:
        level, msg = DiagnosticStatus.WARN, f"model reload refused, still serving {h.model_id}"
    else:
        level, msg = DiagnosticStatus.OK, f"serving {h.model_id}"
    out.status.append(_status(f"{h.node_name}: inference", level, msg, iv, hw))

    # staleness
    stv: dict[str, Any] = {"policy": h.stale_policy}
    for s in HANDS:
        stv[f"{s}.stale"] = h.stale[s]
        stv[f"{s}.waiting"] = h.waiting[s]
        since = h.since_last_frame_s[s]
        stv[f"{s}.since_last_frame_s"] = float("nan") if since is None else since
    stale = [s for s in HANDS if h.stale[s]]
    waiting = [s for s in HANDS if h.waiting[s]]
    if stale:
        action = "outputs stopped" if h.stale_policy == "stop" else "outputs flagged"
        level, msg = DiagnosticStatus.WARN, f"stale glove(s): {', '.join(stale)} ({action})"
    elif waiting:
        level, msg = DiagnosticStatus.WARN, f"no frame yet from: {', '.join(waiting)}"
    else:
        level, msg = DiagnosticStatus.OK, "both gloves live"
    out.status.append(_status(f"{h.node_name}: staleness", level, msg, stv, hw))
    return out


def diagnostics_to_dict(msg: DiagnosticArray) -> dict[str, dict[str, Any]]:
    """``DiagnosticArray`` -> ``{status name: {"level": int, "message": str, <key>: <value str>}}`` (consumers)."""
    out: dict[str, dict[str, Any]] = {}
    for st in msg.status:
        level = st.level[0] if isinstance(st.level, (bytes, bytearray)) else int(st.level)
        entry: dict[str, Any] = {"level": int(level), "message": st.message}
        entry.update({kv.key: kv.value for kv in st.values})
        out[st.name] = entry
    return out
