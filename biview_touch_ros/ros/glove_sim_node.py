"""``glove_sim_node``: a simulated pair of glove drivers and wrist tracker publishing synthetic-corpus sessions live.

The stand-in for real drivers (demo, tests, trying the node without hardware). It plays the
synthetic corpus's sessions (``corpus_config``, in plan order, cycling) at their recorded timing:
each message goes out when its log (transport) time comes due on the node clock, with its own
device stamp, so stamp jitter, dropped frames and the two gloves' separate clocks reach the
subscriber just as from a real rig.

Publishes (relative names, remappable):

* ``left/taxels``, ``right/taxels``: ``sensor_msgs/Image`` 32FC1 1 x C raw readings (pre-serialized
  CDR, published as bytes), or ``std_msgs/Float32MultiArray`` with ``input_type: float32_multiarray``,
  or a raw glove's ADC counts in wiring order (``input_type: uint8_multiarray`` / ``uint16_multiarray``
  / ``int16_multiarray``): the readings through the inverse of the calibration ``calibration_path``
  names (:meth:`~biview_touch_ros.stream.glove_input.GloveCalibration.to_raw`), so an inference node with
  the same calibration sees the readings again (up to quantization, saturation and dead taxels);
* ``left/force``, ``right/force`` (``publish_force``): calibrated newtons per taxel, Image;
* ``left/wrist_pose``, ``right/wrist_pose`` (``publish_wrist``): ``geometry_msgs/PoseStamped``;
* ``~/ground_truth``: ``sensor_msgs/JointState`` per glove frame, stamped like that frame, names
  ``<hand>/phase`` (index into the phase classes, -1 until T frames exist), ``<hand>/contact`` (0/1,
  -1 likewise), ``<hand>/force`` (total hand force, N);
* ``~/session``: ``std_msgs/String`` JSON describing the session now playing (transient local).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import String

from biview_touch_ros.ros import params as P
from biview_touch_ros.ros.executable import add_ros_args, run_node
from biview_touch_ros.ros.messages import INPUT_MSG_CLASSES, frame_to_multiarray, ns_to_stamp, raw_to_int_multiarray
from biview_touch_ros.ros.sim_source import SIDES, SimSession, SimulatedGloves
from biview_touch_ros.stream.glove_input import RAW_DTYPES, is_integer_input, load_calibration

_TOPIC = {"taxels": "taxels", "force": "force", "pose": "wrist_pose"}


class GloveSimNode(Node):
    """See the module docstring.

    Raises:
        ConfigError: an invalid parameter value.
        ValueError: an unknown task name.
    """

    def __init__(self, node_name: str = P.GLOVE_SIM_NODE) -> None:
        super().__init__(node_name)
        self.p = P.declare_params(self, P.GLOVE_SIM_SPECS, P.load_defaults(P.GLOVE_SIM_NODE))
        tasks = tuple(t.strip() for t in str(self.p["tasks"]).split(",") if t.strip())
        self.gloves = SimulatedGloves(self.p["corpus_config"], float(self.p["rate_hz"]), int(self.p["seed"]), tasks,
                                      int(self.p["ground_truth_window"]))
        self.kinds = ("taxels",) + (("force",) if self.p["publish_force"] else ()) + (
            ("pose",) if self.p["publish_wrist"] else ())
        qos = P.make_qos(str(self.p["qos.profile"]), int(self.p["qos.depth"]))
        self.input_type = str(self.p["input_type"])
        self.multiarray = self.input_type == "float32_multiarray"
        self.calibration = load_calibration(str(self.p["calibration_path"]), input_type=self.input_type,
                                            layout=self.gloves.layout)
        if not is_integer_input(self.input_type):
            self.calibration = None
        self._raw: dict[str, np.ndarray] = {}  # the session's counts per side (integer input types)
        self._pubs = {}
        for side in SIDES:
            for kind in self.kinds:
                msg_type = PoseStamped if kind == "pose" else (
                    INPUT_MSG_CLASSES[self.input_type] if kind == "taxels" else Image)
                self._pubs[(side, kind)] = self.create_publisher(msg_type, f"{side}/{_TOPIC[kind]}", qos)
        self._gt_pub = self.create_publisher(JointState, "~/ground_truth", qos)
        latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self._session_pub = self.create_publisher(String, "~/session", latched)
        self.published = 0
        self.skipped = 0
        self.sessions_played = 0
        self._k = int(self.p["start_session"])
        self._session: SimSession | None = None
        self._cursor = 0
        self._begin(self.get_clock().now().nanoseconds)
        self.create_timer(1.0 / float(self.p["tick_hz"]), self._tick)
        self.get_logger().info(
            f"simulating {len(self.gloves.plans)} corpus session(s) of {self.p['corpus_config']} at "
            f"{self.gloves.rate_hz:g} Hz ({INPUT_MSG_CLASSES[self.input_type].__name__}; "
            f"streams: {', '.join(self.kinds)})"
        )

    def _begin(self, start_ns: int) -> None:
        self._session = self.gloves.session(self._k, start_ns, self.kinds)
        if self.calibration is not None:
            dtype = RAW_DTYPES[self.input_type]
            self._raw = {side: self.calibration.to_raw(self._session.taxels[side]).astype(dtype) for side in SIDES}
        self._cursor = 0
        self._k += 1
        self.sessions_played += 1
        info = self._session.describe()
        self._session_pub.publish(String(data=json.dumps(info, sort_keys=True)))
        self.get_logger().info(
            f"session {info['session_id']}: {info['task']} ({info['participant']}, {info['roles']['active']} hand "
            f"active, {info['duration_s']:.1f} s)"
        )

    def _tick(self) -> None:
        s = self._session
        if s is None:
            return
        now = self.get_clock().now().nanoseconds
        end = int(np.searchsorted(s.events_ns, now, side="right"))
        limit = int(self.p["max_catchup_messages"])
        if end - self._cursor > limit:
            self.skipped += end - self._cursor - limit
            self._cursor = end - limit
        for e in range(self._cursor, end):
            self._publish(s, int(s.events_stream[e]), int(s.events_row[e]))
        self._cursor = end
        if self._cursor >= len(s.events_ns):
            period_ns = int(round(1e9 / self.gloves.rate_hz))
            last_stamp = max(int(st[-1]) for st in s.stamps_ns)
            self._begin(last_stamp + period_ns)

    def _publish(self, s: SimSession, stream: int, row: int) -> None:
        side, kind = s.streams[stream]
        pub = self._pubs[(side, kind)]
        if kind == "taxels" and self.multiarray:
            pub.publish(frame_to_multiarray(s.taxels[side][row]))
        elif kind == "taxels" and self.calibration is not None:
            pub.publish(raw_to_int_multiarray(self._raw[side][row], self.input_type))
        else:
            pub.publish(s.payloads[stream][row].tobytes())
        self.published += 1
        if kind == "taxels":
            gt = JointState()
            gt.header.stamp = ns_to_stamp(int(s.stamps_ns[stream][row]))
            gt.name = [f"{side}/phase", f"{side}/contact", f"{side}/force"]
            gt.position = [float(s.gt_phase[side][row]), float(s.gt_contact[side][row]), float(s.gt_force[side][row])]
            self._gt_pub.publish(gt)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``biview-touch sim-glove``: only ROS arguments (``--ros-args ...``)."""
    add_ros_args(parser)


def main(argv: argparse.Namespace | list[str] | None = None) -> int:
    """Console script ``glove_sim_node``; returns the exit code (2: a bad parameter, task name or calibration)."""
    return run_node("glove_sim_node", argv, GloveSimNode, refuse=(ValueError,))


if __name__ == "__main__":
    sys.exit(main())
