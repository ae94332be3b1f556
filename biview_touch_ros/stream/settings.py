"""The stream settings (T, S, synchronizer, window restart gap) and ``config/node.yaml``, the file they come from.

``config/node.yaml`` holds the ROS parameters of the package's two nodes. :class:`NodeSettings`
reads it: one declared table per node gives every parameter's meaning, unit and bounds (here, in
the ML core, so the replay and the window cache read the file without ROS;
``ros/params.py`` only maps these tables to ROS parameter descriptors).

:class:`StreamSettings` is what the frame -> pair -> window path
(:class:`~biview_touch_ros.stream.pipeline.StreamPipeline`) needs: T frames per window, stride S, the
synchronizer's slop, queue bound, regression tolerance and minimum frame spacing (rate-aware
settling), the gap that restarts the windows and
the stamp-outlier rule (``outlier_ns``, ``outlier_confirm_frames``), all in ns, plus the tolerance of
the paired input rate against the model's frame rate (``rate_tolerance``, relative) and whether each
glove is first resampled to the model's rate (``resample``).
:meth:`StreamSettings.from_params` builds it from the inference node's parameter values and is the
one place where their ms / s become ns (:func:`ms_to_ns`, :func:`s_to_ns`). The live node calls it
on its current parameters, the replay (:meth:`StreamSettings.from_node_config`) and the window
cache (``node_config`` of ``config/windows.yaml``) on the values in ``node.yaml``, so all three
pair and window frames alike.

No ROS import here.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

from biview_touch_ros.core.schema import ConfigError, Field, Settings
from biview_touch_ros.core.vocab import COMPUTE_DTYPES
from biview_touch_ros.stream.wire_types import INTEGER_INPUT_TYPES

__all__ = [
    "DTYPES", "GLOVE_SIM_NODE", "INFERENCE_NODE", "INPUT_TYPES", "NODE_TABLES", "QOS_PROFILES", "STALE_POLICIES",
    "SAMPLE_STAMPED", "STREAM_PARAMS", "NodeSettings", "StreamSettings", "flat_table", "flatten", "frame_spacing_ns",
    "ms_to_ns", "s_to_ns",
]

INFERENCE_NODE = "inference_node"
GLOVE_SIM_NODE = "glove_sim_node"
QOS_PROFILES = ("sensor_data", "reliable")
INPUT_TYPES = ("image", "float32_multiarray", *INTEGER_INPUT_TYPES)  # the integer ones: raw counts + a calibration
STALE_POLICIES = ("stop", "flag")
DTYPES = COMPUTE_DTYPES
#: input types whose frames carry their sample time (``header.stamp``); the others are stamped on arrival, so their
#: spacing has no bound (transport and executor jitter, bursts after a stall) and rate-aware settling is off for them
SAMPLE_STAMPED = ("image",)
MAX_FRAMES = 100000


def ms_to_ns(ms: float) -> int:
    """Milliseconds -> integer nanoseconds (rounded): the one ms -> ns conversion of the settings."""
    return int(round(float(ms) * 1e6))


def s_to_ns(s: float) -> int:
    """Seconds -> integer nanoseconds (rounded)."""
    return int(round(float(s) * 1e9))


def frame_spacing_ns(frame_rate_hz: float, jitter_ms: float, source: str = "inference_node parameters") -> int:
    """Least spacing of two consecutive stamps of one glove (ns): the nominal period minus the jitter bound.

    ``floor(1e9 / frame_rate_hz) - ms_to_ns(jitter_ms)``, the period rounded down so that a stream on
    an exact ``frame_rate_hz`` grid (integer ns stamps) respects the bound with ``jitter_ms`` = 0.

    Raises:
        ConfigError: ``jitter_ms`` not below the period (naming ``sync.jitter_ms``, ``frame_rate_hz`` and ``source``).
    """
    rate, jitter = float(frame_rate_hz), float(jitter_ms)
    if not (math.isfinite(rate) and rate > 0):
        raise ConfigError(f"{source}: frame_rate_hz = {frame_rate_hz!r}: expected a finite rate > 0 Hz")
    if not (math.isfinite(jitter) and jitter >= 0):
        raise ConfigError(f"{source}: sync.jitter_ms = {jitter_ms!r}: expected a finite number of ms >= 0")
    period_ns = math.floor(1e9 / rate)
    jitter_ns = ms_to_ns(jitter)
    if jitter_ns >= period_ns:
        raise ConfigError(
            f"{source}: sync.jitter_ms = {float(jitter_ms):g} ms is not below the frame period "
            f"{period_ns / 1e6:.3f} ms of frame_rate_hz = {float(frame_rate_hz):g} Hz; expected a jitter bound in "
            f"[0, {period_ns / 1e6:.3f}) ms with sync.rate_aware: true (or sync.rate_aware: false)")
    return period_ns - jitter_ns


def _positive(doc: str) -> Field:
    return Field("float", lo=0.0, lo_open=True, doc=doc)


# ------------------------------------------------------------------------------------------ stream fields
# declared once: node.yaml's keys and StreamSettings share these Field objects
WINDOW = Field("int", lo=1, hi=MAX_FRAMES, doc="T, frames per window; must equal the checkpoint's window")
STRIDE = Field("int", lo=1, hi=MAX_FRAMES, doc="S, paired frames between two inferences (two emitted windows)")
QUEUE_SIZE = Field("int", lo=1, hi=MAX_FRAMES, doc="bound of each side's synchronizer queue (frames)")
RATE_TOLERANCE = Field("float", lo=0.0, hi=10.0, doc="largest relative deviation |measured / model - 1| of the "
                       "paired input rate from the checkpoint's training frame rate before a WARN (node, replay) "
                       "or an error (windows)")
OUTLIER_CONFIRM = Field("int", lo=1, hi=1000, doc="consecutive frames that confirm a new timeline after a stamp "
                        "jump (a bag loop, a clock reset); fewer are dropped as bad_stamp outliers")
#: bound of a calibrated reading (model input units) that no glove reports; beyond it a frame is ``out_of_range``
READING_MIN = Field("float", doc="lowest calibrated reading (model input units) a glove can report; a frame with a "
                    "reading below it (or NaN / inf) is dropped as out_of_range (node, replay, windows)")
READING_MAX = Field("float", doc="highest calibrated reading (model input units) a glove can report; a frame with a "
                    "reading above it is dropped as out_of_range (node, replay, windows)")
RESAMPLE = Field("bool", doc="resample each glove to the model's frame rate (the checkpoint's) by linear "
                 "interpolation on stamps before pairing, onto one time grid for both gloves, so a 100 or 200 Hz "
                 "glove feeds a 60 Hz model (stream.pipeline.StreamResampler); false: frames pair as they "
                 "come and a rate mismatch is a WARN (node) or an error (replay, windows) unless --accept-rate")


@dataclass(frozen=True)
class StreamSettings(Settings):
    """How glove frames become pairs and windows (:class:`~.pipeline.StreamPipeline`); times in ns.

    Attributes:
        window: T, frames per window.
        stride: S, pairs between two emitted windows.
        slop_ns: largest |left - right| stamp difference that pairs (inclusive), ns.
        queue_size: bound of each side's synchronizer queue, frames (the window cache lifts it).
        regression_tolerance_ns: a stamp this much older than its side's newest is a regression (reset), ns.
        stale_gap_ns: a gap between consecutive pair stamps above this restarts the windows, ns
            (the node's ``stale.timeout_s``: a stalled glove's old frames are never glued to new ones).
        outlier_ns: a stamp more than this newer than its side's newest accepted stamp is a *jump*
            (as is a stamp older by more than ``regression_tolerance_ns``, e.g. a stamp of 0), ns.
        outlier_confirm_frames: a jump is a new timeline (a regression resets, as a bag loop should)
            once this many consecutive frames of its side confirm it; fewer are dropped as ``bad_stamp``.
        min_spacing_ns: least spacing of two consecutive stamps of one glove, ns >= 1: the synchronizer's
            rate-aware settling (:mod:`biview_touch_ros.stream.sync`; ``sync.rate_aware``: period - ``sync.jitter_ms``,
            :func:`frame_spacing_ns`, for sample-stamped input only: :data:`SAMPLE_STAMPED`); 1 = no rate
            knowledge (a pair waits for the next frame). With
            ``resample`` the pipeline uses the resampled grid's own spacing instead (exactly periodic).
        rate_tolerance: relative tolerance of the paired input rate against the model's frame rate
            (:func:`~biview_touch_ros.stream.pipeline.rate_mismatch`; node, replay and window cache alike).
        resample: resample each glove onto the model's frame-rate grid before pairing
            (:class:`~biview_touch_ros.stream.pipeline.StreamResampler`; the pipeline is given the model's rate).
        reading_min, reading_max: the physical range of a calibrated reading (model input units,
            ``input.reading_min`` / ``input.reading_max``): a frame with a reading outside it is dropped as
            ``out_of_range`` before the stamp gate (node, replay and window cache alike).
        sample_stamped: the frames carry their sample time (:data:`SAMPLE_STAMPED` input): a gap between
            consecutive stamps of more than 1.5 of the side's usual spacing counts the frames missing in it
            as ``lost`` (DDS or glove losses); headerless input (stamped on arrival) counts none.

    Rules: ``stride <= window`` (a stride above T would skip frames no window ever sees; the first
    window is due when the ring is full, then every S pairs: :class:`~biview_touch_ros.stream.window.RollingWindow`)
    and ``reading_min < reading_max``.
    """

    TABLE: ClassVar = {
        "window": WINDOW,
        "stride": STRIDE,
        "slop_ns": Field("int", lo=0, doc="largest |left - right| stamp difference that pairs (inclusive), ns"),
        "queue_size": QUEUE_SIZE,
        "regression_tolerance_ns": Field("int", lo=0, doc="backward stamp step that counts as a regression, ns"),
        "stale_gap_ns": Field("int", lo=0, doc="pair-stamp gap above which the windows restart, ns"),
        "outlier_ns": Field("int", lo=0, doc="forward stamp jump beyond which a frame is a suspected outlier, ns"),
        "outlier_confirm_frames": OUTLIER_CONFIRM,
        "min_spacing_ns": Field("int", lo=1, doc="least spacing of two consecutive stamps of one glove (rate-aware "
                                "settling; 1 = none), ns"),
        "rate_tolerance": RATE_TOLERANCE,
        "resample": RESAMPLE,
        "reading_min": Field("float", optional=True, default=-1000.0, doc=READING_MIN.doc),
        "reading_max": Field("float", optional=True, default=1000.0, doc=READING_MAX.doc),
        "sample_stamped": Field("bool", optional=True, default=False, doc="frames carry their sample time "
                                "(stamp gaps count lost frames)"),
    }
    WHAT: ClassVar[str] = "stream settings"

    window: int
    stride: int
    slop_ns: int
    queue_size: int
    regression_tolerance_ns: int
    stale_gap_ns: int
    outlier_ns: int
    outlier_confirm_frames: int
    min_spacing_ns: int
    rate_tolerance: float
    resample: bool
    reading_min: float = -1000.0
    reading_max: float = 1000.0
    sample_stamped: bool = False

    def validate(self, source: str) -> None:
        """``stride <= window`` and ``reading_min < reading_max`` (the class docstring)."""
        if self.stride > self.window:
            raise ConfigError(
                f"{source}: stride = {self.stride} exceeds window = {self.window}: a window is due every stride "
                f"pairs once T = {self.window} are held, so {self.stride - self.window} pair(s) between two windows "
                f"would never reach any window; expected 1 <= stride <= window ({self.window})")
        if not self.reading_min < self.reading_max:
            raise ConfigError(f"{source}: input.reading_min = {self.reading_min:g} is not below input.reading_max = "
                              f"{self.reading_max:g}; expected the physical range of a calibrated reading, min < max")

    @classmethod
    def from_params(cls, params: Mapping[str, Any], source: str = "inference_node parameters") -> StreamSettings:
        """From the inference node's parameters (dotted names, as in :data:`STREAM_PARAMS`); ms / s -> ns here.

        Args:
            params: ``{"window": T, "stride": S, "sync.slop_ms": ms, "sync.queue_size": n,
                "sync.regression_tolerance_ms": ms, "sync.outlier_ms": ms, "sync.outlier_confirm_frames": n,
                "sync.rate_aware": b, "sync.jitter_ms": ms, "frame_rate_hz": Hz, "input_type": t,
                "stale.timeout_s": s, "frame_rate_tolerance": r, "resample": b, ...}`` (other keys ignored).
            source: where the values come from (error messages).

        Raises:
            ConfigError: a missing key, an invalid value, or (``sync.rate_aware``) ``sync.jitter_ms`` not
                below the period of ``frame_rate_hz``.
        """
        missing = [k for k in STREAM_PARAMS if k not in params]
        if missing:
            raise ConfigError(f"{source}: missing stream parameter(s) {missing}")
        return cls.from_dict({
            "window": params["window"],
            "stride": params["stride"],
            "slop_ns": ms_to_ns(params["sync.slop_ms"]),
            "queue_size": params["sync.queue_size"],
            "regression_tolerance_ns": ms_to_ns(params["sync.regression_tolerance_ms"]),
            "stale_gap_ns": s_to_ns(params["stale.timeout_s"]),
            "outlier_ns": ms_to_ns(params["sync.outlier_ms"]),
            "outlier_confirm_frames": params["sync.outlier_confirm_frames"],
            "min_spacing_ns": (frame_spacing_ns(params["frame_rate_hz"], params["sync.jitter_ms"], source)
                               if params["sync.rate_aware"] and params["input_type"] in SAMPLE_STAMPED else 1),
            "rate_tolerance": params["frame_rate_tolerance"],
            "resample": params["resample"],
            "reading_min": params["input.reading_min"],
            "reading_max": params["input.reading_max"],
            "sample_stamped": params["input_type"] in SAMPLE_STAMPED,
        }, source)

    @classmethod
    def from_node_config(cls, path: str | os.PathLike | None = None, **overrides: Any) -> StreamSettings:
        """The inference node's stream settings in ``config/node.yaml`` (or ``path``); no ROS needed.

        Keyword ``overrides`` (attribute names: ``stride``, ``window``, ``slop_ns``, ...) win when not
        None and are validated like the file.
        """
        node = NodeSettings.load(path)
        settings = node.stream()
        changes = {k: v for k, v in overrides.items() if v is not None}
        return settings.replace(f"{node.source} (with overrides {changes})", **changes) if changes else settings


#: the inference node's parameters that make up its :class:`StreamSettings` (a change rebuilds the pipeline)
STREAM_PARAMS: tuple[str, ...] = ("window", "stride", "sync.slop_ms", "sync.queue_size",
                                  "sync.regression_tolerance_ms", "sync.outlier_ms", "sync.outlier_confirm_frames",
                                  "sync.rate_aware", "sync.jitter_ms", "frame_rate_hz", "input_type",
                                  "stale.timeout_s", "frame_rate_tolerance", "resample", "input.reading_min",
                                  "input.reading_max")


# ------------------------------------------------------------------------------------------ node.yaml
_QOS = Field("map", doc="QoS of the glove topics", spec={
    "profile": Field("choice", choices=QOS_PROFILES,
                     doc="input QoS: sensor_data (best effort, keep last) or reliable (keep last)"),
    "depth": Field("int", lo=1, hi=10000, doc="history depth of the glove subscriptions / publishers (messages)"),
})

INFERENCE_NODE_TABLE: dict[str, Field] = {
    "model_path": Field("str", empty_ok=True, doc="checkpoint file; empty = the shipped models/biview_small.pt. "
                        "Changing it at runtime loads the new model off the hot path and swaps it atomically"),
    "layout_path": Field("str", empty_ok=True, doc="hand layout file; empty = the shipped config/hand_layout.yaml"),
    "device": Field("str", pattern=r"cpu|cuda(:\d+)?|mps",
                    doc="torch device: cpu, cuda, cuda:N or mps (changing it reloads the model)"),
    "dtype": Field("choice", choices=DTYPES, doc="inference precision (changing it reloads the model)"),
    # choices: biview_touch_ros.serving.runtime_settings.RUNTIME_CHOICES (a test checks they agree)
    "runtime": Field("choice", choices=("torch", "torch-compile", "openvino", "auto"),
                     doc="inference runtime: torch (eager), torch-compile, openvino, or auto = the fastest that "
                         "passes the check against eager fp32 on the checkpoint's reference window "
                         "(config/runtimes.yaml; changing it reloads the model)"),
    "runtime_cache_dir": Field("str", empty_ok=True, doc="where converted / compiled models are cached; empty = "
                               "$BIVIEW_TOUCH_CACHE_DIR, else ~/.cache/biview_touch_ros"),
    "torch_threads": Field("int", lo=0, hi=1024, doc="torch intra-op threads, set once at start-up; 0 = torch default"),
    "window": WINDOW,
    "stride": STRIDE,
    "frame_rate_hz": _positive("nominal glove frame rate (Hz): the expected input rate in diagnostics, and with "
                               "sync.rate_aware the period the synchronizer's minimum frame spacing comes from"),
    "frame_rate_tolerance": RATE_TOLERANCE,
    "resample": RESAMPLE,
    "input_type": Field("choice", choices=INPUT_TYPES,
                        doc="glove message type: image (sensor_msgs/Image 32FC1 1xC, stamped) or "
                            "float32_multiarray (std_msgs/Float32MultiArray, stamped on arrival) or raw ADC counts "
                            "in wiring order, stamped on arrival and converted by calibration_path: "
                            "uint8_multiarray / uint16_multiarray / int16_multiarray (std_msgs/UInt8MultiArray, "
                            "UInt16MultiArray, Int16MultiArray)"),
    "calibration_path": Field("str", empty_ok=True, doc="calibration YAML of a raw glove (counts -> the model's "
                              "input units per taxel, wiring -> canonical order; biview_touch_ros.stream.glove_input); "
                              "required for the integer input types, empty = none. Checked at configure (an "
                              "invalid file fails it naming the key); a runtime change is loaded and checked "
                              "before it replaces the old one"),
    "oversize_factor": Field("float", lo=1.0, hi=1000.0, doc="a glove message carrying more than this many "
                             "times the values a frame has (the layout's C; raw counts: the calibration's "
                             "wiring_width) is dropped as oversized before any conversion"),
    "oversize_release_s": _positive("once a glove sent no oversized message for this long (s) after one, its "
                                    "subscription is recreated: DDS keeps the buffers of the largest messages of "
                                    "its history (qos.depth) until the reader goes, which would pin that memory"),
    "qos": _QOS,
    "input": Field("map", doc="what a glove can report (checked on every frame; biview_touch_ros.stream.glove_input)",
                   spec={
        "reading_min": READING_MIN,
        "reading_max": READING_MAX,
        "saturation_window_frames": Field("int", lo=1, hi=MAX_FRAMES, doc="frames per glove over which the fraction "
                                          "of saturated taxels is measured (raw gloves)"),
        "saturation_warn_fraction": Field("float", lo=0.0, hi=1.0, doc="fraction (0..1) of a glove's live "
                                          "taxel readings saturated over the last saturation_window_frames above "
                                          "which /diagnostics WARNs, naming the hand and the fraction"),
    }),
    "sync": Field("map", doc="the TimeSynchronizer (biview_touch_ros.stream.sync)", spec={
        "slop_ms": Field("float", lo=0.0, doc="largest |left - right| stamp difference that pairs (ms, inclusive); "
                         "changing it resets the synchronizer"),
        "queue_size": QUEUE_SIZE,
        "regression_tolerance_ms": Field("float", lo=0.0, doc="a stamp older than its side's newest by more than "
                                         "this is a regression (bag loop / clock reset) and resets queues and "
                                         "windows (ms) once outlier_confirm_frames frames confirm it"),
        "outlier_ms": Field("float", lo=0.0, doc="a stamp more than this newer than its side's newest is a jump "
                            "(ms); a jump (or a regression) that fewer than outlier_confirm_frames consecutive "
                            "frames confirm is an outlier, dropped and counted as bad_stamp, and resets nothing"),
        "outlier_confirm_frames": OUTLIER_CONFIRM,
        "rate_aware": Field("bool", doc="rate-aware settling: a pair is released as soon as no frame that can still "
                            "arrive could be nearer, knowing that one glove's consecutive stamps are at least "
                            "1 / frame_rate_hz - jitter_ms apart (gloves within a fraction of a period pair on the "
                            "second frame's arrival instead of the next frame's); false: no rate knowledge, one "
                            "period of added latency. Same pairs for streams within the bound; closer frames are "
                            "counted (spacing_violations). Only for input stamped with its sample time (input_type "
                            "image): frames stamped on arrival have no such bound"),
        "jitter_ms": Field("float", lo=0.0, doc="how much shorter than the nominal period (1 / frame_rate_hz) the "
                           "spacing of two consecutive stamps of one glove may be (ms); must be below the period "
                           "when rate_aware"),
    }),
    "stale": Field("map", doc="a glove that stops sending", spec={
        "timeout_s": _positive("a glove with no frame for this long (steady clock, s) is stale; a gap this long "
                               "between pair stamps restarts the windows"),
        "policy": Field("choice", choices=STALE_POLICIES, doc="stale glove: stop = publish nothing until it "
                        "returns; flag = keep predicting with its last frame held and status/<hand>_stale = 1"),
        "check_period_s": _positive("how often staleness is checked (s)"),
    }),
    "inference": Field("map", doc="the model", spec={
        "warmup_iterations": Field("int", lo=0, hi=1000, doc="forward passes on zeros before the first real one"),
    }),
    "diagnostics": Field("map", doc="/diagnostics", spec={
        "period_s": _positive("/diagnostics publish period (s)"),
        "latency_samples": Field("int", lo=10, hi=1000000, doc="latency / inference-time samples kept for p50 / p99"),
        "min_rate_fraction": Field("float", lo=0.0, hi=1.0,
                                   doc="input rate below this fraction of frame_rate_hz is a WARN"),
        "stall_warn_s": _positive("both gloves send but no pair formed, or no prediction went out beyond the "
                                  "time a window takes to fill ((window + stride) frames at frame_rate_hz; no "
                                  "allowance once window + stride pairs formed), for this long: WARN (s)"),
        "stall_error_s": _positive("the same stall lasting this long: ERROR (s)"),
        "drop_window_s": _positive("sliding window over which each glove's drop fraction is measured (s)"),
        "drop_fraction_warn": Field("float", lo=0.0, hi=1.0, doc="a glove's fraction (0..1) of frames dropped "
                                    "(any reason) or dropped by the synchronizer over drop_window_s above this: "
                                    "WARN naming each reason"),
        "drop_error_after_s": _positive("a drop fraction above drop_fraction_warn for this long: ERROR (s)"),
        "output_error_hold_s": _positive("a model output that is not finite is never published; the inference "
                                         "status stays ERROR for this long after the last withheld window (s)"),
    }),
    "markers": Field("map", doc="~/markers (visualization_msgs/MarkerArray)", spec={
        "enabled": Field("bool", doc="publish ~/markers"),
        "max_rate_hz": _positive("upper bound of the ~/markers publish rate (Hz)"),
        "frame_id": Field("str", doc="frame of the markers"),
        "hand_spacing_m": _positive("distance between the two drawn hands (m)"),
        "intensity_full_scale": _positive("reading shown at full colour (sensor units)"),
        "point_size_m": _positive("taxel point size (m)"),
        "region_size_m": _positive("region sphere diameter (m)"),
        "text_height_m": _positive("phase text height (m)"),
    }),
    "autostart": Field("bool", doc="walk the lifecycle to active at start-up (no lifecycle manager needed); "
                       "a failed configure then exits non-zero"),
    "log_throttle_s": _positive("minimum period between repeated warnings of one kind (s)"),
}

GLOVE_SIM_NODE_TABLE: dict[str, Field] = {
    "corpus_config": Field("str", doc="corpus config (file name under config/ or a path) whose session "
                           "simulation drives the gloves"),
    "rate_hz": Field("float", lo=0.0, doc="glove frame rate (Hz); 0 = the corpus config's rate"),
    "seed": Field("int", lo=-1, doc="corpus seed; -1 = the corpus config's seed"),
    "tasks": Field("str", empty_ok=True, doc="comma-separated task names to simulate; empty = all tasks of the corpus"),
    "start_session": Field("int", lo=0, doc="index of the first simulated session in the corpus plan (then the next "
                           "ones, cycling)"),
    "input_type": Field("choice", choices=INPUT_TYPES, doc="published glove message type (an integer type: "
                        "the readings as raw counts in wiring order by calibration_path's inverse)"),
    "calibration_path": Field("str", empty_ok=True, doc="calibration YAML whose inverse (GloveCalibration.to_raw) "
                              "turns the readings into raw counts; required for the integer input types, "
                              "empty = none"),
    "qos": _QOS,
    "publish_force": Field("bool", doc="also publish calibrated force (newtons per taxel) on <hand>/force"),
    "publish_wrist": Field("bool", doc="also publish the wrist tracker's poses on <hand>/wrist_pose"),
    "ground_truth_window": Field("int", lo=1, hi=MAX_FRAMES,
                                 doc="T of the ground-truth phase/contact labels on ~/ground_truth (frames)"),
    "tick_hz": _positive("publishing timer rate (Hz); each tick sends the messages that became due"),
    "max_catchup_messages": Field("int", lo=1, hi=1000000, doc="messages sent at most per tick; when further "
                                  "behind, the oldest due messages are skipped (counted)"),
}

#: node name -> its parameter table (nested sections; ROS names are the dotted key paths)
NODE_TABLES: dict[str, dict[str, Field]] = {INFERENCE_NODE: INFERENCE_NODE_TABLE, GLOVE_SIM_NODE: GLOVE_SIM_NODE_TABLE}


def _node_section(name: str, table: dict[str, Field]) -> Field:
    return Field("map", optional=True, doc=f"the {name} node", spec={
        "ros__parameters": Field("map", spec=table, doc=f"{name}'s ROS parameters (their defaults)"),
    })


def flatten(doc: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested mapping -> ``{"a.b": value}`` (ROS parameter names)."""
    out: dict[str, Any] = {}
    for key, value in doc.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, name + "."))
        else:
            out[name] = value
    return out


