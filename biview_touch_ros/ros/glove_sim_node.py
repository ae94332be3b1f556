"""``glove_sim_node``: a simulated pair of glove drivers and wrist tracker publishing synthetic-corpus sessions live.

The stand-in for real drivers (demo, tests, trying the node without hardware). It plays the
synthetic corpus's sessions (``corpus_config``, in plan order, cycling) at their recorded timing:
each message goes out when its log (transport) time comes due on the node clock, with its own
device stamp, so stamp jitter, dropped frames and the two gloves' separate clocks reach the
subscriber just as from a real rig.

Publishes (relative names, remappable):

* ``left/taxels``, ``right/taxels``: the glove wire type ``input_type`` names
  (:data:`~biview_touch_ros.stream.wire_types.WIRE_TYPES`; :class:`SimTaxels` per kind): the 32FC1
  1 x C Image of the raw readings (pre-serialized CDR, published as bytes), a MultiArray of the
  readings, or a raw glove's ADC counts in wiring order (a ``needs_calibration`` type): the readings
  through the inverse of the calibration ``calibration_path`` names
  (:meth:`~biview_touch_ros.stream.glove_input.GloveCalibration.to_raw`), so an inference node with
  the same calibration sees the readings again (up to quantization, saturation and dead taxels);
* ``left/force``, ``right/force`` (``publish_force``): calibrated newtons per taxel, Image;
* ``left/wrist_pose``, ``right/wrist_pose`` (``publish_wrist``): ``geometry_msgs/PoseStamped``;
* ``~/ground_truth``: ``sensor_msgs/JointState`` per glove frame, stamped like that frame, names
  ``<hand>/phase`` (index into the phase classes, -1 until T frames exist), ``<hand>/contact`` (0/1,
  -1 likewise), ``<hand>/force`` (total hand force, N);
* ``~/session``: ``std_msgs/String`` JSON describing the session now playing (transient local).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import numpy as np
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from biview_touch_ros.ros import params as P
from biview_touch_ros.ros.messages import INPUT_MSG_CLASSES, glove_message, ns_to_stamp
from biview_touch_ros.ros.sim_source import SIDES, SimSession, SimulatedGloves
from biview_touch_ros.stream.glove_input import GloveCalibration, load_calibration
from biview_touch_ros.stream.wire_types import (
    IMAGE_ROW,
    IMAGE_WIRE,
    MULTIARRAY,
    WireType,
    WireTypeError,
    implementation,
    wire_type,
)

_TOPIC = {"taxels": "taxels", "force": "force", "pose": "wrist_pose"}


class SimTaxels:
    """What the simulator publishes on its taxel topics for one wire type (implemented per kind).

    Args:
        wire: the wire type (``input_type`` parameter).
        calibration: a raw glove's calibration (``needs_calibration`` types; ignored otherwise).

    Raises:
        WireTypeError: a wire type the simulator cannot publish, or a raw one without a calibration.
    """

    def __init__(self, wire: WireType, calibration: GloveCalibration | None) -> None:
        self._make = implementation(_SIM_KINDS, wire, "glove_sim_node")
        if wire.kind == IMAGE_ROW and wire != IMAGE_WIRE:
            raise WireTypeError(f"glove_sim_node publishes the corpus's {IMAGE_WIRE.input_type} Images, not "
                                f"input_type {wire.input_type} ({wire.ros_type})")
        if wire.needs_calibration and calibration is None:
            raise WireTypeError(f"glove_sim_node: input_type {wire.input_type} ({wire.ros_type}) publishes raw "
                                "counts and needs a calibration (calibration_path)")
        self.wire = wire
        self.calibration = calibration if wire.needs_calibration else None
        self.msg_class: type = INPUT_MSG_CLASSES[wire.input_type]
        self._raw: dict[str, np.ndarray] = {}  # the session's counts per side (raw wire types)

    def begin(self, session: SimSession) -> None:
        """Prepare ``session`` (a raw glove's counts: the readings through the calibration's inverse)."""
        cal = self.calibration
        self._raw = {} if cal is None else {
            side: cal.to_raw(session.taxels[side]).astype(self.wire.dtype) for side in SIDES}

    def message(self, session: SimSession, stream: int, row: int) -> Any:
        """The message (or pre-serialized CDR bytes) of taxel frame ``row`` of ``session.streams[stream]``."""
        return self._make(self, session, stream, row)


def _image_row(t: SimTaxels, s: SimSession, stream: int, row: int) -> Any:
    return s.payloads[stream][row].tobytes()  # the corpus's pre-serialized Image


def _multiarray(t: SimTaxels, s: SimSession, stream: int, row: int) -> Any:
    side = s.streams[stream][0]
    return glove_message(t._raw[side][row] if t.calibration is not None else s.taxels[side][row], t.wire)


#: the simulator's taxel message of each wire kind (:data:`~biview_touch_ros.stream.wire_types.KINDS`)
_SIM_KINDS: dict[str, Callable[[SimTaxels, SimSession, int, int], Any]] = {IMAGE_ROW: _image_row,
                                                                           MULTIARRAY: _multiarray}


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
        wire = wire_type(str(self.p["input_type"]))
        calibration = load_calibration(str(self.p["calibration_path"]), input_type=wire.input_type,
                                       layout=self.gloves.layout)
        self.taxel_messages = SimTaxels(wire, calibration)
        self._pubs = {}
        for side in SIDES:
            for kind in self.kinds:
                msg_type = {"pose": PoseStamped, "taxels": self.taxel_messages.msg_class}.get(
                    kind, INPUT_MSG_CLASSES[IMAGE_WIRE.input_type])  # force: the corpus's Images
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
            f"{self.gloves.rate_hz:g} Hz ({self.taxel_messages.msg_class.__name__}; "
            f"streams: {', '.join(self.kinds)})"
        )

    def _begin(self, start_ns: int) -> None:
        self._session = self.gloves.session(self._k, start_ns, self.kinds)
        self.taxel_messages.begin(self._session)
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
        msg = self.taxel_messages.message(s, stream, row) if kind == "taxels" else s.payloads[stream][row].tobytes()
        pub.publish(msg)
        self.published += 1
        if kind == "taxels":
            gt = JointState()
            gt.header.stamp = ns_to_stamp(int(s.stamps_ns[stream][row]))
            gt.name = [f"{side}/phase", f"{side}/contact", f"{side}/force"]
            gt.position = [float(s.gt_phase[side][row]), float(s.gt_contact[side][row]), float(s.gt_force[side][row])]
            self._gt_pub.publish(gt)

