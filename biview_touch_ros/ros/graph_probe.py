"""GraphProbe: an in-process rclpy node that watches (and can feed) a running inference node.

Used by the demo (live view), the node benchmark and the tests. It owns its own rclpy
``Context`` on one ``ROS_DOMAIN_ID`` and spins a single-threaded executor on a background thread.

* records every ``~/prediction`` (stamp ns, receive time, ``{name: value}``), the latest
  ``/diagnostics`` as a dict per status, and optionally the glove simulator's ground truth and
  session announcements;
* publishes glove frames (Image or Float32MultiArray) with a chosen QoS;
* calls the node's parameter, lifecycle and reload services.
"""

from __future__ import annotations

import collections
import json
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, qos_profile_sensor_data
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger

from biview_touch_ros.ros.diagnostics import diagnostics_to_dict
from biview_touch_ros.ros.messages import (
    INPUT_MSG_CLASSES,
    frame_to_image,
    frame_to_multiarray,
    joint_state_to_dict,
    raw_to_int_multiarray,
    stamp_to_ns,
)

SIDES = ("left", "right")


@dataclass(frozen=True)
class Received:
    """One received ``~/prediction``: header stamp (ns), receive time (monotonic s and wall-clock ns), values."""

    stamp_ns: int
    received_s: float
    names: tuple[str, ...]
    values: dict[str, float]
    received_wall_ns: int = 0


