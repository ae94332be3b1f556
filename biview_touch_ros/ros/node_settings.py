"""The inference node's parameters as typed, frozen settings: parsed once per (re)configure or parameter change.

ROS hands the node flat values under dotted names (``sync.slop_ms``); :meth:`InferenceNodeParams.from_values`
is the one place those names are read: each value is normalized by its declared field
(:data:`~biview_touch_ros.stream.settings.INFERENCE_NODE_TABLE`; an integer given for a float
parameter becomes a float) into one record per ``config/node.yaml`` section (same attribute names
as the file's keys), and the derived settings the node's parts are built with come with them:
:attr:`InferenceNodeParams.stream` (:class:`~biview_touch_ros.stream.settings.StreamSettings`, the
pipeline), :attr:`DiagnosticsParams.limits` (:class:`~biview_touch_ros.ros.diagnostics.FaultLimits`)
and :attr:`MarkerParams.style` (:class:`~biview_touch_ros.ros.markers.MarkerStyle`).

:class:`ParamValues` is the node's mutable mirror of its ROS parameters (``{dotted name: value}``)
and keeps the typed record of the current values, parsed again only after a value changed.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from biview_touch_ros.core.schema import ConfigError, check
from biview_touch_ros.ros.diagnostics import FaultLimits
from biview_touch_ros.ros.markers import MarkerStyle
from biview_touch_ros.ros.worker import LoadRequest
from biview_touch_ros.stream.settings import INFERENCE_NODE_TABLE, StreamSettings, flat_table

__all__ = ["DiagnosticsParams", "InferenceNodeParams", "InferenceParams", "InputParams", "MarkerParams", "ParamValues",
           "QosParams", "StaleParams", "SyncParams"]

_FIELDS = flat_table(INFERENCE_NODE_TABLE)


@dataclass(frozen=True)
class QosParams:
    """``qos.*``: the glove subscriptions' QoS profile and the history depth (messages)."""

    profile: str
    depth: int


@dataclass(frozen=True)
class InputParams:
    """``input.*``: the physical range of a calibrated reading (model units) and the saturation WARN (frames, 0..1)."""

    reading_min: float
    reading_max: float
    saturation_window_frames: int
    saturation_warn_fraction: float


@dataclass(frozen=True)
class SyncParams:
    """``sync.*``: the synchronizer in the file's units (ms); the pipeline's ns: ``InferenceNodeParams.stream``."""

    slop_ms: float
    queue_size: int
    regression_tolerance_ms: float
    outlier_ms: float
    outlier_confirm_frames: int
    rate_aware: bool
    jitter_ms: float


@dataclass(frozen=True)
class StaleParams:
    """``stale.*``: staleness timeout (s), policy (``stop`` / ``flag``), check period (s)."""

    timeout_s: float
    policy: str
    check_period_s: float


@dataclass(frozen=True)
class InferenceParams:
    """``inference.*``: forward passes on zeros before the first real one."""

    warmup_iterations: int


@dataclass(frozen=True)
class DiagnosticsParams:
    """``diagnostics.*``: publish period (s), latency samples kept, the fault limits, the non-finite output ERROR
    hold (s)."""

    period_s: float
    latency_samples: int
    min_rate_fraction: float
    stall_warn_s: float
    stall_error_s: float
    drop_window_s: float
    drop_fraction_warn: float
    drop_error_after_s: float
    output_error_hold_s: float

    @property
    def limits(self) -> FaultLimits:
        """The :class:`FaultLimits` these values give."""
        return FaultLimits(**{f.name: getattr(self, f.name) for f in dataclasses.fields(FaultLimits)})


@dataclass(frozen=True)
class MarkerParams:
    """``markers.*``: whether and how often ``~/markers`` is published (Hz), and its display style."""

    enabled: bool
    max_rate_hz: float
    frame_id: str
    hand_spacing_m: float
    intensity_full_scale: float
    point_size_m: float
    region_size_m: float
    text_height_m: float

    @property
    def style(self) -> MarkerStyle:
        """The :class:`MarkerStyle` these values give."""
        return MarkerStyle(**{f.name: getattr(self, f.name) for f in dataclasses.fields(MarkerStyle)})


