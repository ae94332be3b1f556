"""``inference_node``: online bimanual BiView-Touch inference next to the glove drivers (a lifecycle node).

Run: ``inference_node --ros-args --params-file config/node.yaml -r left/taxels:=/my/left/topic``
(or ``biview-touch node --ros-args ...``). Parameters: ``config/node.yaml`` (each one's meaning and
constraints: :mod:`biview_touch_ros.stream.settings`, as ROS descriptors: :mod:`biview_touch_ros.ros.params`).

Interface (all names relative, remappable):

* subscribes ``left/taxels``, ``right/taxels``: ``sensor_msgs/Image`` 32FC1 1 x C stamped with the
  sample time, or (``input_type: float32_multiarray``) ``std_msgs/Float32MultiArray`` stamped on
  arrival with the node clock, or a raw glove's ADC counts in wiring order (``input_type:
  uint8_multiarray`` / ``uint16_multiarray`` / ``int16_multiarray``: ``std_msgs/UInt8MultiArray``,
  ``UInt16MultiArray``, ``Int16MultiArray``), stamped on arrival and converted to the model's units
  in canonical order by the calibration ``calibration_path`` names
  (:class:`~biview_touch_ros.stream.glove_input.GloveCalibration`, loaded and checked against the layout at
  configure; saturated readings are counted in ``/diagnostics``); sensor-data QoS by default
  (``qos.profile``);
* publishes ``~/prediction`` (``sensor_msgs/JointState`` as named values, ``header.stamp`` = stamp of
  the window's last frame, names = :func:`~biview_touch_ros.serving.inference.prediction_names` then
  ``status/left_stale``, ``status/right_stale``), ``~/markers`` (``visualization_msgs/MarkerArray``)
  and ``/diagnostics`` (``diagnostic_msgs/DiagnosticArray``);
* service ``~/reload`` (``std_srvs/Trigger``): reload ``model_path`` (e.g. after the file changed).

Data path: subscription callback (executor thread) -> decode + validate -> shared
:class:`~biview_touch_ros.stream.pipeline.StreamPipeline` (TimeSynchronizer + two RollingWindows, configured by
the :class:`~biview_touch_ros.stream.settings.StreamSettings` of the current parameters) -> every
``stride`` pairs a window job goes into a latest-only slot -> one worker thread runs the Predictor
and publishes. A burst replaces pending work instead of queueing it. The synchronizer is rate-aware
(``sync.rate_aware``, ``sync.jitter_ms``): gloves within a fraction of a period of each other pair on
the arrival of the second frame, not one period later. Every published window's way through the node
is timed (monotonic clock: arrival of its last pair's frames, pair release, slot, worker start,
inference, message, publish) and ``/diagnostics`` gives p50 / p99 of each stage and of stamp ->
publish minus inference (:data:`~biview_touch_ros.ros.diagnostics.LATENCY_STAGES`). Bad frames (encoding, width,
NaN/inf, and the pipeline's own ``duplicate`` / ``bad_stamp`` drops) are dropped, counted per reason
and logged throttled per glove and reason (``log_throttle_s``; held-back messages are counted in the
next one). Every pipeline reset is logged once with its reason. No bad message stops the node.

Faults (``/diagnostics``, :mod:`biview_touch_ros.ros.diagnostics`): both gloves send but no pair forms,
or no prediction goes out beyond the time a window takes to fill (WARN after
``diagnostics.stall_warn_s``, ERROR after ``diagnostics.stall_error_s``); a glove's drop fraction over
the last ``diagnostics.drop_window_s`` above ``diagnostics.drop_fraction_warn``, per reason (ERROR
once sustained for ``diagnostics.drop_error_after_s``); the paired input rate (from the pair stamps)
off the model's frame rate beyond ``frame_rate_tolerance`` (WARN naming both rates,
:func:`~biview_touch_ros.stream.pipeline.rate_mismatch`); a publisher of another message type on an input
topic (named with its type and node). Each status level change is logged once; pair dt
(left - right) statistics are in the ``sync`` status.

Lifecycle: configure loads the layout and model (``torch.set_num_threads`` once per process,
warm-up forwards) and creates publishers and the reload service; activate subscribes and starts
the timers; deactivate unsubscribes; cleanup releases everything. With ``autostart`` (default) the
node walks itself to active; a failed configure then exits non-zero with the reason.

Model reload: a new ``model_path`` / ``device`` / ``dtype`` (parameter change) or ``~/reload`` is
loaded and warmed on a loader thread while the old model keeps serving, then swapped in by one
reference assignment. A model that fails to load or does not fit (window, taxel count) is refused:
the old one keeps serving, the parameter returns to its old value, the log and ``/diagnostics``
(``last_reload``) say why. The service answers at once (loads take a while and the executor must
keep serving the gloves): success = the load was started.

Staleness (steady clock): a glove without frames for ``stale.timeout_s`` is stale (WARN). Policy
``stop``: the synchronizer and windows are reset and nothing is published until both gloves are
live again; ``flag``: predictions continue with the stale glove's last frame held and
``status/<hand>_stale = 1``. When the glove returns, the pipeline restarts (fresh windows).
"""

from __future__ import annotations

