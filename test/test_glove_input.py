"""Raw integer gloves: the calibration file, counts -> model units, and the offline decoders (no ROS here).

Hand-made CDR messages per integer type (UInt8 / UInt16 / Int16 MultiArray) decode to the right
counts in the right order; the power law is inverted against hand-computed values; a bad
calibration (wrong length, negative gain, unknown key, ...) is refused naming the file and key path;
a bag of raw counts reads as calibrated frames and needs a calibration.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
import yaml
from test_bagio import TS, T, make_session, write_bag

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.resources import config_path
from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.data import cdr
from biview_touch_ros.data.bagio import CalibrationError, read_glove_streams
from biview_touch_ros.stream.calibration_lookup import offline_calibration
from biview_touch_ros.stream.glove_input import GloveCalibration, load_calibration
from biview_touch_ros.stream.wire_types import INTEGER_INPUT_TYPES

EXAMPLE = config_path("calibration_example.yaml")
A, B, CC = 0.7216, 0.5025, 0.0398
V_PER_COUNT = 3.3 / 4095
ELEM = {"std_msgs/msg/UInt8MultiArray": ("B", 1, np.uint8), "std_msgs/msg/UInt16MultiArray": ("H", 2, np.uint16),
        "std_msgs/msg/Int16MultiArray": ("h", 2, np.int16)}


def small(**changes) -> dict:
    """A 5-wire, 3-taxel linear calibration (identity ADC) as a plain mapping."""
    doc = {"name": "test", "wiring_width": 5, "num_taxels": 3, "index_map": [4, 0, 2],
           "adc": {"scale": 1.0, "offset": 0.0, "min_count": 0, "max_count": 1000},
           "linear": {"offset": 0.0, "gain": 1.0}, "saturation": None, "dead": []}
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(doc.get(key), dict):
            doc[key] = {**doc[key], **value}
        else:
            doc[key] = value
    return doc


def write(tmp_path: Path, doc: dict, name: str = "cal.yaml") -> Path:
    p = tmp_path / name
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    return p


def refused(tmp_path: Path, doc: dict, *needles: str) -> str:
    path = write(tmp_path, doc)
    with pytest.raises(ConfigError) as exc:
        GloveCalibration.load(path)
    msg = str(exc.value)
    assert str(path) in msg, msg
    for n in needles:
        assert n in msg, f"{n!r} not in: {msg}"
    return msg


# ----------------------------------------------------------------------------- the conversion


def test_example_is_the_published_power_law_on_a_12_bit_adc() -> None:
    cal = GloveCalibration.load(EXAMPLE)
    assert (cal.wiring_width, cal.num_taxels, cal.index_map, cal.model) == (290, 290, None, "power_law")
    assert cal.power_law.a == (A,) and cal.power_law.b == (B,) and cal.power_law.c == (CC,)
    assert cal.adc.max_count == 4095 and cal.adc.scale == pytest.approx(V_PER_COUNT)
    assert GloveCalibration.load("example") == cal  # the shipped short name
    assert cal.check_layout(HandLayout.default()) is cal


def test_power_law_inversion_against_hand_computed_values() -> None:
    cal = GloveCalibration.load(EXAMPLE)
    raw = np.zeros(290, np.uint16)
    raw[:6] = [0, 49, 50, 500, 1241, 4095]
    out = cal.apply(raw)
    assert out.dtype == np.float32 and out.shape == (290,)
    # F = ((U - c) / a) ** (1 / b), U = count * 3.3 / 4095 V; U <= c reads 0
    # count 49: U = 0.0394872 V < c -> 0; 50: U = 0.0402930 V -> (0.000493 / 0.7216) ** 1.99005 = 5.02e-7 N;
    # 500: 0.4029304 V -> 0.2549762 N; 1241: 1.0000733 V -> 1.7658825 N; 4095: 3.3 V -> 20.1084476 N
    hand = [0.0, 0.0, 5.0196e-7, 0.2549762, 1.7658825, 20.1084476]
    for i, (count, want) in enumerate(zip(raw[:6].tolist(), hand, strict=True)):
        u = count * V_PER_COUNT
        ref = ((u - CC) / A) ** (1 / B) if u > CC else 0.0
        assert float(out[i]) == pytest.approx(ref, rel=1e-5, abs=1e-9)
        assert float(out[i]) == pytest.approx(want, rel=1e-4, abs=1e-7), (count, float(out[i]))


def test_linear_model_scale_offset_and_wiring_order(tmp_path: Path) -> None:
    cal = GloveCalibration.from_dict(small(adc={"scale": 0.5, "offset": 1.0},
                                           linear={"offset": [1.0, 2.0, 3.0], "gain": 4.0}), "test")
    raw = np.array([10, 20, 30, 40, 50], np.uint16)  # canonical taxels <- wires 4, 0, 2
    u = 1.0 + 0.5 * np.array([50, 10, 30])
    np.testing.assert_allclose(cal.apply(raw), (u - [1.0, 2.0, 3.0]) * 4.0, rtol=1e-6)
    batch = np.stack([raw, raw[::-1]])
    out = cal.apply(batch)
    assert out.shape == (2, 3)
    np.testing.assert_allclose(out[1], (1.0 + 0.5 * np.array([10, 50, 30]) - [1.0, 2.0, 3.0]) * 4.0, rtol=1e-6)
    with pytest.raises(ValueError, match="wiring_width"):
        cal.apply(raw[:4])
    with pytest.raises(ValueError, match="integer"):
        cal.apply(raw.astype(np.float32))


def test_saturation_is_clamped_and_counted_and_dead_taxels_read_zero() -> None:
    cal = GloveCalibration.from_dict(small(saturation=[900, 500, 900], dead=[2]), "test")
    raw = np.array([[600, 0, 950, 0, 950],    # taxels: 950 -> 900 (sat), 600 -> 500 (sat), dead
                    [100, 0, 950, 0, 899]])   # 899 < 900, 100 < 500: none saturated (the dead one not counted)
    out, sat = cal.apply_counted(raw)
    np.testing.assert_array_equal(out, [[900, 500, 0], [899, 100, 0]])
    np.testing.assert_array_equal(sat, [2, 0])
    single, n = cal.apply_counted(raw[0])
    assert n == 2 and single.shape == (3,)
    # no saturation key: the ADC's top count saturates
    top = GloveCalibration.from_dict(small(), "test")
    assert top.apply_counted(np.array([1000, 0, 0, 0, 1000]))[1] == 2


def test_to_raw_inverts_apply_up_to_quantization_and_saturates() -> None:
    cal = GloveCalibration.load(EXAMPLE)
    units = np.linspace(0.0, 19.0, 290)[None, :].repeat(3, axis=0)
    counts = cal.to_raw(units)
    assert counts.shape == (3, 290) and counts.dtype == np.int64
    back = cal.apply(counts.astype(np.uint16))
    # half a count of U around each reading, through dF/dU = F / (b (U - c))
    u = A * units ** B + CC
    tol = 0.5 * V_PER_COUNT * np.where(units > 0, units / (B * np.maximum(u - CC, 1e-12)), 1e-3) + 1e-6
    assert np.all(np.abs(back - units) <= tol * 1.01)
    assert cal.to_raw(np.full(290, 1e6)).max() == 4095  # saturates at the ADC's top count
    zero = cal.to_raw(np.full(290, -1.0))  # a negative reading is 0: U = c, round(0.0398 V / (3.3 V / 4095)) = 49
    assert zero.min() == zero.max() == 49 and not cal.apply(zero).any()
    # wiring channels no taxel maps to read min_count; the rest land in wiring order
    lin = GloveCalibration.from_dict(small(adc={"min_count": 7}), "test")
    np.testing.assert_array_equal(lin.to_raw(np.array([50.0, 10.0, 30.0])), [10, 7, 30, 7, 50])
    with pytest.raises(ValueError, match="finite"):
        lin.to_raw(np.array([np.nan, 0.0, 0.0]))


# ----------------------------------------------------------------------------- bad files


@pytest.mark.parametrize(("changes", "needles"), [
    ({"power_law": {"a": [0.7, 0.7], "b": 0.5, "c": 0.0}, "linear": None},
     ("power_law.a", "expected one number (every taxel) or a list of 3 (num_taxels), got 2 entries")),
    ({"linear": {"offset": 0.0, "gain": -1.5}}, ("linear.gain", "-1.5", "out of bounds", "(0, inf)")),
    ({"linear": {"offset": 0.0, "gain": [1.0, -2.0, 1.0]}}, ("linear.gain[1]", "-2.0", "out of bounds")),
    ({"adc": {"bogus": 1}}, ("adc", "unknown key", "bogus")),
    ({"calibrate_harder": True}, ("unknown key", "calibrate_harder")),
    ({"index_map": [4, 0]}, ("index_map", "expected 3 entries")),
    ({"index_map": [4, 5, 0]}, ("index_map[1]", "wiring index 5 out of range", "[0, 5)")),
    ({"index_map": [4, 4, 0]}, ("index_map[1]", "repeated")),
    ({"index_map": None}, ("index_map", "wiring_width == num_taxels")),
    ({"power_law": {"a": 1.0, "b": 1.0, "c": 0.0}}, ("linear", "both are given")),
    ({"linear": None}, ("linear", "neither is given")),
    ({"power_law": {"a": 1.0, "b": 0.0, "c": 0.0}, "linear": None}, ("power_law.b", "out of bounds")),
    ({"saturation": 1001}, ("saturation", "outside the ADC range", "(0, 1000]")),
    ({"saturation": "full"}, ("saturation", "expected a number (every taxel) or a list", "'full'")),
    ({"dead": [1, 3]}, ("dead[1]", "taxel 3 out of range")),
    ({"adc": {"min_count": 1000}}, ("adc.max_count", "not above adc.min_count")),
    ({"adc": {"scale": 0.0}}, ("adc.scale", "out of bounds")),
    ({"wiring_width": "five"}, ("wiring_width", "expected an integer")),
])
def test_bad_calibration_is_refused_naming_file_and_key_path(tmp_path: Path, changes: dict, needles) -> None:
    refused(tmp_path, small(**changes), *needles)


def test_calibration_round_trips_and_loads_once_for_the_node(tmp_path: Path) -> None:
    cal = GloveCalibration.from_dict(small(linear={"offset": [0.0, 1.0, 2.0]}, saturation=900), "test")
    assert GloveCalibration.from_dict(cal.to_dict(), "again") == cal
    assert cal.saturation == (900,) and cal.linear.offset == (0.0, 1.0, 2.0)
    with pytest.raises(ConfigError, match="calibration_path") as exc:
        load_calibration("", input_type="uint16_multiarray")
    assert "uint16_multiarray" in str(exc.value)
    assert load_calibration("", input_type="image") is None
    with pytest.raises(ConfigError, match="calibration_path: .*not found"):
        load_calibration(tmp_path / "missing.yaml", input_type="uint16_multiarray")
    with pytest.raises(ConfigError, match=r"count range \[0, 4095\] does not fit input_type uint8_multiarray"):
        load_calibration(EXAMPLE, input_type="uint8_multiarray")
    assert load_calibration(EXAMPLE, input_type="uint16_multiarray").num_taxels == 290
    int16 = write(tmp_path, small(adc={"min_count": -2048, "max_count": 2047}, linear={"offset": -2048.0}))
    assert load_calibration(int16, input_type="int16_multiarray").apply(np.array([0, 0, 0, 0, -2048]))[0] == 0.0


def test_layout_fit_and_the_layout_files_index_map(tmp_path: Path) -> None:
    layout = HandLayout.default()
    cal = GloveCalibration.from_dict(small(), "cal.yaml")
    with pytest.raises(ConfigError, match="num_taxels: 3 does not fit the hand layout"):
        cal.check_layout(layout)
    C = layout.num_taxels
    order = np.random.default_rng(0).permutation(C).tolist()
    doc = yaml.safe_load(Path(layout.source).read_text())
    doc["index_map"] = order
    (tmp_path / "wired_layout.yaml").write_text(yaml.safe_dump(doc))
    wired = HandLayout.from_file(tmp_path / "wired_layout.yaml")
    base = GloveCalibration.load(EXAMPLE)
    bound = base.check_layout(wired)
    assert bound.index_map == tuple(order)
    raw = np.arange(C, dtype=np.uint16) * 10
    np.testing.assert_allclose(bound.apply(raw), base.apply(raw[order]), rtol=1e-6)
    same = base.replace(index_map=order)
    assert same.check_layout(wired) is same
    other = base.replace(index_map=order[::-1])
    with pytest.raises(ConfigError, match="differs from the index_map of the hand layout"):
        other.check_layout(wired)


def test_offline_calibration_option_then_node_parameters(tmp_path: Path) -> None:
    assert offline_calibration(None) is None  # the shipped node.yaml names none
    node = yaml.safe_load(config_path("node.yaml").read_text())
    node["inference_node"]["ros__parameters"]["calibration_path"] = str(EXAMPLE)
    (tmp_path / "node.yaml").write_text(yaml.safe_dump(node))
    assert offline_calibration(None, tmp_path / "node.yaml").source == str(EXAMPLE)
    bad = write(tmp_path, small(linear={"gain": -1.0}), "bad.yaml")
    with pytest.raises(ConfigError, match="--calibration: .*bad.yaml: linear.gain"):
        offline_calibration(bad, tmp_path / "node.yaml")


# ----------------------------------------------------------------------------- offline decoding


def hand_cdr(msgtype: str, values: list[int], *, data_offset: int = 0, big_endian: bool = False,
             dims: int = 1) -> bytes:
    """One integer MultiArray serialized by hand (plain CDR: dims, data_offset, length, aligned data)."""
    code, size, _ = ELEM[msgtype]
    e = ">" if big_endian else "<"
    out = bytearray(b"\x00\x00\x00\x00" if big_endian else b"\x00\x01\x00\x00")

    def u32(v: int) -> None:
        while (len(out) - 4) % 4:
            out.append(0)
        out.extend(struct.pack(e + "I", v))

    u32(dims)
    for _ in range(dims):
        label = b"taxels\x00"
        u32(len(label))
        out.extend(label)
        u32(len(values))
        u32(len(values))
    u32(data_offset)
    u32(len(values))
    while (len(out) - 4) % size:
        out.append(0)
    out.extend(struct.pack(e + code * len(values), *values))
    return bytes(out)


@pytest.mark.parametrize("msgtype", sorted(ELEM))
def test_each_integer_type_decodes_counts_in_order_with_the_right_scale(msgtype: str) -> None:
    _, _, dtype = ELEM[msgtype]
    top = int(np.iinfo(dtype).max)
    vals = [[0, 1, 2, 3, top], [top, 7, 0, 5, 1]]
    if dtype == np.int16:
        vals[1][2] = -300
    payloads = [hand_cdr(msgtype, vals[0]), hand_cdr(msgtype, vals[1], big_endian=True, dims=0),
                hand_cdr(msgtype, [9, *vals[0]], data_offset=1)]
    d = cdr.decode_int_multiarray_batch(payloads, msgtype, width=5)
    assert not d.bad and d.stamps is None and d.values.dtype == dtype
    np.testing.assert_array_equal(d.values, [vals[0], vals[1], vals[0]])
    # the typestore's serialization decodes alike
    ref = TS.serialize_cdr(T[msgtype](layout=T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0),
                                      data=np.asarray(vals[1], dtype)), msgtype)
    np.testing.assert_array_equal(cdr.decode_int_multiarray_batch([ref], msgtype, width=5).values[0], vals[1])
    # scale and order through a calibration: wires 4, 0, 2 -> canonical 0, 1, 2; U = 0.5 + 2 * count
    lo = int(np.iinfo(dtype).min)
    cal = GloveCalibration.from_dict(small(adc={"scale": 2.0, "offset": 0.5, "min_count": lo, "max_count": top}),
                                     "test")
    cal.check_input_type(INTEGER_MSG[msgtype])
    out = cal.apply(d.values)
    want = 0.5 + 2.0 * np.asarray(vals, np.float64)[:, [4, 0, 2]]
    np.testing.assert_allclose(out[:2], want, rtol=1e-6)


INTEGER_MSG = {v: k for k, v in INTEGER_INPUT_TYPES.items()}


@pytest.mark.parametrize("msgtype", sorted(ELEM))
def test_malformed_integer_messages_are_reported_with_their_reason(msgtype: str) -> None:
    good = hand_cdr(msgtype, [1, 2, 3, 4, 5])
    payloads = [good, hand_cdr(msgtype, [1, 2, 3, 4]), good[:-3], b"\x07\x07\x00\x00" + good[4:],
                hand_cdr(msgtype, [1, 2, 3, 4, 5], data_offset=9), good]
    d = cdr.decode_int_multiarray_batch(payloads, msgtype, width=5)
    assert {i: e.drop_reason for i, e in d.bad.items()} == {1: "wrong_width", 2: "truncated", 3: "undecodable",
                                                          4: "wrong_width"}
    assert "wiring_width" in str(d.bad[1])
    np.testing.assert_array_equal(d.values[[0, 5]], [[1, 2, 3, 4, 5]] * 2)
    assert not d.values[1:5].any()
    with pytest.raises(ValueError, match="decodes"):
        cdr.decode_int_multiarray_batch([good], "std_msgs/msg/Float32MultiArray")


def raw_bag(path: Path, counts: dict[str, np.ndarray], stamps: np.ndarray, msgtype: str) -> Path:
    L = T["std_msgs/msg/MultiArrayLayout"]
    msgs = []
    for side, arr in counts.items():
        for i, st in enumerate(stamps.tolist()):
            msgs.append((f"/glove/{side}/taxels", msgtype, st + 1_000_000 * (side == "right"),
                         T[msgtype](layout=L(dim=[], data_offset=0), data=np.asarray(arr[i]))))
    return write_bag(path, msgs)


def test_a_raw_bag_reads_as_calibrated_frames_and_needs_a_calibration(tmp_path: Path) -> None:
    s = make_session(40, seed=3)
    cal = GloveCalibration.load(EXAMPLE)
    counts = {"left": cal.to_raw(s.left * 4.0).astype(np.uint16), "right": cal.to_raw(s.right * 4.0).astype(np.uint16)}
    counts["left"][5, :3] = 4095  # three saturated readings
    bag = raw_bag(tmp_path / "raw", counts, s.stamps, "std_msgs/msg/UInt16MultiArray")
    with pytest.raises(CalibrationError) as exc:
        read_glove_streams(bag, num_taxels=290)
    msg = str(exc.value)
    assert "/glove/left/taxels" in msg and "--calibration FILE" in msg and "UInt16MultiArray" in msg
    g = read_glove_streams(bag, num_taxels=290, calibration=cal)
    for side in ("left", "right"):
        st = getattr(g, side)
        assert st.stamp_source == "log_time" and st.values.dtype == np.float32 and st.values.shape == (40, 290)
        np.testing.assert_allclose(st.values, cal.apply(counts[side]), rtol=1e-6)
    assert g.left.saturated == 3 and g.right.saturated == 0
    assert g.stats()["left"]["saturated_readings"] == 3 and g.stats()["left"]["calibration"] == str(EXAMPLE)
    with pytest.raises(CalibrationError, match="does not fit topic /glove/left/taxels uint8_multiarray"):
        read_glove_streams(raw_bag(tmp_path / "raw8", {k: v.clip(0, 255).astype(np.uint8) for k, v in counts.items()},
                                   s.stamps, "std_msgs/msg/UInt8MultiArray"), num_taxels=290, calibration=cal)


def test_wrong_width_raw_frames_are_dropped_and_counted(tmp_path: Path) -> None:
    s = make_session(20, seed=4)
    cal = GloveCalibration.load(EXAMPLE)
    L = T["std_msgs/msg/MultiArrayLayout"]
    left, right = cal.to_raw(s.left).astype(np.uint16), cal.to_raw(s.right).astype(np.uint16)
    msgs = []
    for i, st in enumerate(s.stamps.tolist()):
        lrow = left[i][:289] if i == 7 else left[i]
        msgs.append(("/glove/left/taxels", "std_msgs/msg/UInt16MultiArray", st,
                     T["std_msgs/msg/UInt16MultiArray"](layout=L(dim=[], data_offset=0), data=lrow)))
        msgs.append(("/glove/right/taxels", "std_msgs/msg/UInt16MultiArray", st + 1,
                     T["std_msgs/msg/UInt16MultiArray"](layout=L(dim=[], data_offset=0), data=right[i])))
    g = read_glove_streams(write_bag(tmp_path / "bag", msgs), num_taxels=290, calibration=cal)
    assert g.drops.as_dict() == {"/glove/left/taxels": {"wrong_width": 1}}
    assert len(g.left) == 19 and g.left.dropped_index.tolist() == [7]
    assert "wiring_width W of the calibration" in g.drop_examples()["/glove/left/taxels"]["wrong_width"]
