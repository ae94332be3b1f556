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
next one). Every pipeline reset is logged once with its reason. No bad message stops the node. A
message of more than ``oversize_factor`` x a frame's values is dropped as ``oversized`` before any
conversion, and ``oversize_release_s`` after a glove's last one its subscription is recreated (DDS
keeps history buffers at the largest size they held) and the freed heap returned to the OS. A
prediction with a NaN / inf value is never published: counted, and ``/diagnostics`` ``inference``
ERROR until ``diagnostics.output_error_hold_s`` after the last one.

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
node walks itself to active; a failed configure then exits non-zero with the reason. Every
``~/change_state`` request is answered: one not available in the current state gets ``success:
false`` and a log line (:mod:`~biview_touch_ros.ros.lifecycle_guard`; rclpy 7.1.6 would die on it).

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

import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.clock import Clock, ClockType
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Float32MultiArray, Int16MultiArray, UInt8MultiArray, UInt16MultiArray
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.ros import params as P
from biview_touch_ros.ros.diagnostics import NodeHealth, build_diagnostics
from biview_touch_ros.ros.frame_intake import FrameIntake, trim_heap
from biview_touch_ros.ros.input_watch import InputTypeWatch
from biview_touch_ros.ros.lifecycle_guard import guard_change_state
from biview_touch_ros.ros.markers import HandMarkers
from biview_touch_ros.ros.messages import INPUT_MSG_CLASSES
from biview_touch_ros.ros.model_slot import ModelSlot, set_torch_threads_once
from biview_touch_ros.ros.node_log import NodeLog
from biview_touch_ros.ros.node_settings import ParamValues
from biview_touch_ros.ros.param_changes import ParamChanges, calibration_text
from biview_touch_ros.ros.prediction_out import PredictionPublisher
from biview_touch_ros.ros.telemetry import NodeTelemetry, node_health
from biview_touch_ros.ros.worker import InferenceWorker, LoadRequest
from biview_touch_ros.stream.glove_input import GloveCalibration
from biview_touch_ros.stream.pipeline import StreamPipeline
from biview_touch_ros.stream.settings import StreamSettings
from biview_touch_ros.stream.sync import SIDES

__all__ = ["InferenceNode"]