#: section name -> its record (the nested maps of ``config/node.yaml``'s inference node)
SECTIONS: dict[str, type] = {"qos": QosParams, "input": InputParams, "sync": SyncParams, "stale": StaleParams,
                             "inference": InferenceParams, "diagnostics": DiagnosticsParams,
                             "markers": MarkerParams}


@dataclass(frozen=True)
class InferenceNodeParams:
    """Every parameter of ``inference_node`` (``config/node.yaml``), typed; sections as records.

    Attributes (besides the parameters):
        stream: the :class:`StreamSettings` of these values (what the stream pipeline is built with).
    """

    model_path: str
    layout_path: str
    device: str
    dtype: str
    runtime: str
    runtime_cache_dir: str
    torch_threads: int
    window: int
    stride: int
    frame_rate_hz: float
    frame_rate_tolerance: float
    resample: bool
    input_type: str
    calibration_path: str
    oversize_factor: float
    oversize_release_s: float
    qos: QosParams
    input: InputParams
    sync: SyncParams
    stale: StaleParams
    inference: InferenceParams
    diagnostics: DiagnosticsParams
    markers: MarkerParams
    autostart: bool
    log_throttle_s: float
    stream: StreamSettings

    @classmethod
    def from_values(cls, values: Mapping[str, Any], source: str = "inference_node parameters") -> InferenceNodeParams:
        """From ``{dotted name: value}`` (every parameter of the node; other keys ignored).

        Raises:
            ConfigError: a missing or invalid value, or the rules across keys
                (:meth:`StreamSettings.from_params`: ``sync.jitter_ms`` below the frame period), naming ``source``.
        """
        missing = [k for k in _FIELDS if k not in values]
        if missing:
            raise ConfigError(f"{source}: missing parameter(s) {missing}")
        stream = StreamSettings.from_params(values, source)
        try:
            plain = {k: check(values[k], f, k) for k, f in _FIELDS.items()}
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None
        sections = {name: rec(**{f.name: plain[f"{name}.{f.name}"] for f in dataclasses.fields(rec)})
                    for name, rec in SECTIONS.items()}
        top = {f.name: plain[f.name] for f in dataclasses.fields(cls) if f.name not in SECTIONS and f.name != "stream"}
        return cls(**top, **sections, stream=stream)

    def load_request(self, token: int = 0) -> LoadRequest:
        """The model these values ask for (``model_path``, ``device``, ``dtype``)."""
        return LoadRequest(self.model_path, self.device, self.dtype, token=token)


def _declared_names() -> set[str]:
    names = {f.name for f in dataclasses.fields(InferenceNodeParams) if f.name not in SECTIONS} - {"stream"}
    return names | {f"{s}.{f.name}" for s, rec in SECTIONS.items() for f in dataclasses.fields(rec)}


if _declared_names() != set(_FIELDS):  # the records follow the declared table (stream/settings.py)
    raise AssertionError(f"InferenceNodeParams and INFERENCE_NODE_TABLE differ: {_declared_names() ^ set(_FIELDS)}")


class ParamValues(dict):
    """The node's ROS parameter values ``{dotted name: value}`` and their typed form (:attr:`settings`).

    The typed record is parsed once after each change (assignment), on first use; thread-safe (the
    worker thread reads it while the executor thread applies a change).
    """

    def __init__(self, values: Mapping[str, Any], source: str) -> None:
        super().__init__(values)
        self.source = source
        self._lock = threading.Lock()
        self._settings: InferenceNodeParams | None = None

    def __setitem__(self, key: str, value: Any) -> None:
        with self._lock:
            super().__setitem__(key, value)
            self._settings = None

    @property
    def settings(self) -> InferenceNodeParams:
        """The current values, typed (raises :class:`ConfigError` for values that break a rule across keys)."""
        with self._lock:
            if self._settings is None:
                self._settings = InferenceNodeParams.from_values(self, self.source)
            return self._settings

    def with_changes(self, changed: Mapping[str, Any]) -> InferenceNodeParams:
        """The typed values as they would be after ``changed`` (nothing is changed)."""
        return InferenceNodeParams.from_values({**self, **changed}, self.source)