import argparse
import collections
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Float32MultiArray, Int16MultiArray, UInt8MultiArray, UInt16MultiArray
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from biview_touch_ros.core.frame_faults import FRAME_DROP_REASONS, DropCounts, FrameError
from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.ros import params as P
from biview_touch_ros.ros.diagnostics import (
    LATENCY_STAGES,
    LEVEL_NAMES,
    FaultLimits,
    FaultMonitor,
    KeyedThrottle,
    NodeHealth,
    RateMeter,
    SampleStats,
    build_diagnostics,
    level_int,
)
from biview_touch_ros.ros.executable import add_ros_args, run_node, spin
from biview_touch_ros.ros.markers import HandMarkers, HandSummary, MarkerStyle
from biview_touch_ros.ros.messages import (
    INPUT_MSG_CLASSES,
    INPUT_MSG_TYPES,
    image_stamp_ns,
    image_to_frame,
    int_multiarray_to_raw,
    joint_state_names,
    multiarray_to_frame,
    prediction_to_joint_state,
    type_mismatches_by_type,
)
from biview_touch_ros.ros.staleness import StaleTracker
from biview_touch_ros.ros.worker import InferenceWorker, LoadRequest, ModelLoader
from biview_touch_ros.stream.glove_input import GloveCalibration, is_integer_input, load_calibration
from biview_touch_ros.stream.pipeline import StreamPipeline, WindowJob, rate_mismatch
from biview_touch_ros.stream.settings import STREAM_PARAMS, StreamSettings
from biview_touch_ros.stream.sync import SIDES

_RELOAD_KEYS = ("model_path", "device", "dtype", "runtime")
_torch_threads_set = False


def set_torch_threads_once(n: int) -> None:
    """``torch.set_num_threads(n)`` the first time it is called in this process (n = 0: leave torch's default)."""
    global _torch_threads_set
    if _torch_threads_set:
        return
    import torch

    if n > 0:
        torch.set_num_threads(n)
    _torch_threads_set = True


@dataclass(slots=True)
class TimedJob:
    """A window on its way to the worker, with the monotonic times (``time.monotonic()`` s) it passed so far.

    Attributes:
        job: the window.
        arrival: callback entry of the later-arriving frame of the window's last pair.
        callback: callback entry of the frame whose offer released the window (>= ``arrival``).
        release: the stream pipeline returned the window.
        queued: the window went into the worker's latest-only slot.
    """

    job: WindowJob
    arrival: float
    callback: float
    release: float
    queued: float = 0.0

    @property
    def stamp_ns(self) -> int:
        """The window's stamp (ns)."""
        return self.job.stamp_ns