class GraphProbe:
    """Watches ``<node>/prediction`` and ``/diagnostics`` on ``domain_id``; see the module docstring.

    Args:
        domain_id: ROS domain to join.
        node_fqn: fully qualified name of the inference node, e.g. ``/inference_node``.
        qos: QoS of the frame publishers and the prediction subscription.
        sim_fqn: if given (e.g. ``/glove_sim_node``), the simulator's ``~/ground_truth`` (per hand:
            stamp -> values) and ``~/session`` (JSON) are recorded.
        max_records: bound on kept predictions / ground-truth entries per hand (oldest dropped).
    """

    def __init__(
        self,
        domain_id: int,
        node_fqn: str = "/inference_node",
        qos: QoSProfile | None = None,
        sim_fqn: str | None = None,
        max_records: int = 100000,
        name: str = "biview_probe",
    ) -> None:
        self.context = Context()
        # no rclpy signal handlers: the process that embeds a probe (the demo, a test) owns Ctrl-C; rclpy's
        # handler would shut this context down from the signal and leave the KeyboardInterrupt to chance
        rclpy.init(context=self.context, domain_id=int(domain_id), signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(name, context=self.context)
        self.node_fqn = node_fqn.rstrip("/")
        self.qos = qos or QoSProfile(depth=100)
        self._lock = threading.Lock()
        self.max_records = int(max_records)
        self.predictions: list[Received] = []
        self.diagnostics: dict[str, dict[str, Any]] = {}
        self.diagnostics_count = 0
        self.ground_truth: dict[str, dict[int, dict[str, float]]] = {s: {} for s in SIDES}
        self._gt_order: dict[str, collections.deque[int]] = {s: collections.deque() for s in SIDES}
        self.sessions: list[dict[str, Any]] = []
        self._pubs: dict[tuple[str, str], Any] = {}
        self.errors: list[str] = []
        self.node.create_subscription(JointState, f"{self.node_fqn}/prediction", self._on_prediction, self.qos)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 10)
        if sim_fqn:  # best effort: compatible with the simulator's sensor-data QoS and with reliable ones
            sim = sim_fqn.rstrip("/")
            self.node.create_subscription(JointState, f"{sim}/ground_truth", self._on_ground_truth,
                                          qos_profile_sensor_data)
            latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
            self.node.create_subscription(String, f"{sim}/session", self._on_session, latched)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, name="graph-probe", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ background spin
    def _spin(self) -> None:
        while self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # noqa: BLE001 - a failing callback must not stop the probe
                if not self.context.ok():
                    return
                self.errors.append(traceback.format_exc())

    def close(self) -> None:
        """Stop spinning and leave the domain."""
        try:
            self.executor.shutdown(timeout_sec=1.0)
        finally:
            self.node.destroy_node()
            rclpy.try_shutdown(context=self.context)
            self._thread.join(2.0)

    def __enter__(self) -> GraphProbe:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ recording
    def _on_prediction(self, msg: JointState) -> None:
        rec = Received(stamp_to_ns(msg.header.stamp), time.monotonic(), tuple(msg.name), joint_state_to_dict(msg),
                       time.time_ns())
        with self._lock:
            self.predictions.append(rec)
            if len(self.predictions) > self.max_records:
                del self.predictions[: len(self.predictions) - self.max_records]

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        d = diagnostics_to_dict(msg)
        with self._lock:
            self.diagnostics.update(d)
            self.diagnostics_count += 1

    def _on_ground_truth(self, msg: JointState) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        values = joint_state_to_dict(msg)
        side = next(iter(values), "").split("/")[0]
        if side not in SIDES:
            return
        with self._lock:
            self.ground_truth[side][stamp] = values
            order = self._gt_order[side]
            order.append(stamp)
            while len(order) > self.max_records:
                self.ground_truth[side].pop(order.popleft(), None)

    def _on_session(self, msg: String) -> None:
        with self._lock:
            self.sessions.append(json.loads(msg.data))

    def ground_truth_at(self, side: str, stamp_ns: int, tol_ns: int) -> dict[str, float] | None:
        """The simulator's ground truth for ``side`` nearest to ``stamp_ns`` (within ``tol_ns``), or None."""
        with self._lock:
            gt = self.ground_truth[side]
            if stamp_ns in gt:
                return dict(gt[stamp_ns])
            best = min((s for s in gt if abs(s - stamp_ns) <= tol_ns), key=lambda s: abs(s - stamp_ns),
                       default=None)
            return None if best is None else dict(gt[best])

    def snapshot(self) -> list[Received]:
        """A copy of the predictions received so far."""
        with self._lock:
            return list(self.predictions)

    def clear(self) -> None:
        """Forget recorded predictions."""
        with self._lock:
            self.predictions.clear()

    def status(self, part: str) -> dict[str, Any]:
        """Latest diagnostics status ``<node>: <part>`` (empty dict before the first one)."""
        with self._lock:
            return dict(self.diagnostics.get(f"{self.node_fqn.lstrip('/').split('/')[-1]}: {part}", {}))

    def wait_for(self, predicate: Callable[[], bool], timeout: float, period: float = 0.02) -> bool:
        """Poll ``predicate`` until true or ``timeout`` s; returns its last value."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(period)
        return bool(predicate())

    def wait_for_diagnostics(self, count: int = 1, timeout: float = 20.0) -> bool:
        """Wait until ``count`` more /diagnostics messages arrived."""
        with self._lock:
            target = self.diagnostics_count + count
        return self.wait_for(lambda: self.diagnostics_count >= target, timeout)

    # ------------------------------------------------------------------ feeding frames
    def publisher(self, side: str, input_type: str = "image", topic: str | None = None) -> Any:
        """The (cached) frame publisher of ``side`` (topic default ``/<side>/taxels``)."""
        topic = topic or f"/{side}/taxels"
        key = (topic, input_type)
        if key not in self._pubs:
            msg_type = INPUT_MSG_CLASSES[input_type]
            self._pubs[key] = self.node.create_publisher(msg_type, topic, self.qos)
        return self._pubs[key]

    def wait_for_node(self, timeout: float = 30.0, input_type: str = "image") -> bool:
        """Wait until the node subscribes both glove topics, publishes predictions and sent diagnostics."""
        pubs = [self.publisher(s, input_type) for s in SIDES]

        def ready() -> bool:
            return (
                all(p.get_subscription_count() > 0 for p in pubs)
                and self.node.count_publishers(f"{self.node_fqn}/prediction") > 0
                and self.diagnostics_count > 0
            )

        return self.wait_for(ready, timeout, period=0.05)

    def publish_frame(self, side: str, frame: np.ndarray, stamp_ns: int, input_type: str = "image") -> None:
        """Publish one (C,) frame on ``side`` stamped ``stamp_ns`` (Image) or unstamped (Float32MultiArray; an
        integer input type: ``frame`` is (W,) raw counts)."""
        pub = self.publisher(side, input_type)
        msg = frame_to_image(frame, stamp_ns, f"{side}_glove") if input_type == "image" else frame_to_multiarray(
            frame) if input_type == "float32_multiarray" else raw_to_int_multiarray(frame, input_type)
        pub.publish(msg)

    def publish_pairs(
        self,
        left: np.ndarray,
        right: np.ndarray,
        stamps_ns: np.ndarray,
        rate_hz: float,
        input_type: str = "image",
    ) -> np.ndarray:
        """Publish (N, C) left/right frames with (N,) stamps at ``rate_hz`` (wall clock).

        Returns: (N,) int64 system time (ns, ``time.time_ns``) just before pair i's left frame was sent.
        """
        period = 1.0 / rate_hz
        t0 = time.monotonic()
        sent = np.zeros(len(stamps_ns), dtype=np.int64)
        for i in range(len(stamps_ns)):
            sent[i] = time.time_ns()
            self.publish_frame("left", left[i], int(stamps_ns[i]), input_type)
            self.publish_frame("right", right[i], int(stamps_ns[i]), input_type)
            delay = t0 + (i + 1) * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        return sent

    # ------------------------------------------------------------------ services
    def _call(self, srv_type: Any, name: str, request: Any, timeout: float) -> Any:
        client = self.node.create_client(srv_type, name)
        try:
            if not client.wait_for_service(timeout_sec=timeout):
                raise TimeoutError(f"service {name} not available after {timeout} s")
            future = client.call_async(request)
            deadline = time.monotonic() + timeout
            while not future.done():
                if time.monotonic() > deadline:
                    raise TimeoutError(f"service {name} did not answer within {timeout} s")
                time.sleep(0.01)
            return future.result()
        finally:
            self.node.destroy_client(client)

    def set_parameters(self, values: dict[str, Any], timeout: float = 10.0) -> list[tuple[bool, str]]:
        """Set the node's parameters; ``[(successful, reason), ...]`` in order."""
        req = SetParameters.Request()
        req.parameters = [Parameter(k, value=v).to_parameter_msg() for k, v in values.items()]
        res = self._call(SetParameters, f"{self.node_fqn}/set_parameters", req, timeout)
        return [(r.successful, r.reason) for r in res.results]

    def get_parameters(self, names: list[str], timeout: float = 10.0) -> dict[str, Any]:
        """The node's current values of ``names``."""
        req = GetParameters.Request()
        req.names = list(names)
        res = self._call(GetParameters, f"{self.node_fqn}/get_parameters", req, timeout)
        out = {}
        for n, v in zip(names, res.values, strict=True):
            out[n] = Parameter.from_parameter_msg(ParameterMsg(name=n, value=v)).value
        return out

    def reload(self, timeout: float = 10.0) -> tuple[bool, str]:
        """Call ``<node>/reload``."""
        res = self._call(Trigger, f"{self.node_fqn}/reload", Trigger.Request(), timeout)
        return res.success, res.message

    def lifecycle(self, transition: str, timeout: float = 30.0) -> bool:
        """Trigger ``configure|activate|deactivate|cleanup|shutdown`` on the node; True on success."""
        ids = {
            "configure": Transition.TRANSITION_CONFIGURE,
            "activate": Transition.TRANSITION_ACTIVATE,
            "deactivate": Transition.TRANSITION_DEACTIVATE,
            "cleanup": Transition.TRANSITION_CLEANUP,
        }
        req = ChangeState.Request()
        req.transition = Transition(id=ids[transition])
        return bool(self._call(ChangeState, f"{self.node_fqn}/change_state", req, timeout).success)

    def lifecycle_state(self, timeout: float = 10.0) -> str:
        """Label of the node's current lifecycle state (``active``, ``inactive``, ...)."""
        return str(self._call(GetState, f"{self.node_fqn}/get_state", GetState.Request(), timeout).current_state.label)