class InferenceNode(LifecycleNode):
    """The managed inference node; see the module docstring.

    Its parts: :class:`~biview_touch_ros.ros.node_settings.ParamValues` ``p`` (the parameters, typed as
    ``p.settings``), :class:`~biview_touch_ros.ros.telemetry.NodeTelemetry` (counters),
    :class:`~biview_touch_ros.ros.model_slot.ModelSlot` (the serving model),
    :class:`~biview_touch_ros.ros.frame_intake.FrameIntake` (input callback),
    :class:`~biview_touch_ros.ros.prediction_out.PredictionPublisher` (worker thread),
    :class:`~biview_touch_ros.ros.param_changes.ParamChanges` (runtime parameter changes),
    :class:`~biview_touch_ros.ros.input_watch.InputTypeWatch` and :class:`~biview_touch_ros.ros.node_log.NodeLog`.

    Raises:
        ConfigError: at construction, for an invalid parameter value (with the reason).
    """

    def __init__(self, node_name: str = P.INFERENCE_NODE, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        guard_change_state(self)  # an invalid ~/change_state request is answered success: false (rclpy #1209)
        self.param_specs = P.spec_table(P.INFERENCE_SPECS)
        values = P.declare_params(self, P.INFERENCE_SPECS, P.load_defaults(P.INFERENCE_NODE))
        self.p = ParamValues(values, f"{self.get_name()} parameters")
        cfg = self.p.settings  # the rules across parameters (sync.jitter_ms below the frame period): ConfigError
        self._layout: HandLayout | None = None
        self._calibration: GloveCalibration | None = None  # raw integer input only
        self._pipeline: StreamPipeline | None = None
        self._markers: HandMarkers | None = None
        self._worker: InferenceWorker | None = None
        self._subs: list[Any] = []
        self._io_timers: list[Any] = []
        self._diag_timer: Any = None
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)  # timers that must run without /clock too
        self._pred_pub = self._marker_pub = self._diag_pub = None
        self._reload_srv = None
        self._log = NodeLog(self, cfg.log_throttle_s)
        self._tm = NodeTelemetry(cfg, time.monotonic())
        self._model = ModelSlot(self)
        self._params = ParamChanges(self)
        self._intake = FrameIntake(self)
        self._output = PredictionPublisher(self)
        self._input_types = InputTypeWatch(self)
        self.add_on_set_parameters_callback(self._params.validate)
        self.add_post_set_parameters_callback(self._params.apply)

    # ================================================================== parts
    def param_spec(self, name: str) -> P.ParamSpec:
        """The declaration of parameter ``name``."""
        return self.param_specs[name]

    @property
    def model_id(self) -> str | None:
        """Id of the model serving now, None before configure."""
        return self._model.model_id

    @property
    def last_reload(self) -> str:
        """What the last model (re)load did."""
        return self._model.last_reload

    @property
    def reload_failed(self) -> bool:
        """Whether the last model reload was refused."""
        return self._model.reload_failed

    def model_rate_hz(self) -> float | None:
        """The serving model's frame rate (Hz): the rate its checkpoint was trained at (``Predictor.frame_rate_hz``)."""
        pred = self._model.predictor
        return None if pred is None else float(pred.frame_rate_hz)

    def _build_predictor(self, req: LoadRequest) -> Any:
        """Load + check + warm a Predictor (:meth:`ModelSlot.build`)."""
        return self._model.build(req)

    @property
    def _type_mismatches(self) -> dict[str, list[str]]:
        return self._input_types.mismatches

    def _check_input_types(self) -> None:
        self._input_types.check()

    def _on_frame(self, side: str,
                  msg: Image | Float32MultiArray | UInt8MultiArray | UInt16MultiArray | Int16MultiArray) -> None:
        self._intake.on_frame(side, msg)

    # ================================================================== pipeline
    def stream_settings(self) -> StreamSettings:
        """The :class:`StreamSettings` of the current parameters (what the pipeline is built with)."""
        return self.p.settings.stream

    def rebuild_pipeline(self) -> StreamPipeline:
        """A new pipeline of the current parameters (and the serving model's rate, when resampling) replaces the
        current one, whose drops keep counting; returns it."""
        assert self._layout is not None
        if self._pipeline is not None:
            self._tm.retire(self._pipeline)
        pipe = StreamPipeline.from_settings(self.stream_settings(), self._layout.num_taxels,
                                            model_rate_hz=self.model_rate_hz())
        pipe.on_reset = lambda reason, p=pipe: self._on_pipeline_reset(p, reason)
        self._pipeline = pipe
        return pipe

    def _on_pipeline_reset(self, pipe: StreamPipeline, reason: str) -> None:
        """Every reset of the pipeline, logged once with its reason (executor thread)."""
        self.get_logger().warning(f"pipeline reset #{pipe.resets}: {reason}; the windows restart empty "
                                  f"(generation {pipe.generation})")

    def _check_stale(self) -> None:
        """Steady timer (``stale.check_period_s``): staleness transitions, and a sample for the fault windows."""
        now = time.monotonic()
        stale, live = self.p.settings.stale, self._tm.live
        live.timeout_s = stale.timeout_s
        for side, silent in live.check(now):
            action = "outputs stop" if stale.policy == "stop" else "outputs continue flagged"
            self.get_logger().warning(
                f"{side} glove stale: no frame for {silent:.2f} s > {live.timeout_s:g} s ({action})")
            if self._pipeline is not None and stale.policy == "stop":
                self._pipeline.restart_windows(f"{side} glove stale")
        pipeline = self._pipeline
        sync = pipeline.sync.stats.as_dict() if pipeline is not None else {}
        self._tm.faults.sample(now, self._tm.received, self._tm.frame_drop_counts(pipeline), sync)
        self._release_oversized(now)

    # ================================================================== diagnostics
    def health(self) -> NodeHealth:
        """A snapshot of the node's counters (what /diagnostics reports)."""
        worker = self._worker
        extra = {"windows_emitted": str(self._pipeline.emitted if self._pipeline is not None else 0),
                 "lifecycle_active": str(bool(self._subs))}
        if self._calibration is not None:
            extra["calibration"] = calibration_text(self._calibration)
            extra.update({f"{s}.saturated_readings": str(self._tm.saturated[s]) for s in SIDES})
        model = dict(model_id=self.model_id, model_rate_hz=self.model_rate_hz(), last_reload=self.last_reload,
                     reload_failed=self.reload_failed)
        node = dict(node_name=self.get_name(), stamp_ns=self.get_clock().now().nanoseconds,
                    slot_dropped=worker.slot.dropped if worker is not None else 0,
                    type_mismatches={k: list(v) for k, v in self._type_mismatches.items()}, extra=extra)
        return node_health(self._tm, self._pipeline, self.p.settings, time.monotonic(), model, node)

    def _publish_diagnostics(self) -> None:
        pub = self._diag_pub
        if pub is None:
            return
        if self._subs:
            self._check_input_types()
        health = self.health()
        if health.rate_problem:
            self._log.throttled("rate_mismatch", "warning", f"input rate: {health.rate_problem}")
        arr = build_diagnostics(health)
        pub.publish(arr)
        self._log.transitions(arr)

    # ================================================================== lifecycle
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        cfg = self.p.settings
        try:
            self._load_configured()
            req = cfg.load_request(token=0)
            pred = self._model.build(req)
        except Exception as exc:  # noqa: BLE001 - every failure becomes a clear configure error
            self.get_logger().error(f"configure failed: {type(exc).__name__}: {exc}")
            self._layout = self._calibration = None
            return TransitionCallbackReturn.FAILURE
        self._model.install(pred, req)
        self._model.last_reload, self._model.reload_failed = f"loaded {pred.model_id} at configure", False
        self._pipeline = None
        self.rebuild_pipeline()
        self._markers = HandMarkers(self._layout, cfg.markers.style)
        self._tm = NodeTelemetry(cfg, time.monotonic())
        self._create_interfaces(cfg.qos.depth, cfg.diagnostics.period_s)
        assert self._layout is not None
        self.get_logger().info(
            f"configured: {pred.model_id} (window {pred.window}, {self._layout.num_taxels} taxels, "
            f"{cfg.device}, {cfg.dtype}), stride {cfg.stride}"
            + (f"; calibration {calibration_text(self._calibration)}" if self._calibration is not None else "")
        )
        return TransitionCallbackReturn.SUCCESS

    def _load_configured(self) -> None:
        """Configure's layout and calibration; the torch thread count (once per process)."""
        cfg = self.p.settings
        self._layout = HandLayout.from_file(cfg.layout_path) if cfg.layout_path else HandLayout.default()
        self._calibration = self._params.load_calibration(cfg.calibration_path)
        if cfg.calibration_path and self._calibration is None:
            self.get_logger().warning(f"calibration_path {cfg.calibration_path} is valid but unused: "
                                      f"input_type {cfg.input_type} is not raw integer counts")
        set_torch_threads_once(cfg.torch_threads)

    def _create_interfaces(self, depth: int, diag_period_s: float) -> None:
        """Publishers, the reload service, the worker and loader threads, the diagnostics timer (configure)."""
        self._pred_pub = self.create_lifecycle_publisher(JointState, "~/prediction", depth)
        self._marker_pub = self.create_lifecycle_publisher(MarkerArray, "~/markers", depth)
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", depth)
        self._reload_srv = self.create_service(Trigger, "~/reload", self._model.on_reload_srv)
        self._worker = InferenceWorker(self._output.infer, self._output.on_error)
        self._model.start_loader()
        self._diag_timer = self.create_timer(diag_period_s, self._publish_diagnostics, clock=self._steady)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        cfg = self.p.settings
        self._subs = [self._subscribe(side) for side in SIDES]
        self._io_timers = [self.create_timer(cfg.stale.check_period_s, self._check_stale, clock=self._steady)]
        self._tm.restart_watch(cfg, time.monotonic())
        topics = ", ".join(s.topic_name for s in self._subs)
        self.get_logger().info(f"active: subscribed to {topics} ({cfg.input_type}, {cfg.qos.profile})")
        return super().on_activate(state)

    def _subscribe(self, side: str) -> Any:
        """The subscription of ``side``'s glove topic (``input_type``, ``qos.*``)."""
        cfg = self.p.settings
        return self.create_subscription(INPUT_MSG_CLASSES[cfg.input_type], f"{side}/taxels",
                                        lambda m, s=side: self._on_frame(s, m), P.make_qos(cfg.qos.profile,
                                                                                          cfg.qos.depth))

    def _release_oversized(self, now: float) -> None:
        """Recreate the subscription of a glove whose last oversized message is ``oversize_release_s`` old.

        DDS keeps each history slot's buffer at the size of the largest message it held until the reader is
        deleted: a burst of huge messages would pin ``qos.depth`` x their size for good; the freed heap is then
        handed back to the OS (:func:`~biview_touch_ros.ros.frame_intake.trim_heap`).
        """
        for side in self._tm.release_due(now, self.p.settings.oversize_release_s):
            i = SIDES.index(side)
            if i >= len(self._subs):
                continue
            self.destroy_subscription(self._subs[i])
            self._subs[i] = self._subscribe(side)
            trimmed = trim_heap()
            self.get_logger().warning(f"{side}/taxels re-subscribed to release the DDS buffers its oversized "
                                      f"messages grew ({self._tm.frame_drops[side]['oversized']} oversized so far"
                                      f"{'; freed heap returned to the OS' if trimmed else ''})")

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._drop_io()
        self._tm.faults = self._tm.new_fault_monitor(self.p.settings, time.monotonic())  # no inputs: no stalls
        self._input_types.clear()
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
        if self._worker is not None:
            self._worker.stop()
        self._worker = None
        self._model.stop()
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
        self._model.clear()
        self._pipeline = None
        self._layout = None

    # ================================================================== start-up
    def autostart(self) -> bool:
        """Configure + activate (what a lifecycle manager would do); False if a transition failed."""
        if self.trigger_configure() != TransitionCallbackReturn.SUCCESS:
            return False
        return self.trigger_activate() == TransitionCallbackReturn.SUCCESS
