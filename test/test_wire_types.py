"""The glove wire-type registry (``stream.wire_types``): every entry works in every consumer, real parts only.

Per registry entry, on a real synthetic-corpus session: the message the simulator publishes
(``glove_sim_node.SimTaxels``) decodes online (``ros.messages.decode_glove_message``) to the expected
frame; the same message as CDR (``rclpy.serialization.serialize_message``, or the simulator's
pre-serialized bytes) decodes offline (``data.cdr.decode_glove_batch``) and from a rosbag2 bag
(``data.bagio.read_glove_streams``) to the same frames and stamps. Every consumer implements exactly
the registry's kinds, and one without an implementation fails naming the wire type.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from biview_touch_ros.core.resources import config_path
from biview_touch_ros.data import bagio, cdr
from biview_touch_ros.data.bagio import read_glove_streams
from biview_touch_ros.ros import messages
from biview_touch_ros.ros import params as P
from biview_touch_ros.ros.glove_sim_node import _SIM_KINDS, SimTaxels
from biview_touch_ros.ros.sim_source import SIDES, SimSession, SimulatedGloves
from biview_touch_ros.stream import settings
from biview_touch_ros.stream.glove_input import GloveCalibration, load_calibration
from biview_touch_ros.stream.wire_types import (
    BY_ROS_TYPE,
    IMAGE_ROW,
    INPUT_TYPES,
    INTEGER_INPUT_TYPES,
    KINDS,
    RAW_DTYPES,
    SAMPLE_STAMPED,
    WIRE_TYPES,
    WireType,
    WireTypeError,
    implementation,
    wire_of_ros_type,
    wire_type,
)

TS = get_typestore(Stores.ROS2_JAZZY)
WIRES = list(WIRE_TYPES.values())
ROWS = 25  # frames per side taken from the session
LOG_DELAY_NS = 2_000_000
#: every consumer's implementations, kind -> implementation
CONSUMERS = {
    "ros.messages decoders": messages.GLOVE_DECODERS,
    "ros.messages encoders": messages.GLOVE_ENCODERS,
    "data.cdr decoders": cdr.GLOVE_DECODERS,
    "glove_sim_node taxel messages": _SIM_KINDS,
}


@pytest.fixture(scope="module")
def sim() -> tuple[SimulatedGloves, SimSession]:
    gloves = SimulatedGloves("corpus_small.yaml")
    return gloves, gloves.session(0, 1_700_000_000 * 10**9, ("taxels",))


def calibration_for(wire: WireType, gloves: SimulatedGloves, tmp_path: Path) -> GloveCalibration | None:
    """The shipped example calibration with an ADC range that fits ``wire``'s counts, loaded as the simulator does."""
    doc = yaml.safe_load(config_path("calibration_example.yaml").read_text())
    if wire.needs_calibration:
        info = np.iinfo(wire.dtype)
        top = min(4095, int(info.max))
        doc["adc"] = {"scale": 3.3 / top, "offset": 0.0, "min_count": max(0, int(info.min)), "max_count": top}
    path = tmp_path / f"calibration_{wire.input_type}.yaml"
    path.write_text(yaml.safe_dump(doc))
    cal = load_calibration(path, input_type=wire.input_type, layout=gloves.layout)
    return cal if wire.needs_calibration else None


def write_raw_bag(path: Path, wire: WireType, payloads: dict[str, list[bytes]], logs: dict[str, np.ndarray]) -> Path:
    """A rosbag2 (mcap) bag of already serialized taxel messages on ``/glove/<side>/taxels``."""
    w = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    with w:
        items = []
        for side in SIDES:
            conn = w.add_connection(bagio.DEFAULT_TOPICS[side], wire.ros_type, typestore=TS)
            items += [(int(t), conn, p) for t, p in zip(logs[side], payloads[side], strict=True)]
        for t, conn, p in sorted(items, key=lambda x: x[0]):
            w.write(conn, t, p)
    return path


