"""``view_node``: the live browser view of the inference node (a ROS node with an HTTP server).

Subscribes (best effort: the view never slows a publisher) to ``<node>/prediction``
(``sensor_msgs/JointState``), ``/diagnostics``, ``<node>/model_info`` (``std_msgs/String`` JSON,
latched; shown when the node publishes it) and the two glove topics (``left_topic`` /
``right_topic``, of ``input_type``; raw integer types through ``calibration_path``). The callbacks
decode and store into a :class:`~biview_touch_ros.ros.view_state.ViewState`; the
:class:`~biview_touch_ros.ros.view_server.ViewServer` serves and pushes it from its own threads.
A message that does not decode is counted and shown, never fatal. Settings: ``config/view.yaml``.
"""

from __future__ import annotations

import json
import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.resources import config_path
from biview_touch_ros.ros.diagnostics import diagnostics_to_dict
from biview_touch_ros.ros.messages import INPUT_MSG_CLASSES, decode_glove_message, joint_state_to_dict, stamp_to_ns
from biview_touch_ros.ros.view_server import ViewServer
from biview_touch_ros.ros.view_state import HANDS, ViewSettings, ViewState, layout_geometry
from biview_touch_ros.stream.glove_input import GloveCalibration, load_calibration
from biview_touch_ros.stream.wire_types import wire_type

VIEW_NODE = "biview_view"


def best_effort(depth: int) -> QoSProfile:
    """Best effort, keep last ``depth``: matches reliable and best-effort publishers, never back-pressures them."""
    return QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.BEST_EFFORT)


class ViewNode(Node):
    """The view; see the module docstring.

    Args:
        settings: ``config/view.yaml`` (host / port possibly overridden).
        node_name: this node's name.

    Raises:
        ConfigError / LayoutError: a bad layout or calibration (with the reason).
        ViewServerError: the port cannot be taken.
    """

    def __init__(self, settings: ViewSettings, node_name: str = VIEW_NODE, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self.settings = s = settings
        self.layout = HandLayout.from_file(config_path("hand_layout.yaml", s.layout_path or None))
        self.wire = wire_type(s.input_type)
        self.calibration: GloveCalibration | None = load_calibration(
            s.calibration_path, input_type=s.input_type, layout=self.layout, option="calibration_path")
        self.width = self.calibration.wiring_width if self.calibration is not None else self.layout.num_taxels
        self.state = ViewState(s, self.layout)
        node = s.node.rstrip("/")
        qos = best_effort(s.qos_depth)
        latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                             reliability=ReliabilityPolicy.RELIABLE)
        self.create_subscription(JointState, f"{node}/prediction", self._on_prediction, qos)
        self.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, best_effort(10))
        self.create_subscription(String, f"{node}/model_info", self._on_model_info, latched)
        msg_type = INPUT_MSG_CLASSES[s.input_type]
        for hand, topic in zip(HANDS, (s.left_topic, s.right_topic), strict=True):
            self.create_subscription(msg_type, topic, lambda m, h=hand: self._on_frame(h, m), qos)
        self.server = ViewServer(s.host, s.port, lambda: self.state.snapshot(time.monotonic()),
                                 layout_geometry(self.layout), push_rate_hz=s.push_rate_hz,
                                 send_timeout_s=s.send_timeout_s, max_clients=s.max_clients).start()
        self.get_logger().info(f"live view on {self.server.url} ({self.layout.name}, {self.layout.num_taxels} taxels; "
                               f"node {node}, gloves {s.left_topic} / {s.right_topic} as {s.input_type})")

    # ------------------------------------------------------------------ callbacks (store only)
    def _on_frame(self, hand: str, msg: Any) -> None:
        try:
            values, _ = decode_glove_message(msg, self.wire, self.width, f"{hand} glove")
            if self.calibration is not None:
                values = self.calibration.apply(values)
        except ValueError as exc:  # FrameError, WireTypeError, a calibration refusing the counts
            self.state.on_frame_error(hand, str(exc))
            return
        self.state.on_frame(hand, values, time.monotonic())

    def _on_prediction(self, msg: JointState) -> None:
        try:
            values = joint_state_to_dict(msg)
        except ValueError as exc:
            self.get_logger().warning(f"prediction ignored: {exc}", throttle_duration_sec=5.0)
            return
        stamp = stamp_to_ns(msg.header.stamp)
        delay_ms = (time.time_ns() - stamp) / 1e6 if stamp > 0 else None
        self.state.on_prediction(values, stamp, time.monotonic(), delay_ms)

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        self.state.on_diagnostics(diagnostics_to_dict(msg), time.monotonic())

    def _on_model_info(self, msg: String) -> None:
        try:
            info = json.loads(msg.data)
        except ValueError as exc:
            self.get_logger().warning(f"model_info is not JSON ({exc}); ignored", throttle_duration_sec=5.0)
            return
        self.state.on_model_info(info if isinstance(info, dict) else {"value": info})

    def destroy_node(self) -> None:
        """Close the server (every browser connection), then destroy the node."""
        self.server.close()
        super().destroy_node()