def flat_table(table: Mapping[str, Field], prefix: str = "") -> dict[str, Field]:
    """A nested table's leaves by dotted name (``sync.slop_ms``), in declaration order."""
    out: dict[str, Field] = {}
    for key, f in table.items():
        if f.kind == "map":
            out.update(flat_table(f.table, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = f
    return out


@dataclass(frozen=True)
class NodeSettings(Settings):
    """``config/node.yaml``: the default ROS parameters of ``inference_node`` and ``glove_sim_node``.

    Each node's section (``<node>: ros__parameters: ...``) may be left out of a file that serves
    only the other node; :meth:`parameters` then says so.
    """

    TABLE: ClassVar = {INFERENCE_NODE: _node_section(INFERENCE_NODE, INFERENCE_NODE_TABLE),
                       GLOVE_SIM_NODE: _node_section(GLOVE_SIM_NODE, GLOVE_SIM_NODE_TABLE)}
    FILE: ClassVar[str] = "node.yaml"
    WHAT: ClassVar[str] = "node parameters"

    inference_node: Any
    glove_sim_node: Any

    #: the file the settings were read from (set by :meth:`from_dict`; not a settings key)
    source: ClassVar[str] = "<dict>"

    @classmethod
    def from_dict(cls, doc: Any, source: str = "node parameters") -> NodeSettings:
        """Validate every node's parameters against its table; raises :class:`ConfigError` naming ``source``."""
        obj = super().from_dict(doc, source)
        object.__setattr__(obj, "source", source)
        if obj.inference_node is not None:
            obj.stream()  # the rules across keys (sync.jitter_ms below the period of frame_rate_hz)
        return obj

    def parameters(self, node: str) -> dict[str, Any]:
        """``{dotted name: value}`` of ``node``'s parameters, in table order (the node's defaults)."""
        if node not in NODE_TABLES:
            raise ConfigError(f"{self.source}: unknown node {node!r} (known: {', '.join(NODE_TABLES)})")
        section = getattr(self, node)
        if section is None:
            raise ConfigError(f"{self.source}: no '{node}: ros__parameters:' section")
        return flatten(section.ros__parameters.to_dict())

    def stream(self) -> StreamSettings:
        """The inference node's :class:`StreamSettings`."""
        return StreamSettings.from_params(self.parameters(INFERENCE_NODE), self.source)