@pytest.mark.parametrize("wire", WIRES, ids=[w.input_type for w in WIRES])
def test_the_simulators_message_decodes_alike_online_offline_and_from_a_bag(
        wire: WireType, sim: tuple[SimulatedGloves, SimSession], tmp_path: Path) -> None:
    gloves, s = sim
    C = gloves.layout.num_taxels
    cal = calibration_for(wire, gloves, tmp_path)
    width = cal.wiring_width if cal is not None else C
    publisher = SimTaxels(wire, cal)
    publisher.begin(s)
    cls = messages.INPUT_MSG_CLASSES[wire.input_type]
    assert publisher.msg_class is cls and cls.__name__ == wire.message_name
    frames: dict[str, np.ndarray] = {}
    payloads: dict[str, list[bytes]] = {}
    logs: dict[str, np.ndarray] = {}
    for side in SIDES:
        k = s.streams.index((side, "taxels"))
        stamps = s.stamps_ns[k][:ROWS]
        readings = s.taxels[side][:ROWS]
        expected = readings if cal is None else cal.apply(cal.to_raw(readings).astype(wire.dtype))
        online, payloads[side] = [], []
        for row in range(ROWS):
            out = publisher.message(s, k, row)  # what glove_sim_node publishes
            msg = deserialize_message(out, cls) if isinstance(out, bytes) else out
            payloads[side].append(out if isinstance(out, bytes) else serialize_message(out))
            assert type(msg) is cls
            values, stamp = messages.decode_glove_message(msg, wire, width, f"{side}/taxels")
            assert values.shape == (width,) and values.dtype == (wire.dtype if cal is not None else np.float32)
            assert stamp == (int(stamps[row]) if wire.stamped else None)
            online.append(values if cal is None else cal.apply(values))
        frames[side] = np.stack(online)
        np.testing.assert_array_equal(frames[side], expected)
        d = cdr.decode_glove_batch(payloads[side], wire, width=width)
        assert not d.bad and d.values.dtype == wire.dtype
        np.testing.assert_array_equal(d.values if cal is None else cal.apply(d.values), frames[side])
        if wire.stamped:
            np.testing.assert_array_equal(d.stamps, stamps)
        else:
            assert d.stamps is None
        logs[side] = stamps + LOG_DELAY_NS
    bag = write_raw_bag(tmp_path / "bag", wire, payloads, logs)
    g = read_glove_streams(bag, num_taxels=C, calibration=cal, left_force_topic=None, right_force_topic=None,
                           left_pose_topic=None, right_pose_topic=None)
    for side in SIDES:
        st = getattr(g, side)
        assert st.msgtype == wire.ros_type and st.stamp_source == wire.stamp_source and not st.drops
        np.testing.assert_array_equal(st.values, frames[side])
        np.testing.assert_array_equal(st.stamps_ns, logs[side] - (LOG_DELAY_NS if wire.stamped else 0))
        assert st.calibration == (cal.source if cal is not None else None)


def test_every_consumer_implements_exactly_the_registrys_kinds() -> None:
    kinds = {w.kind for w in WIRES}
    assert kinds == set(KINDS)
    for name, impls in CONSUMERS.items():
        assert set(impls) == kinds, f"{name} implements {sorted(impls)}, the registry has {sorted(kinds)}"


def test_the_type_lists_of_the_consumers_are_the_registrys() -> None:
    assert settings.INPUT_TYPES == INPUT_TYPES == tuple(WIRE_TYPES) == P.INPUT_TYPES
    assert settings.SAMPLE_STAMPED == SAMPLE_STAMPED
    assert messages.INPUT_MSG_TYPES == {k: w.ros_type for k, w in WIRE_TYPES.items()}
    assert set(bagio.FRAME_TYPES) | set(bagio.INT_FRAME_TYPES) == set(BY_ROS_TYPE)
    assert set(bagio.INT_FRAME_TYPES) == set(INTEGER_INPUT_TYPES.values())
    assert set(RAW_DTYPES) == set(INTEGER_INPUT_TYPES) == {w.input_type for w in WIRES if w.needs_calibration}
    for w in WIRES:
        assert wire_type(w.input_type) is w and wire_of_ros_type(w.ros_type) is w
        assert w.needs_calibration == (w.dtype.kind in "iu")
        assert (w.kind == IMAGE_ROW) == bool(w.encoding)


def test_an_entry_without_an_implementation_fails_naming_the_wire_type() -> None:
    with pytest.raises(WireTypeError, match="unknown input_type 'mono8'"):
        wire_type("mono8")
    with pytest.raises(WireTypeError, match="'std_msgs/msg/String' is not a glove input type"):
        wire_of_ros_type("std_msgs/msg/String")
    with pytest.raises(WireTypeError, match="kind 'compressed'"):
        WireType("jpeg", "sensor_msgs/msg/CompressedImage", "compressed", np.dtype(np.uint8), True, True)
    some = WIRES[0]
    with pytest.raises(WireTypeError, match=f"consumer X has no implementation for .* input_type {some.input_type} "
                                            f"[(]{some.ros_type}[)]"):
        implementation({}, some, "consumer X")
    # an image row of another encoding: each image-row implementation refuses it by name
    mono16 = WireType("mono16_image", "sensor_msgs/msg/Image", IMAGE_ROW, np.dtype(np.uint16), True, True, "16UC1")
    with pytest.raises(WireTypeError, match="mono16_image"):
        cdr.decode_glove_batch([], mono16)
    with pytest.raises(WireTypeError, match="mono16_image"):
        messages.decode_glove_message(messages.INPUT_MSG_CLASSES[WIRES[0].input_type](), mono16, 4)
    with pytest.raises(WireTypeError, match="mono16_image"):
        messages.glove_message(np.zeros(4, np.uint16), mono16)
    with pytest.raises(WireTypeError, match="mono16_image"):
        SimTaxels(mono16, GloveCalibration.load(config_path("calibration_example.yaml")))
