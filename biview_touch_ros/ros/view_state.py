"""The live view's state (no ROS): what the browser page shows, built from the latest inputs, as JSON.

:class:`ViewState` keeps only the latest of everything (bounded memory): per glove the last frame
(C readings, canonical order) and its arrival time, per hand the last prediction (phase by name and
its six probabilities, contact, transition per horizon, force) and a time series of contact and
transition probabilities over ``history_s``, the inference node's ``/diagnostics`` (level and
message per status, latency and inference time percentiles) and its ``~/model_info`` (serving
runtime) when the node publishes one. The ROS node feeds it from its callbacks (cheap: store and
stamp); the HTTP server's threads read :meth:`ViewState.snapshot` (a JSON-able dict) off the ROS
thread. :func:`layout_geometry` is the static part (taxel positions, region outlines) the page draws
once. Times: ``time.monotonic()`` seconds.
"""

from __future__ import annotations

import collections
import math
import threading
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.schema import Field, Settings
from biview_touch_ros.core.vocab import PHASE_CLASSES, WRIST_CLASSES
from biview_touch_ros.stream.wire_types import WIRE_TYPES

HANDS = ("left", "right")
LEVEL_NAMES = {0: "OK", 1: "WARN", 2: "ERROR", 3: "STALE"}
_OUTLINE_POINTS = 12  # points of the circle drawn around each hull vertex (padded region outline)


def _pos(doc: str) -> Field:
    return Field("float", lo=0.0, lo_open=True, doc=doc)


@dataclass(frozen=True)
class ViewSettings(Settings):
    """``config/view.yaml``: the view's server, topics, push rate, history and staleness."""

    TABLE: ClassVar = {
        "host": Field("str", doc="interface the HTTP server binds"),
        "port": Field("int", lo=0, hi=65535, doc="TCP port of the page; 0 = any free port"),
        "node": Field("str", pattern=r"/[A-Za-z0-9_/]*[A-Za-z0-9_]", doc="fully qualified name of the inference node"),
        "left_topic": Field("str", doc="left glove topic"),
        "right_topic": Field("str", doc="right glove topic"),
        "input_type": Field("choice", choices=tuple(WIRE_TYPES), doc="wire type of the glove topics"),
        "calibration_path": Field("str", empty_ok=True, doc="raw glove calibration (integer input types)"),
        "layout_path": Field("str", empty_ok=True, doc="hand layout file; empty = the shipped one"),
        "intensity_full_scale": Field("float", lo=0.0, doc="reading at the top of the colour scale; 0 = frame max"),
        "push_rate_hz": Field("float", lo=1.0, hi=120.0, doc="state pushes per second to each browser (Hz)"),
        "history_s": _pos("span of the contact / transition time plot (s)"),
        "history_points": Field("int", lo=10, hi=100000, doc="bound on the time plot's kept points"),
        "stale_timeout_s": _pos("a glove or the predictions silent this long are shown stale (s)"),
        "diagnostics_stale_s": _pos("/diagnostics silent this long: node health unknown (s)"),
        "send_timeout_s": _pos("a browser taking no data this long is disconnected (s)"),
        "max_clients": Field("int", lo=1, hi=1000, doc="concurrent event streams"),
        "qos_depth": Field("int", lo=1, hi=1000, doc="history depth of the view's subscriptions"),
        "taxel_decimals": Field("int", lo=0, hi=8, doc="decimals of the taxel readings in the JSON state"),
    }
    FILE: ClassVar[str] = "view.yaml"
    WHAT: ClassVar[str] = "view settings"

    host: str
    port: int
    node: str
    left_topic: str
    right_topic: str
    input_type: str
    calibration_path: str
    layout_path: str
    intensity_full_scale: float
    push_rate_hz: float
    history_s: float
    history_points: int
    stale_timeout_s: float
    diagnostics_stale_s: float
    send_timeout_s: float
    max_clients: int
    qos_depth: int
    taxel_decimals: int

    @property
    def node_name(self) -> str:
        """The inference node's name (last part of ``node``): its diagnostics statuses are ``<name>: <part>``."""
        return self.node.rstrip("/").rsplit("/", 1)[-1]


