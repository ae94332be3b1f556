"""``inference_node``: online bimanual BiView-Touch inference next to the glove drivers (a lifecycle node).

Run: ``inference_node --ros-args --params-file config/node.yaml -r left/taxels:=/my/left/topic``
(or ``biview-touch node --ros-args ...``). Parameters: ``config/node.yaml`` (each one's meaning and
constraints: :mod:`biview_touch_ros.stream_settings`, as ROS descriptors: :mod:`biview_touch_ros.ros.params`).

Interface (all names relative, remappable):

* subscribes ``left/taxels``, ``right/taxels``: ``sensor_msgs/Image`` 32FC1 1 x C stamped with the
  sample time, or (``input_type: float32_multiarray``) ``std_msgs/Float32MultiArray`` stamped on
  arrival with the node clock; sensor-data QoS by default (``qos.profile``);
* publishes ``~/prediction`` (``sensor_msgs/JointState`` as named values, ``header.stamp`` = stamp of
  the window's last frame, names = :func:`~biview_touch_ros.inference.prediction_names` then
  ``status/left_stale``, ``status/right_stale``), ``~/markers`` (``visualization_msgs/MarkerArray``)
  and ``/diagnostics`` (``diagnostic_msgs/DiagnosticArray``);
* service ``~/reload`` (``std_srvs/Trigger``): reload ``model_path`` (e.g. after the file changed).

Data path: subscription callback (executor thread) -> decode + validate -> shared
:class:`~biview_touch_ros.stream.StreamPipeline` (TimeSynchronizer + two RollingWindows, configured by
the :class:`~biview_touch_ros.stream_settings.StreamSettings` of the current parameters) -> every
``stride`` pairs a window job goes into a latest-only slot -> one worker thread runs the Predictor
and publishes. A burst replaces pending work instead of queueing it. Bad frames (encoding, width,
NaN/inf) are dropped, counted per reason and logged throttled.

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
import sys
import threading
import time
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Float32MultiArray
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from biview_touch_ros.frame_faults import FRAME_DROP_REASONS, FrameError
from biview_touch_ros.layout import HandLayout
from biview_touch_ros.ros import params as P
from biview_touch_ros.ros.cli import add_ros_args, run_node, spin
from biview_touch_ros.ros.diagnostics import NodeHealth, RateMeter, SampleStats, build_diagnostics
from biview_touch_ros.ros.markers import HandMarkers, HandSummary, MarkerStyle
from biview_touch_ros.ros.messages import (
    image_to_frame,
    joint_state_names,
    multiarray_to_frame,
    prediction_to_joint_state,
    stamp_to_ns,
)
from biview_touch_ros.ros.staleness import StaleTracker
from biview_touch_ros.ros.worker import InferenceWorker, LoadRequest, ModelLoader
from biview_touch_ros.schema import ConfigError
from biview_touch_ros.stream import StreamPipeline, WindowJob
from biview_touch_ros.stream_settings import STREAM_PARAMS, StreamSettings
from biview_touch_ros.sync import SIDES

_RELOAD_KEYS = ("model_path", "device", "dtype")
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


class InferenceNode(LifecycleNode):
    """The managed inference node; see the module docstring.

    Raises:
        ConfigError: at construction, for an invalid parameter value (with the reason).
    """

    def __init__(self, node_name: str = P.INFERENCE_NODE, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self._specs = P.spec_table(P.INFERENCE_SPECS)
        self.p: dict[str, Any] = P.declare_params(self, P.INFERENCE_SPECS, P.load_defaults(P.INFERENCE_NODE))
        self._lock = threading.Lock()
        self._predictor: Any = None
        self._names: list[str] = []
        self._layout: HandLayout | None = None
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
        self._reset_counters()
        self.add_on_set_parameters_callback(self._validate_params)
        self.add_post_set_parameters_callback(self._apply_params)

    # ================================================================== state & counters
    def _reset_counters(self) -> None:
        n = int(self.p["diagnostics.latency_samples"])
        self._rates = {s: RateMeter() for s in SIDES}
        self._received = {s: 0 for s in SIDES}
        self._frame_drops = {s: {r: 0 for r in FRAME_DROP_REASONS} for s in SIDES}
        self._infer_ms = SampleStats(n)
        self._latency_ms = SampleStats(n)
        self._inferences = 0
        self._discarded = 0
        self._failures = 0
        self._live = StaleTracker(float(self.p["stale.timeout_s"]), time.monotonic())
        self._last_marker = 0.0

    @property
    def model_id(self) -> str | None:
        """Id of the model serving now, None before configure."""
        pred = self._predictor
        return None if pred is None else str(pred.model_id)

    # ================================================================== model loading
    def _build_predictor(self, req: LoadRequest) -> Any:
        """Load + check + warm a Predictor (runs on the loader thread, or in configure)."""
        from biview_touch_ros.inference import Predictor

        layout = self._layout or HandLayout.default()
        pred = Predictor.from_checkpoint(req.path or None, device=req.device, dtype=req.dtype, layout=layout)
        window = int(self.p["window"])
        if pred.window != window:
            raise ValueError(
                f"checkpoint {req.path or '(shipped)'} has window T={pred.window} frames but the node runs "
                f"window={window}; set the 'window' parameter to {pred.window} (restart) or use a matching model"
            )
        pred.warmup(int(self.p["inference.warmup_iterations"]))
        return pred

    def _install_predictor(self, pred: Any, req: LoadRequest) -> None:
        from biview_touch_ros.inference import prediction_names

        names = joint_state_names(prediction_names(pred.horizons_ms))
        with self._lock:
            self._predictor, self._names = pred, names  # the atomic swap the worker sees
            self._serving_request = {"model_path": req.path, "device": req.device, "dtype": req.dtype}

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
        return SetParametersResult(successful=True)

    def _apply_params(self, params: list[Parameter]) -> None:
        changed = set()
        for prm in params:
            if prm.name in self._specs:
                self.p[prm.name] = prm.value
                changed.add(prm.name)
        if changed & set(_RELOAD_KEYS) and not self._suppress_reload:
            self._request_reload()
        if changed & set(STREAM_PARAMS) and self._pipeline is not None:
            self._pipeline = self._make_pipeline()
            self.get_logger().info(f"pipeline rebuilt after parameter change: {sorted(changed & set(STREAM_PARAMS))}")
        if any(k.startswith("markers.") for k in changed) and self._layout is not None:
            self._markers = HandMarkers(self._layout, self._marker_style())

    # ================================================================== pipeline
    def stream_settings(self) -> StreamSettings:
        """The :class:`StreamSettings` of the current parameters (what the pipeline is built with)."""
        return StreamSettings.from_params(self.p, f"{self.get_name()} parameters")

    def _make_pipeline(self) -> StreamPipeline:
        assert self._layout is not None
        return StreamPipeline.from_settings(self.stream_settings(), self._layout.num_taxels)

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
            set_torch_threads_once(int(self.p["torch_threads"]))
            req = LoadRequest(str(self.p["model_path"]), str(self.p["device"]), str(self.p["dtype"]), token=0)
            pred = self._build_predictor(req)
        except Exception as exc:  # noqa: BLE001 - every failure becomes a clear configure error
            self.get_logger().error(f"configure failed: {type(exc).__name__}: {exc}")
            self._layout = None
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
        )
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        qos = P.make_qos(str(self.p["qos.profile"]), int(self.p["qos.depth"]))
        msg_type = Image if self.p["input_type"] == "image" else Float32MultiArray
        self._subs = [
            self.create_subscription(msg_type, f"{side}/taxels", lambda m, s=side: self._on_frame(s, m), qos)
            for side in SIDES
        ]
        self._io_timers = [self.create_timer(float(self.p["stale.check_period_s"]), self._check_stale,
                                             clock=self._steady)]
        self._live = StaleTracker(float(self.p["stale.timeout_s"]), time.monotonic())
        topics = ", ".join(s.topic_name for s in self._subs)
        self.get_logger().info(f"active: subscribed to {topics} ({self.p['input_type']}, {self.p['qos.profile']})")
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._drop_io()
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
    def _on_frame(self, side: str, msg: Image | Float32MultiArray) -> None:
        pipeline, layout = self._pipeline, self._layout
        if pipeline is None or layout is None:
            return
        self._received[side] += 1
        topic = f"{side}/taxels"
        try:
            if isinstance(msg, Image):
                frame = image_to_frame(msg, layout.num_taxels, topic)
                stamp = stamp_to_ns(msg.header.stamp)
            else:
                frame = multiarray_to_frame(msg, layout.num_taxels, topic)
                stamp = self.get_clock().now().nanoseconds
        except FrameError as exc:
            self._frame_drops[side][exc.reason] += 1
            self.get_logger().warning(
                f"dropped a {side} frame ({exc.reason}): {exc} [{self._frame_drops[side][exc.reason]} so far]",
                throttle_duration_sec=float(self.p["log_throttle_s"]),
            )
            return
        now = time.monotonic()
        self._rates[side].tick(now)
        if self._live.arrived(side, now):
            pipeline.restart_windows(f"{side} glove recovered")
            self.get_logger().info(f"{side} glove live again: windows restarted")
        other = "right" if side == "left" else "left"
        if self._live.stale[other] and self.p["stale.policy"] == "flag":
            jobs = pipeline.add_held(side, stamp, frame)
        else:
            jobs = pipeline.add(side, stamp, frame)
        worker = self._worker
        if worker is not None:
            for job in jobs:
                worker.submit(job)

    def _check_stale(self) -> None:
        self._live.timeout_s = float(self.p["stale.timeout_s"])
        policy = self.p["stale.policy"]
        for side, silent in self._live.check(time.monotonic()):
            if self._pipeline is not None and policy == "stop":
                self._pipeline.restart_windows(f"{side} glove stale")
            action = "outputs stop" if policy == "stop" else "outputs continue flagged"
            self.get_logger().warning(
                f"{side} glove stale: no frame for {silent:.2f} s > {self._live.timeout_s:g} s ({action})")

    # ================================================================== worker thread
    def _infer(self, job: WindowJob) -> None:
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
        t0 = time.perf_counter()
        out = pred.predict(job.left, job.right)
        self._infer_ms.add((time.perf_counter() - t0) * 1e3)
        if job.generation != pipeline.generation:  # reset while inferring: the result is from old data
            self._discarded += 1
            return
        stale = (job.stale[0] or self._live.stale["left"], job.stale[1] or self._live.stale["right"])
        msg = prediction_to_joint_state(names, out.values(), job.stamp_ns, stale=stale)
        pub = self._pred_pub
        if pub is None or not self.context.ok():  # shutting down
            return
        pub.publish(msg)
        self._inferences += 1
        self._latency_ms.add((self.get_clock().now().nanoseconds - job.stamp_ns) / 1e6)
        self._maybe_publish_markers(job, out)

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
        self.get_logger().error(
            f"inference failed on the window ending {getattr(job, 'stamp_ns', '?')} ns: {type(exc).__name__}: {exc}",
            throttle_duration_sec=float(self.p["log_throttle_s"]),
        )

    # ================================================================== diagnostics
    def health(self) -> NodeHealth:
        """A snapshot of the node's counters (what /diagnostics reports)."""
        now = time.monotonic()
        pipeline = self._pipeline
        worker = self._worker
        return NodeHealth(
            node_name=self.get_name(),
            stamp_ns=self.get_clock().now().nanoseconds,
            nominal_rate_hz=float(self.p["frame_rate_hz"]),
            min_rate_fraction=float(self.p["diagnostics.min_rate_fraction"]),
            rates_hz={s: self._rates[s].rate(now) for s in SIDES},
            received=dict(self._received),
            frame_drops={s: dict(v) for s, v in self._frame_drops.items()},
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
            stale=dict(self._live.stale),
            waiting=self._live.waiting(now),
            since_last_frame_s=self._live.since_last(now),
            stale_policy=str(self.p["stale.policy"]),
            pipeline_resets=pipeline.resets if pipeline is not None else 0,
            last_reset_reason=pipeline.last_reset_reason if pipeline is not None else "",
            last_reload=self.last_reload,
            reload_failed=self.reload_failed,
            extra={"windows_emitted": str(pipeline.emitted if pipeline is not None else 0),
                   "lifecycle_active": str(bool(self._subs))},
        )

    def _publish_diagnostics(self) -> None:
        pub = self._diag_pub
        if pub is not None:
            pub.publish(build_diagnostics(self.health()))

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