class InferenceNode(LifecycleNode):
    """The managed inference node; see the module docstring.

    Raises:
        ConfigError: at construction, for an invalid parameter value (with the reason).
    """

    def __init__(self, node_name: str = P.INFERENCE_NODE, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self._specs = P.spec_table(P.INFERENCE_SPECS)
        self.p: dict[str, Any] = P.declare_params(self, P.INFERENCE_SPECS, P.load_defaults(P.INFERENCE_NODE))
        self.stream_settings()  # the rules across parameters (sync.jitter_ms below the frame period): ConfigError
        self._lock = threading.Lock()
        self._predictor: Any = None
        self._names: list[str] = []
        self._layout: HandLayout | None = None
        self._calibration: GloveCalibration | None = None  # raw integer input only
        self._checked_calibration: tuple[str, GloveCalibration | None] | None = None  # validated, not yet applied
        self._pipeline: StreamPipeline | None = None
        self._markers: HandMarkers | None = None
        self._worker: InferenceWorker | None = None
        self._loader: ModelLoader | None = None
        self._subs: list[Any] = []
        self._io_timers: list[Any] = []
        self._diag_timer: Any = None
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)  # timers that must run without /clock too
        self._pred_pub = self._marker_pub = self._diag_pub = None
        self._reload_srv = None
        self._suppress_reload = False
        self._serving_request: dict[str, str] = {}
        self.last_reload = ""
        self.reload_failed = False
        self._throttle = KeyedThrottle(float(self.p["log_throttle_s"]))
        self._levels: dict[str, int] = {}  # status name -> level last published (transitions are logged)
        self._type_mismatches: dict[str, list[str]] = {}
        self._mismatches_logged: set[tuple[str, str]] = set()  # (topic, wrong type) already logged as an error
        self._reset_counters()
        self.add_on_set_parameters_callback(self._validate_params)
        self.add_post_set_parameters_callback(self._apply_params)

    # ================================================================== state & counters
    def _reset_counters(self) -> None:
        n = int(self.p["diagnostics.latency_samples"])
        self._rates = {s: RateMeter() for s in SIDES}
        self._received = {s: 0 for s in SIDES}
        self._saturated = {s: 0 for s in SIDES}  # calibrated taxel readings at/above their saturation count
        self._frame_drops = {s: {r: 0 for r in FRAME_DROP_REASONS} for s in SIDES}
        self._infer_ms = SampleStats(n)
        self._latency_ms = SampleStats(n)
        self._overhead_ms = SampleStats(n)  # stamp -> publish minus inference, per window
        self._stage_ms = {k: SampleStats(n) for k in LATENCY_STAGES}
        # per glove: (stamp, callback entry) of the recent frames offered to the pipeline, for the arrival of
        # each window's last pair; a frame still undecided is among the side's last queue_size frames (plus
        # the ones the stamp gate holds back)
        recent = int(self.p["sync.queue_size"]) + int(self.p["sync.outlier_confirm_frames"])
        self._arrivals: dict[str, collections.deque[tuple[int, float]]] = {
            s: collections.deque(maxlen=recent) for s in SIDES}
        self._inferences = 0
        self._discarded = 0
        self._failures = 0
        self._last_failure = ""
        self._live = StaleTracker(float(self.p["stale.timeout_s"]), time.monotonic())
        self._faults = self._new_fault_monitor()
        self._pipe_drops_base = DropCounts(SIDES)  # drops of pipelines replaced by a parameter change
        self._pipe_drops_seen = {s: {r: 0 for r in FRAME_DROP_REASONS} for s in SIDES}
        self._last_marker = 0.0

    def _new_fault_monitor(self) -> FaultMonitor:
        return FaultMonitor(FaultLimits.from_params(self.p), float(self.p["stale.timeout_s"]), time.monotonic())

    def _log_throttled(self, key: Any, level: str, text: str) -> None:
        """Log ``text`` unless a message of ``key`` went out less than ``log_throttle_s`` ago (then counted)."""
        held = self._throttle.allow(key)
        if held is None:
            return
        if held:
            text += f" (+{held} more of these since the last such message)"
        self._log(level, text)

    def _log(self, level: str, text: str) -> None:
        # one call site per severity: rclpy refuses a call site whose severity changes between calls
        if level == "error":
            self.get_logger().error(text)
        elif level == "warning":
            self.get_logger().warning(text)
        else:
            self.get_logger().info(text)

    @property
    def model_id(self) -> str | None:
        """Id of the model serving now, None before configure."""
        pred = self._predictor
        return None if pred is None else str(pred.model_id)

    # ================================================================== model loading
    def _build_predictor(self, req: LoadRequest) -> Any:
        """Load + check + warm a Predictor (runs on the loader thread, or in configure)."""
        from biview_touch_ros.serving.inference import Predictor

        layout = self._layout or HandLayout.default()
        pred = Predictor.from_checkpoint(req.path or None, device=req.device, dtype=req.dtype, layout=layout,
                                         runtime=str(self.p["runtime"]),
                                         cache_dir=str(self.p["runtime_cache_dir"]) or None)
        self.get_logger().info(f"inference runtime: {pred.runtime_summary()}")
        window = int(self.p["window"])
        if pred.window != window:
            raise ValueError(
                f"checkpoint {req.path or '(shipped)'} has window T={pred.window} frames but the node runs "
                f"window={window}; set the 'window' parameter to {pred.window} (restart) or use a matching model"
            )
        pred.warmup(int(self.p["inference.warmup_iterations"]))
        return pred

    def _install_predictor(self, pred: Any, req: LoadRequest) -> None:
        from biview_touch_ros.serving.inference import prediction_names

        names = joint_state_names(prediction_names(pred.horizons_ms))
        with self._lock:
            self._predictor, self._names = pred, names  # the atomic swap the worker sees
            self._serving_request = {"model_path": req.path, "device": req.device, "dtype": req.dtype,
                                     "runtime": pred.requested_runtime}

    def _on_loaded(self, req: LoadRequest, pred: Any | None, error: str | None) -> None:
        """Loader-thread callback: swap in the new model, or refuse it and restore the parameters."""
        what = req.path or "the shipped model"
        if pred is not None:
            self._install_predictor(pred, req)
            self.last_reload, self.reload_failed = f"loaded {pred.model_id} ({req.device}, {req.dtype})", False
            self.get_logger().info(f"model swapped: now serving {pred.model_id} ({req.device}, {req.dtype})")
            return
        self.last_reload, self.reload_failed = f"refused {what}: {error}", True
        self.get_logger().error(f"new model {what} refused, still serving {self.model_id}: {error}")
        old = dict(self._serving_request)
        changed = [Parameter(k, value=v) for k, v in old.items() if self.p.get(k) != v]
        if changed:
            self._suppress_reload = True
            try:
                self.set_parameters(changed)
            finally:
                self._suppress_reload = False

    def _request_reload(self) -> LoadRequest | None:
        if self._loader is None:
            return None
        return self._loader.request(str(self.p["model_path"]), str(self.p["device"]), str(self.p["dtype"]))

    def _on_reload_srv(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        reason = P.check_value(self._specs["model_path"], self.p["model_path"])
        if reason:
            response.success, response.message = False, f"refused: {reason}"
            return response
        req = self._request_reload()
        if req is None:
            response.success, response.message = False, "node is not configured"
            return response
        response.success = True
        response.message = (f"loading {req.path or 'the shipped model'} (request {req.token}); the old model serves "
                            "until it is swapped in; outcome in the log and /diagnostics (last_reload)")
        return response

    # ================================================================== parameters
    def _validate_params(self, params: list[Parameter]) -> SetParametersResult:
        for prm in params:
            spec = self._specs.get(prm.name)
            if spec is None:
                continue  # rclpy's own parameters (use_sim_time, ...)
            reason = P.check_value(spec, prm.value)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
            if prm.name == "calibration_path":
                try:
                    cal = self._load_calibration(str(prm.value))
                except ConfigError as exc:
                    return SetParametersResult(successful=False, reason=str(exc))
                self._checked_calibration = (str(prm.value), cal)
        changed = {prm.name: prm.value for prm in params if prm.name in self._specs}
        if set(changed) & set(STREAM_PARAMS):  # the rules across keys, on the values as they would be
            try:
                StreamSettings.from_params({**self.p, **changed}, f"{self.get_name()} parameters")
            except ConfigError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _load_calibration(self, path: str) -> GloveCalibration | None:
        """The calibration ``path`` names for this node's input type (and layout, once configured); None: none.

        Raises:
            ConfigError: required but missing, invalid (naming the file and key path), or not fitting.
        """
        input_type = str(self.p["input_type"])
        cal = load_calibration(path, input_type=input_type, layout=self._layout)
        return cal if is_integer_input(input_type) else None

    def _apply_params(self, params: list[Parameter]) -> None:
        changed = set()
        for prm in params:
            if prm.name in self._specs:
                self.p[prm.name] = prm.value
                changed.add(prm.name)
        if "calibration_path" in changed and self._layout is not None:
            checked = self._checked_calibration
            path = str(self.p["calibration_path"])
            self._checked_calibration = None
            try:
                self._calibration = checked[1] if checked is not None and checked[0] == path else \
                    self._load_calibration(path)
                self.get_logger().info(f"calibration now {self._calibration_text()}")
            except ConfigError as exc:  # validated a moment ago; the file changed since: keep the old one
                self.get_logger().error(f"calibration {path} refused, keeping {self._calibration_text()}: {exc}")
        if changed & set(_RELOAD_KEYS) and not self._suppress_reload:
            self._request_reload()
        if changed & set(STREAM_PARAMS) and self._pipeline is not None:
            self._pipe_drops_base.merge(self._pipeline.drops)
            self._pipe_drops_seen = {s: {r: 0 for r in FRAME_DROP_REASONS} for s in SIDES}
            self._pipeline = self._make_pipeline()
            self.get_logger().info(f"pipeline rebuilt after parameter change: {sorted(changed & set(STREAM_PARAMS))}")
        if any(k.startswith("diagnostics.") or k == "stale.timeout_s" for k in changed):
            self._faults.set_limits(FaultLimits.from_params(self.p), float(self.p["stale.timeout_s"]))
        if "log_throttle_s" in changed:
            self._throttle.period_s = float(self.p["log_throttle_s"])
        if any(k.startswith("markers.") for k in changed) and self._layout is not None:
            self._markers = HandMarkers(self._layout, self._marker_style())

    # ================================================================== pipeline
    def stream_settings(self) -> StreamSettings:
        """The :class:`StreamSettings` of the current parameters (what the pipeline is built with)."""
        return StreamSettings.from_params(self.p, f"{self.get_name()} parameters")

    def _make_pipeline(self) -> StreamPipeline:
        """The pipeline of the current parameters; with ``resample`` it resamples to the serving model's rate."""
        assert self._layout is not None
        pipe = StreamPipeline.from_settings(self.stream_settings(), self._layout.num_taxels,
                                            model_rate_hz=self.model_rate_hz())
        pipe.on_reset = lambda reason, p=pipe: self._on_pipeline_reset(p, reason)
        return pipe

    def _on_pipeline_reset(self, pipe: StreamPipeline, reason: str) -> None:
        """Every reset of the pipeline, logged once with its reason (executor thread)."""
        self.get_logger().warning(f"pipeline reset #{pipe.resets}: {reason}; the windows restart empty "
                                  f"(generation {pipe.generation})")

    def _marker_style(self) -> MarkerStyle:
        return MarkerStyle(
            frame_id=str(self.p["markers.frame_id"]),
            hand_spacing_m=float(self.p["markers.hand_spacing_m"]),
            intensity_full_scale=float(self.p["markers.intensity_full_scale"]),
            point_size_m=float(self.p["markers.point_size_m"]),
            region_size_m=float(self.p["markers.region_size_m"]),
            text_height_m=float(self.p["markers.text_height_m"]),
        )

    # ================================================================== lifecycle
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            path = self.p["layout_path"]
            self._layout = HandLayout.from_file(path) if path else HandLayout.default()
            self._calibration = self._load_calibration(str(self.p["calibration_path"]))
            if self.p["calibration_path"] and self._calibration is None:
                self.get_logger().warning(f"calibration_path {self.p['calibration_path']} is valid but unused: "
                                          f"input_type {self.p['input_type']} is not raw integer counts")
            set_torch_threads_once(int(self.p["torch_threads"]))
            req = LoadRequest(str(self.p["model_path"]), str(self.p["device"]), str(self.p["dtype"]), token=0)
            pred = self._build_predictor(req)
        except Exception as exc:  # noqa: BLE001 - every failure becomes a clear configure error
            self.get_logger().error(f"configure failed: {type(exc).__name__}: {exc}")
            self._layout = self._calibration = None
            return TransitionCallbackReturn.FAILURE
        self._install_predictor(pred, req)
        self.last_reload, self.reload_failed = f"loaded {pred.model_id} at configure", False
        self._pipeline = self._make_pipeline()
        self._markers = HandMarkers(self._layout, self._marker_style())
        self._reset_counters()
        depth = int(self.p["qos.depth"])
        self._pred_pub = self.create_lifecycle_publisher(JointState, "~/prediction", depth)
        self._marker_pub = self.create_lifecycle_publisher(MarkerArray, "~/markers", depth)
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", depth)
        self._reload_srv = self.create_service(Trigger, "~/reload", self._on_reload_srv)
        self._worker = InferenceWorker(self._infer, self._on_infer_error)
        self._loader = ModelLoader(self._build_predictor, self._on_loaded)
        self._diag_timer = self.create_timer(float(self.p["diagnostics.period_s"]), self._publish_diagnostics,
                                             clock=self._steady)
        self.get_logger().info(
            f"configured: {pred.model_id} (window {pred.window}, {self._layout.num_taxels} taxels, "
            f"{self.p['device']}, {self.p['dtype']}), stride {self.p['stride']}"
            + (f"; calibration {self._calibration_text()}" if self._calibration is not None else "")
        )
        return TransitionCallbackReturn.SUCCESS

    def _calibration_text(self) -> str:
        cal = self._calibration
        if cal is None:
            return "none"
        return (f"{cal.source} ({cal.name or 'unnamed'}, {cal.model}, {cal.wiring_width} wiring values -> "
                f"{cal.num_taxels} taxels, {len(cal.dead)} dead)")

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        qos = P.make_qos(str(self.p["qos.profile"]), int(self.p["qos.depth"]))
        msg_type = INPUT_MSG_CLASSES[str(self.p["input_type"])]
        self._subs = [
            self.create_subscription(msg_type, f"{side}/taxels", lambda m, s=side: self._on_frame(s, m), qos)
            for side in SIDES
        ]
        self._io_timers = [self.create_timer(float(self.p["stale.check_period_s"]), self._check_stale,
                                             clock=self._steady)]
        self._live = StaleTracker(float(self.p["stale.timeout_s"]), time.monotonic())
        self._faults = self._new_fault_monitor()
        topics = ", ".join(s.topic_name for s in self._subs)
        self.get_logger().info(f"active: subscribed to {topics} ({self.p['input_type']}, {self.p['qos.profile']})")
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._drop_io()
        self._faults = self._new_fault_monitor()  # no inputs now: nothing can stall
        self._type_mismatches = {}
        self._mismatches_logged = set()
        if self._pipeline is not None:
            self._pipeline.reset("deactivated")
        self.get_logger().info("inactive: unsubscribed")
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release()
        self.get_logger().info("cleaned up: model and publishers released")
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def _drop_io(self) -> None:
        for sub in self._subs:
            self.destroy_subscription(sub)
        for tmr in self._io_timers:
            self.destroy_timer(tmr)
        self._subs, self._io_timers = [], []

    def destroy_node(self) -> None:
        """Release the model, worker threads and publishers, then destroy the node."""
        self._release()
        super().destroy_node()

    def _release(self) -> None:
        self._drop_io()
        for th in (self._worker, self._loader):
            if th is not None:
                th.stop()
        self._worker = self._loader = None
        for pub in (self._pred_pub, self._marker_pub):
            if pub is not None:
                self.destroy_lifecycle_publisher(pub)
        if self._diag_pub is not None:
            self.destroy_publisher(self._diag_pub)
        if self._diag_timer is not None:
            self.destroy_timer(self._diag_timer)
            self._diag_timer = None
        if self._reload_srv is not None:
            self.destroy_service(self._reload_srv)
        self._pred_pub = self._marker_pub = self._diag_pub = self._reload_srv = None
        with self._lock:
            self._predictor, self._names = None, []
        self._pipeline = None
        self._layout = None

    # ================================================================== input path (executor thread)
    def _on_frame(self, side: str,
                  msg: Image | Float32MultiArray | UInt8MultiArray | UInt16MultiArray | Int16MultiArray) -> None:
        now = time.monotonic()  # callback entry: the frame's arrival (latency stages)
        pipeline, layout = self._pipeline, self._layout
        if pipeline is None or layout is None:
            return
        model_hz = self.model_rate_hz() if pipeline.resample_hz is not None else None
        if model_hz is not None and model_hz != pipeline.resample_hz:  # a hot-swapped model of another rate
            self._pipe_drops_base.merge(pipeline.drops)
            self._pipe_drops_seen = {s: {r: 0 for r in FRAME_DROP_REASONS} for s in SIDES}
            pipeline = self._pipeline = self._make_pipeline()
            self.get_logger().info(f"pipeline rebuilt: resampling to the new model's {pipeline.resample_hz:g} Hz")
        self._received[side] += 1
        other = "right" if side == "left" else "left"
        held = bool(self._live.stale[other] and self.p["stale.policy"] == "flag")
        self._faults.received(side, now, held)
        topic = f"{side}/taxels"
        try:
            if isinstance(msg, Image):
                frame = image_to_frame(msg, layout.num_taxels, topic)
                stamp = image_stamp_ns(msg, topic)
            elif isinstance(msg, Float32MultiArray):
                frame = multiarray_to_frame(msg, layout.num_taxels, topic)
                stamp = self.get_clock().now().nanoseconds
            else:
                cal = self._calibration
                if cal is None:
                    raise FrameError("undecodable", f"{topic}: raw counts but no calibration (calibration_path)")
                raw = int_multiarray_to_raw(msg, cal.wiring_width, topic)
                frame, saturated = cal.apply_counted(raw)  # finite by construction (checked at load)
                self._saturated[side] += int(saturated)
                stamp = self.get_clock().now().nanoseconds
        except FrameError as exc:
            self._frame_drops[side][exc.reason] += 1
            self._log_drop(side, exc.reason, str(exc), self._frame_drops[side][exc.reason])
            return
        except Exception as exc:  # noqa: BLE001 - no message may stop the node
            self._frame_drops[side]["undecodable"] += 1
            self._log_drop(side, "undecodable", f"{topic}: {type(exc).__name__}: {exc}",
                           self._frame_drops[side]["undecodable"])
            return
        if self._live.arrived(side, now):
            self.get_logger().info(f"{side} glove live again")
            pipeline.restart_windows(f"{side} glove recovered")
        self._arrivals[side].append((stamp, now))
        pairs_before = pipeline.pairs_pushed
        drops_before = pipeline.drops.get(side)
        try:
            jobs = pipeline.add_held(side, stamp, frame) if held else pipeline.add(side, stamp, frame)
        except Exception as exc:  # noqa: BLE001 - no message may stop the node; counted and logged instead
            self._frame_drops[side]["undecodable"] += 1
            self._log_drop(side, "undecodable", f"{topic}: the stream pipeline refused the frame stamped {stamp} ns: "
                           f"{type(exc).__name__}: {exc}", self._frame_drops[side]["undecodable"])
            return
        if pipeline.drops.get(side) != drops_before:
            self._log_pipeline_drops(pipeline, side, stamp)
        else:
            self._rates[side].tick(now)
        if not jobs:
            if pipeline.pairs_pushed != pairs_before:
                self._faults.paired(now, pipeline.pairs_pushed - pairs_before)
            return
        released = time.monotonic()
        worker = self._worker
        if worker is not None:
            for job in jobs:
                timed = TimedJob(job, self._pair_arrival(job, now), now, released)
                timed.queued = time.monotonic()
                worker.submit(timed)
        if pipeline.pairs_pushed != pairs_before:
            self._faults.paired(now, pipeline.pairs_pushed - pairs_before)

    def _pair_arrival(self, job: WindowJob, now: float) -> float:
        """Callback entry (monotonic s) of the later-arriving frame of ``job``'s last pair; ``now`` if unknown.

        A synchronizer stamp's frame is the side's first offered frame stamped at or after it: the frame
        itself, or (resampling) the input frame that completed that grid stamp. A held side (``flag``
        policy) has none and does not count.
        """
        latest = None
        for side, stamp in (("left", int(job.left_stamps[-1])), ("right", int(job.right_stamps[-1]))):
            found = None
            for st, t in reversed(self._arrivals[side]):
                if st < stamp:
                    break
                found = t
            if found is not None and (latest is None or found > latest):
                latest = found
        return now if latest is None else min(latest, now)

    def _log_drop(self, side: str, reason: str, text: str, so_far: int) -> None:
        self._log_throttled(("drop", side, reason), "warning",
                            f"dropped a {side} frame ({reason}): {text} [{so_far} {reason} so far]")

    def _log_pipeline_drops(self, pipeline: StreamPipeline, side: str, stamp: int) -> None:
        seen = self._pipe_drops_seen[side]
        for reason in FRAME_DROP_REASONS:
            n = pipeline.drops.get(side, reason)
            if n != seen[reason]:
                seen[reason] = n
                what = ("its stamp equals the previous one" if reason == "duplicate"
                        else "its stamp cannot be a sample time (0, or far from the glove's other stamps)")
                total = n + self._pipe_drops_base.get(side, reason)
                self._log_drop(side, reason, f"{side}/taxels: frame stamped {stamp} ns: {what}", total)

    def _frame_drop_counts(self) -> dict[str, dict[str, int]]:
        """Per glove and reason: frames dropped by decoding plus by the stream pipeline (every pipeline so far)."""
        pipe = self._pipeline
        out = {}
        for s in SIDES:
            out[s] = {r: self._frame_drops[s][r] + self._pipe_drops_base.get(s, r)
                      + (pipe.drops.get(s, r) if pipe is not None else 0) for r in FRAME_DROP_REASONS}
        return out

    def _check_stale(self) -> None:
        """Steady timer (``stale.check_period_s``): staleness transitions, and a sample for the fault windows."""
        now = time.monotonic()
        self._live.timeout_s = float(self.p["stale.timeout_s"])
        policy = self.p["stale.policy"]
        for side, silent in self._live.check(now):
            action = "outputs stop" if policy == "stop" else "outputs continue flagged"
            self.get_logger().warning(
                f"{side} glove stale: no frame for {silent:.2f} s > {self._live.timeout_s:g} s ({action})")
            if self._pipeline is not None and policy == "stop":
                self._pipeline.restart_windows(f"{side} glove stale")
        pipeline = self._pipeline
        sync = pipeline.sync.stats.as_dict() if pipeline is not None else {}
        self._faults.sample(now, self._received, self._frame_drop_counts(), sync)

    # ================================================================== worker thread
    def _infer(self, timed: TimedJob) -> None:
        started = time.monotonic()
        job = timed.job
        with self._lock:
            pred, names = self._predictor, self._names
        pipeline = self._pipeline
        if pred is None or pipeline is None:
            return
        if job.generation != pipeline.generation:
            self._discarded += 1
            return
        if self.p["stale.policy"] == "stop" and self._live.any_stale:
            self._discarded += 1
            return
        t0 = time.monotonic()
        out = pred.predict(job.left, job.right)
        t1 = time.monotonic()
        self._infer_ms.add((t1 - t0) * 1e3)
        if job.generation != pipeline.generation:  # reset while inferring: the result is from old data
            self._discarded += 1
            return
        stale = (job.stale[0] or self._live.stale["left"], job.stale[1] or self._live.stale["right"])
        msg = prediction_to_joint_state(names, out.values(), job.stamp_ns, stale=stale)
        built = time.monotonic()
        pub = self._pred_pub
        if pub is None or not self.context.ok():  # shutting down
            return
        pub.publish(msg)
        done = time.monotonic()
        latency_ms = (self.get_clock().now().nanoseconds - job.stamp_ns) / 1e6
        self._inferences += 1
        self._faults.published(done)
        self._record_latency(timed, latency_ms, (started, t0, t1, built, done))
        self._maybe_publish_markers(job, out)

    def _record_latency(self, timed: TimedJob, latency_ms: float, times: tuple[float, ...]) -> None:
        """One published window's stamp -> publish latency (ms) and its stages (:data:`LATENCY_STAGES`).

        ``times``: the worker's monotonic times (s): started, inference start, inference end, message built,
        publish returned.
        """
        path = (timed.arrival, timed.callback, timed.release, timed.queued, *times)
        stages = {name: (b - a) * 1e3 for name, a, b in zip(LATENCY_STAGES[1:], path[:-1], path[1:], strict=True)}
        stages["transport"] = latency_ms - (path[-1] - timed.arrival) * 1e3  # the ROS clock's part: before arrival
        self._latency_ms.add(latency_ms)
        self._overhead_ms.add(latency_ms - stages["inference"])
        for name, ms in stages.items():
            self._stage_ms[name].add(ms)

    def _maybe_publish_markers(self, job: WindowJob, out: Any) -> None:
        markers, pub = self._markers, self._marker_pub
        if not self.p["markers.enabled"] or markers is None or pub is None:
            return
        now = time.monotonic()
        if now - self._last_marker < 1.0 / float(self.p["markers.max_rate_hz"]):
            return
        self._last_marker = now
        summaries = {
            hand: HandSummary(h.phase, float(np.max(h.phase_probs)), float(h.contact_prob))
            for hand, h in (("left", out.left), ("right", out.right))
        }
        pub.publish(markers.build(job.stamp_ns, {"left": job.left[-1], "right": job.right[-1]}, summaries))

    def _on_infer_error(self, job: Any, exc: BaseException, tb: str) -> None:
        if not self.context.ok():  # publishing raced the shutdown: not an inference failure
            return
        self._failures += 1
        self._last_failure = f"{type(exc).__name__}: {exc}"
        self._log_throttled(("inference_failure", type(exc).__name__), "error",
                            f"inference failed on the window ending {getattr(job, 'stamp_ns', '?')} ns: "
                            f"{self._last_failure} [{self._failures} failures so far]")

    # ================================================================== diagnostics
    def model_rate_hz(self) -> float | None:
        """The serving model's frame rate (Hz): the rate its checkpoint was trained at (``Predictor.frame_rate_hz``)."""
        pred = self._predictor
        return None if pred is None else float(pred.frame_rate_hz)

    def health(self) -> NodeHealth:
        """A snapshot of the node's counters (what /diagnostics reports)."""
        now = time.monotonic()
        pipeline = self._pipeline
        worker = self._worker
        model_hz = self.model_rate_hz()
        pair_hz = pipeline.pair_rate_hz() if pipeline is not None else None
        tolerance = float(self.p["frame_rate_tolerance"])
        rate_problem = rate_mismatch(pair_hz, model_hz, tolerance) if model_hz is not None else None
        window_pairs = int(self.p["window"]) + int(self.p["stride"])
        fill_hz = (pipeline.resample_hz if pipeline is not None else None) or float(self.p["frame_rate_hz"])
        pair_stall, inference_stall = self._faults.stalls(now, window_pairs / fill_hz, window_pairs)
        return NodeHealth(
            node_name=self.get_name(),
            stamp_ns=self.get_clock().now().nanoseconds,
            nominal_rate_hz=float(self.p["frame_rate_hz"]),
            min_rate_fraction=float(self.p["diagnostics.min_rate_fraction"]),
            rates_hz={s: self._rates[s].rate(now) for s in SIDES},
            received=dict(self._received),
            frame_drops=self._frame_drop_counts(),
            sync=pipeline.sync.stats.as_dict() if pipeline is not None else {},
            buffer_fill=pipeline.fill if pipeline is not None else {s: 0 for s in SIDES},
            window=int(self.p["window"]),
            stride=int(self.p["stride"]),
            model_id=self.model_id,
            inferences=self._inferences,
            slot_dropped=worker.slot.dropped if worker is not None else 0,
            discarded_after_reset=self._discarded,
            inference_failures=self._failures,
            inference_ms=self._infer_ms.percentiles(50, 99),  # type: ignore[arg-type]
            latency_ms=self._latency_ms.percentiles(50, 99),  # type: ignore[arg-type]
            overhead_ms=self._overhead_ms.percentiles(50, 99),  # type: ignore[arg-type]
            stage_ms={k: v.percentiles(50, 99) for k, v in self._stage_ms.items()},  # type: ignore[misc]
            spacing_window=dict(self._faults.spacing_window),
            stale=dict(self._live.stale),
            waiting=self._live.waiting(now),
            since_last_frame_s=self._live.since_last(now),
            stale_policy=str(self.p["stale.policy"]),
            pipeline_resets=pipeline.resets if pipeline is not None else 0,
            last_reset_reason=pipeline.last_reset_reason if pipeline is not None else "",
            last_reload=self.last_reload,
            reload_failed=self.reload_failed,
            extra={"windows_emitted": str(pipeline.emitted if pipeline is not None else 0),
                   "lifecycle_active": str(bool(self._subs)),
                   **({"calibration": self._calibration_text(),
                       **{f"{s}.saturated_readings": str(self._saturated[s]) for s in SIDES}}
                      if self._calibration is not None else {})},
            limits=self._faults.limits,
            frame_window=dict(self._faults.frame_window),
            sync_window=dict(self._faults.sync_window),
            pair_stall=pair_stall,
            inference_stall=inference_stall,
            pair_rate_hz=pair_hz,
            model_rate_hz=model_hz,
            rate_tolerance=tolerance,
            rate_problem=rate_problem,
            pair_dt=pipeline.pair_dt.summary() if pipeline is not None else {},
            type_mismatches={k: list(v) for k, v in self._type_mismatches.items()},
            last_failure=self._last_failure,
        )

    def _check_input_types(self) -> None:
        """Publishers of another message type on the input topics: named (type and node) in diagnostics, and
        logged once per (topic, wrong type) while the node is active -- not again when the graph query
        briefly misses the publisher or first reports its node name as unknown (DDS discovery under load)."""
        expected = INPUT_MSG_TYPES[str(self.p["input_type"])]
        found: dict[str, list[str]] = {}
        for sub in self._subs:
            topic = sub.topic_name
            try:
                by_type = type_mismatches_by_type(expected, self.get_publishers_info_by_topic(topic))
            except Exception as exc:  # noqa: BLE001 - a graph query failing must not stop diagnostics
                self._log_throttled(("graph", topic), "warning", f"could not list the publishers of {topic}: {exc}")
                if topic in self._type_mismatches:
                    found[topic] = self._type_mismatches[topic]  # unknown now: keep what was known
                continue
            if by_type:
                found[topic] = [line for lines in by_type.values() for line in lines]
            for kind, lines in by_type.items():
                if (topic, kind) not in self._mismatches_logged:
                    self._mismatches_logged.add((topic, kind))
                    self.get_logger().error(
                        f"type mismatch on {topic}: a publisher sends {lines[0]}; its messages never reach this node "
                        f"(input_type {self.p['input_type']}): publish {expected} there or set input_type")
        self._type_mismatches = found

    def _log_transitions(self, arr: DiagnosticArray) -> None:
        """Log each status whose level changed since the last publish (once per change)."""
        for st in arr.status:
            level, prev = level_int(st.level), self._levels.get(st.name, 0)
            self._levels[st.name] = level
            if level == prev:
                continue
            name = LEVEL_NAMES.get(level, str(level))
            if level == 0:
                self._log("info", f"{st.name}: back to OK ({st.message})")
            else:
                self._log("error" if level >= 2 else "warning", f"{st.name}: {name}: {st.message}")

    def _publish_diagnostics(self) -> None:
        pub = self._diag_pub
        if pub is None:
            return
        if self._subs:
            self._check_input_types()
        health = self.health()
        if health.rate_problem:
            self._log_throttled("rate_mismatch", "warning", f"input rate: {health.rate_problem}")
        arr = build_diagnostics(health)
        pub.publish(arr)
        self._log_transitions(arr)

    # ================================================================== start-up
    def autostart(self) -> bool:
        """Configure + activate (what a lifecycle manager would do); False if a transition failed."""
        if self.trigger_configure() != TransitionCallbackReturn.SUCCESS:
            return False
        return self.trigger_activate() == TransitionCallbackReturn.SUCCESS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``biview-touch node``: only ROS arguments (``--ros-args ...``)."""
    add_ros_args(parser)


def _start_and_spin(node: InferenceNode) -> int:
    if node.p["autostart"] and not node.autostart():
        print("inference_node: start-up failed (configure/activate); see the error above", file=sys.stderr)
        return 1
    return spin(node)


def main(argv: argparse.Namespace | list[str] | None = None) -> int:
    """Console script ``inference_node``: ROS arguments after ``--ros-args``; returns the exit code."""
    return run_node("inference_node", argv, InferenceNode, _start_and_spin, refuse=(ConfigError,),
                    refuse_prefix="invalid parameter: ")


if __name__ == "__main__":
    sys.exit(main())