# ----------------------------------------------------------------------------- geometry


def _hull(points: np.ndarray) -> np.ndarray:
    """(N, 2) points -> their convex hull, counter-clockwise (Andrew's monotone chain; N <= 2: the points)."""
    pts = sorted(set(map(tuple, np.round(points, 9).tolist())))
    if len(pts) <= 2:
        return np.asarray(pts, dtype=np.float64)

    def cross(o: tuple, a: tuple, b: tuple) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list[tuple] = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.asarray(lower[:-1] + upper[:-1], dtype=np.float64)


def taxel_radius(coords: np.ndarray) -> float:
    """Half the median nearest-neighbour distance of (C, 2) coordinates (a drawing radius; 1 taxel: 0.01)."""
    if len(coords) < 2:
        return 0.01
    d = np.linalg.norm(coords[:, None, :] - coords[None, :, :], axis=-1)
    np.fill_diagonal(d, np.inf)
    return float(0.5 * np.median(d.min(axis=1)))


def region_outline(coords: np.ndarray, pad: float) -> np.ndarray:
    """The convex outline of a region's (N, 2) taxel coordinates padded by ``pad`` (any N >= 1)."""
    angles = np.linspace(0.0, 2.0 * math.pi, _OUTLINE_POINTS, endpoint=False)
    ring = pad * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    return _hull((_hull(coords)[:, None, :] + ring[None, :, :]).reshape(-1, 2))


def layout_geometry(layout: HandLayout) -> dict[str, Any]:
    """What the page draws once: taxel positions, drawing radius and region outlines, in the layout's metres.

    The left hand is drawn mirrored (x -> -x), as ``~/markers`` do (``mirror_left``).
    """
    coords = np.asarray(layout.coordinates, dtype=np.float64)
    r = taxel_radius(coords)
    regions = []
    for k, name in enumerate(layout.region_names):
        idx = layout.taxels_of_region(k)
        outline = region_outline(coords[idx], 1.25 * r)
        regions.append({"name": name, "kind": layout.region_kinds[k], "taxels": int(idx.size),
                        "centroid": np.round(layout.region_centroids[k].astype(np.float64), 5).tolist(),
                        "outline": np.round(outline, 5).tolist()})
    lo = np.min([np.min(np.asarray(reg["outline"]), axis=0) for reg in regions], axis=0)
    hi = np.max([np.max(np.asarray(reg["outline"]), axis=0) for reg in regions], axis=0)
    return {"name": layout.name, "num_taxels": layout.num_taxels, "fingerprint": layout.fingerprint(),
            "coordinates": np.round(coords, 5).tolist(), "radius": round(r, 5),
            "bounds": [np.round(lo, 5).tolist(), np.round(hi, 5).tolist()],
            "region_of_taxel": layout.region_of_taxel.astype(int).tolist(), "regions": regions,
            "mirror_left": True, "phases": list(PHASE_CLASSES)}


# ----------------------------------------------------------------------------- state


def _finite(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


@dataclass
class _Glove:
    """One glove's latest frame and its counters."""

    frame: np.ndarray | None = None
    at: float | None = None
    frames: int = 0
    errors: int = 0
    last_error: str = ""
    arrivals: collections.deque = field(default_factory=lambda: collections.deque(maxlen=256))


class ViewState:
    """The latest inputs and a bounded history; thread-safe (see the module docstring).

    Args:
        settings: the view's settings (staleness, history, rounding, colour scale).
        layout: the gloves' layout (C readings per frame).
    """

    def __init__(self, settings: ViewSettings, layout: HandLayout) -> None:
        self.settings = settings
        self.layout = layout
        self._lock = threading.Lock()
        self._gloves = {h: _Glove() for h in HANDS}
        self._pred: dict[str, float] = {}
        self._pred_at: float | None = None
        self._pred_stamp_ns = 0
        self._pred_delay_ms: float | None = None
        self._pred_count = 0
        self._pred_arrivals: collections.deque[float] = collections.deque(maxlen=256)
        self._history: collections.deque[tuple[float, dict[str, float]]] = collections.deque(
            maxlen=settings.history_points)
        self._diag: dict[str, dict[str, Any]] = {}
        self._diag_at: float | None = None
        self._model_info: dict[str, Any] | None = None
        self.seq = 0

    # ------------------------------------------------------------------ inputs (ROS callbacks)
    def on_frame(self, hand: str, frame: np.ndarray, now: float) -> None:
        """A decoded (C,) frame of ``hand`` arrived at ``now``."""
        with self._lock:
            g = self._gloves[hand]
            g.frame, g.at = frame, now
            g.frames += 1
            g.arrivals.append(now)
            self.seq += 1

    def on_frame_error(self, hand: str, text: str) -> None:
        """A message of ``hand`` that did not decode (``text``: why)."""
        with self._lock:
            g = self._gloves[hand]
            g.errors += 1
            g.last_error = text

    def on_prediction(self, values: dict[str, float], stamp_ns: int, now: float, delay_ms: float | None) -> None:
        """A ``~/prediction`` (``{name: value}``) stamped ``stamp_ns`` arrived ``delay_ms`` after its stamp."""
        keep = {k: v for k, v in values.items() if k.endswith("/contact") or "/transition/" in k}
        with self._lock:
            self._pred, self._pred_at, self._pred_stamp_ns, self._pred_delay_ms = dict(values), now, stamp_ns, delay_ms
            self._pred_count += 1
            self._pred_arrivals.append(now)
            self._history.append((now, keep))
            self.seq += 1

    def on_diagnostics(self, statuses: dict[str, dict[str, Any]], now: float) -> None:
        """``/diagnostics`` as ``diagnostics_to_dict`` gives it; only the inference node's statuses are kept."""
        prefix = f"{self.settings.node_name}: "
        mine = {k: v for k, v in statuses.items() if k.startswith(prefix)}
        if not mine:
            return
        with self._lock:
            self._diag.update(mine)
            self._diag_at = now
            self.seq += 1

    def on_model_info(self, info: dict[str, Any]) -> None:
        """The node's ``~/model_info`` (parsed JSON)."""
        with self._lock:
            self._model_info = dict(info)
            self.seq += 1

    # ------------------------------------------------------------------ snapshot (server threads)
    def snapshot(self, now: float) -> dict[str, Any]:
        """Everything the page shows, JSON-able (``GET /state``)."""
        with self._lock:
            hands = {h: self._hand(h, now) for h in HANDS}
            out = {"seq": self.seq, "layout": self.layout.name, "num_taxels": self.layout.num_taxels,
                   "hands": hands, "prediction": self._prediction(now), "history": self._history_series(now),
                   "node": self._node(now), "model_info": self._model_info,
                   "settings": {"stale_timeout_s": self.settings.stale_timeout_s,
                                "history_s": self.settings.history_s}}
        return out

    @staticmethod
    def _rate(arrivals: collections.deque, now: float, span: float = 2.0) -> float:
        recent = [t for t in arrivals if now - t <= span]
        return len(recent) / span if len(recent) >= 2 else 0.0

    def _hand(self, hand: str, now: float) -> dict[str, Any]:
        g, s = self._gloves[hand], self.settings
        age = None if g.at is None else now - g.at
        scale = s.intensity_full_scale
        taxels = None
        if g.frame is not None:
            frame = np.asarray(g.frame, dtype=np.float64)
            scale = scale or float(max(np.max(np.abs(frame)), 1e-9))
            taxels = np.round(np.where(np.isfinite(frame), frame, 0.0), s.taxel_decimals).tolist()
        node_stale = _finite(self._pred.get(f"status/{hand}_stale")) == 1.0
        out: dict[str, Any] = {"taxels": taxels, "full_scale": scale, "frame_age_s": age, "frames": g.frames,
                               "rate_hz": self._rate(g.arrivals, now), "errors": g.errors, "last_error": g.last_error,
                               "stale": age is None or age > s.stale_timeout_s, "node_flags_stale": node_stale}
        out.update(self._hand_prediction(hand))
        return out

    def _hand_prediction(self, hand: str) -> dict[str, Any]:
        p = self._pred
        probs = {c: _finite(p.get(f"{hand}/phase/{c}")) for c in PHASE_CLASSES}
        known = {c: v for c, v in probs.items() if v is not None}
        phase = max(known, key=known.__getitem__) if known else None
        trans = {k.rsplit("/", 1)[-1]: _finite(v) for k, v in p.items() if k.startswith(f"{hand}/transition/")}
        return {"phase": phase, "phase_probs": probs, "contact": _finite(p.get(f"{hand}/contact")),
                "transition": trans, "force": _finite(p.get(f"{hand}/force"))}

    def _prediction(self, now: float) -> dict[str, Any]:
        age = None if self._pred_at is None else now - self._pred_at
        wrist = {c: _finite(self._pred.get(f"wrist/{c}")) for c in WRIST_CLASSES}
        return {"count": self._pred_count, "stamp_ns": self._pred_stamp_ns, "age_s": age,
                "rate_hz": self._rate(self._pred_arrivals, now), "delay_ms": self._pred_delay_ms,
                "stale": age is None or age > self.settings.stale_timeout_s, "wrist": wrist}

    def _history_series(self, now: float) -> dict[str, Any]:
        span = self.settings.history_s
        while self._history and now - self._history[0][0] > span:
            self._history.popleft()
        names = sorted({k for _, vals in self._history for k in vals})
        return {"t": [round(t - now, 3) for t, _ in self._history],
                "series": {n: [_finite(vals.get(n)) for _, vals in self._history] for n in names}}

    def _node(self, now: float) -> dict[str, Any]:
        age = None if self._diag_at is None else now - self._diag_at
        prefix = f"{self.settings.node_name}: "
        statuses = [{"name": k[len(prefix):], "level": int(v.get("level", 3)),
                     "level_name": LEVEL_NAMES.get(int(v.get("level", 3)), "?"), "message": str(v.get("message", ""))}
                    for k, v in sorted(self._diag.items())]
        inf = self._diag.get(f"{prefix}inference", {})
        unknown = age is None or age > self.settings.diagnostics_stale_s
        level = 3 if unknown else max((st["level"] for st in statuses), default=3)
        return {"level": level, "level_name": LEVEL_NAMES.get(level, "?"), "diagnostics_age_s": age,
                "statuses": statuses, "model_id": inf.get("model_id"), "runtime": self._runtime(inf),
                "latency_ms": {q: _finite(inf.get(f"latency_ms.{q}")) for q in ("p50", "p99")},
                "inference_ms": {q: _finite(inf.get(f"inference_ms.{q}")) for q in ("p50", "p99")},
                "inferences": inf.get("inferences")}

    def _runtime(self, inference_status: dict[str, Any]) -> str | None:
        """The serving runtime: ``~/model_info``'s ``runtime`` (or ``serving_runtime`` / ``runtime_summary``; text or
        a mapping with ``name`` / ``dtype`` / ``device``), else a ``runtime`` key of the inference status."""
        info = self._model_info or {}
        rt = next((info[k] for k in ("runtime", "serving_runtime", "runtime_summary") if info.get(k)),
                  inference_status.get("runtime"))
        if isinstance(rt, dict):
            parts = [str(rt[k]) for k in ("name", "runtime", "dtype", "device") if rt.get(k) not in (None, "")]
            return " ".join(parts) or None
        return None if rt in (None, "") else str(rt)
