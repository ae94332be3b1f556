"""The ROS adapters without DDS: message conversion, markers, parameter specs, diagnostics meters, worker threads."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticStatus

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.ros import params as P
from biview_touch_ros.ros.diagnostics import (
    DropWindow,
    FaultLimits,
    FaultMonitor,
    KeyedThrottle,
    NodeHealth,
    RateMeter,
    SampleStats,
    Stall,
    StallTimer,
    WindowedCounts,
    build_diagnostics,
    diagnostics_to_dict,
)
from biview_touch_ros.ros.markers import HandMarkers, HandSummary, MarkerStyle, intensity_colours
from biview_touch_ros.ros.messages import (
    STATUS_NAMES,
    FrameError,
    frame_to_image,
    frame_to_multiarray,
    image_stamp_ns,
    image_to_frame,
    int_multiarray_to_raw,
    joint_state_names,
    joint_state_to_dict,
    multiarray_to_frame,
    ns_to_stamp,
    prediction_to_joint_state,
    raw_to_int_multiarray,
    stamp_to_ns,
    type_mismatches,
    type_mismatches_by_type,
)
from biview_touch_ros.ros.worker import InferenceWorker, LatestSlot, ModelLoader

C = 290


# ----------------------------------------------------------------------------- messages


def test_image_round_trip_and_big_endian() -> None:
    f = np.linspace(0, 1, C, dtype=np.float32)
    msg = frame_to_image(f, 1_234_567_890_123, "left_glove")
    assert (msg.height, msg.width, msg.step, msg.encoding) == (1, C, 4 * C, "32FC1")
    assert stamp_to_ns(msg.header.stamp) == 1_234_567_890_123
    np.testing.assert_array_equal(image_to_frame(msg, C), f)
    msg.is_bigendian = 1
    msg.data = f.astype(">f4").tobytes()
    np.testing.assert_array_equal(image_to_frame(msg, C), f)


@pytest.mark.parametrize(("edit", "reason", "text"), [
    (lambda m: setattr(m, "encoding", "mono8"), "wrong_encoding", "'mono8', expected '32FC1'"),
    (lambda m: setattr(m, "height", 2), "wrong_shape", "expected 1x290"),
    (lambda m: setattr(m, "width", 289), "wrong_width", "width is 289 taxels, expected 290"),
    (lambda m: setattr(m, "data", bytes(100)), "truncated", "100 data bytes"),
])
def test_image_errors_name_the_reason(edit, reason: str, text: str) -> None:
    msg = frame_to_image(np.zeros(C, np.float32), 1, "x")
    edit(msg)
    with pytest.raises(FrameError, match=text) as info:
        image_to_frame(msg, C, "left/taxels")
    assert info.value.reason == reason and "left/taxels" in str(info.value)


def test_non_finite_and_multiarray() -> None:
    f = np.zeros(C, np.float32)
    f[7] = np.nan
    with pytest.raises(FrameError, match="first at taxel 7") as info:
        image_to_frame(frame_to_image(f, 1, "x"), C)
    assert info.value.reason == "non_finite"
    g = np.arange(C, dtype=np.float32)
    np.testing.assert_array_equal(multiarray_to_frame(frame_to_multiarray(g), C), g)
    with pytest.raises(FrameError, match="holds 289 values") as info:
        multiarray_to_frame(frame_to_multiarray(g[:-1]), C)
    assert info.value.reason == "wrong_width"


@pytest.mark.parametrize(("input_type", "dtype"), [("uint8_multiarray", np.uint8), ("uint16_multiarray", np.uint16),
                                                    ("int16_multiarray", np.int16)])
def test_raw_integer_messages_decode_in_wiring_order_then_calibrate(input_type: str, dtype: type) -> None:
    from rclpy.serialization import deserialize_message, serialize_message
    from std_msgs.msg import Int16MultiArray, UInt8MultiArray, UInt16MultiArray

    from biview_touch_ros.ros.messages import INPUT_MSG_CLASSES, INPUT_MSG_TYPES
    from biview_touch_ros.stream.glove_input import INTEGER_INPUT_TYPES, GloveCalibration

    cls = {"uint8_multiarray": UInt8MultiArray, "uint16_multiarray": UInt16MultiArray,
           "int16_multiarray": Int16MultiArray}[input_type]
    assert INPUT_MSG_CLASSES[input_type] is cls and INPUT_MSG_TYPES[input_type] == INTEGER_INPUT_TYPES[input_type]
    info = np.iinfo(dtype)
    wires = [3, int(info.max), 0, 17, int(info.min) if info.min < 0 else 1]
    msg = cls()  # hand-made: five counts behind one junk value skipped by data_offset
    msg.layout.data_offset = 1
    msg.data = [9, *wires] if input_type != "uint8_multiarray" else bytes([9, *wires])
    got = deserialize_message(serialize_message(msg), cls)
    raw = int_multiarray_to_raw(got, 5, "left/taxels")
    assert raw.dtype == dtype
    np.testing.assert_array_equal(raw, wires)
    cal = GloveCalibration.from_dict({
        "wiring_width": 5, "num_taxels": 3, "index_map": [1, 3, 0],
        "adc": {"scale": 0.5, "offset": 2.0, "min_count": int(info.min), "max_count": int(info.max)},
        "linear": {"offset": 2.0, "gain": [1.0, 2.0, 4.0]}, "saturation": None, "dead": []}, "test")
    frame, saturated = cal.apply_counted(raw)
    np.testing.assert_allclose(frame, [0.5 * info.max * 1.0, 0.5 * 17 * 2.0, 0.5 * 3 * 4.0], rtol=1e-6)
    assert saturated == 1  # the top count
    np.testing.assert_array_equal(int_multiarray_to_raw(raw_to_int_multiarray(raw, input_type), 5), wires)
    with pytest.raises(FrameError, match="holds 4 counts after data_offset 1, expected 5") as err:
        int_multiarray_to_raw(_offset(cls, [9, *wires[:4]]), 5, "x")
    assert err.value.reason == "wrong_width"
    bad = _offset(cls, [1, 2])
    bad.layout.data_offset = 3
    with pytest.raises(FrameError, match="data_offset 3 exceeds") as err:
        int_multiarray_to_raw(bad, 5)
    assert err.value.reason == "wrong_width"
    with pytest.raises(FrameError) as err:
        int_multiarray_to_raw(frame_to_multiarray(np.zeros(5, np.float32)), 5)
    assert err.value.reason == "undecodable"
    with pytest.raises(ValueError, match="do not fit"):
        raw_to_int_multiarray(np.array([int(info.max) + 1]), input_type)


def _offset(cls: type, values: list[int]):
    msg = cls()
    msg.layout.data_offset = 1
    msg.data = bytes(values) if cls.__name__ == "UInt8MultiArray" else values
    return msg


def test_negative_image_stamp_is_a_bad_stamp_and_type_mismatches_are_named() -> None:
    msg = frame_to_image(np.zeros(C, np.float32), 5, "x")
    assert image_stamp_ns(msg) == 5
    msg.header.stamp.sec = -3
    with pytest.raises(FrameError, match="negative") as info:
        image_stamp_ns(msg, "left/taxels")
    assert info.value.reason == "bad_stamp"

    class Info:
        def __init__(self, kind: str, node: str, ns: str = "/") -> None:
            self.topic_type, self.node_name, self.node_namespace = kind, node, ns

    pubs = [Info("sensor_msgs/msg/Image", "glove"), Info("std_msgs/msg/Float32MultiArray", "probe", "/lab"),
            Info("std_msgs/msg/Float32MultiArray", "probe", "/lab")]
    assert type_mismatches("sensor_msgs/msg/Image", pubs) == [
        "std_msgs/msg/Float32MultiArray from /lab/probe (expected sensor_msgs/msg/Image)"]
    assert type_mismatches("sensor_msgs/msg/Image", pubs[:1]) == []
    assert type_mismatches_by_type("sensor_msgs/msg/Image", [*pubs, Info("std_msgs/msg/String", "talk")]) == {
        "std_msgs/msg/Float32MultiArray": [
            "std_msgs/msg/Float32MultiArray from /lab/probe (expected sensor_msgs/msg/Image)"],
        "std_msgs/msg/String": ["std_msgs/msg/String from /talk (expected sensor_msgs/msg/Image)"]}


def test_prediction_message_names_values_stamp() -> None:
    names = joint_state_names(["a", "b"])
    assert names == ["a", "b", *STATUS_NAMES]
    msg = prediction_to_joint_state(names, np.array([0.25, 0.5]), 5_000_000_001, stale=(False, True))
    assert stamp_to_ns(msg.header.stamp) == 5_000_000_001
    assert joint_state_to_dict(msg) == {"a": 0.25, "b": 0.5, "status/left_stale": 0.0, "status/right_stale": 1.0}
    with pytest.raises(ValueError, match="3 names for 2 values"):
        prediction_to_joint_state(["a", "b", "c"], np.array([1.0, 2.0]), 0)
    with pytest.raises(ValueError, match="negative"):
        ns_to_stamp(-1)


def test_markers_show_both_hands_region_intensity_and_phase() -> None:
    layout = HandLayout.default()
    style = MarkerStyle("hands", 0.25, 1.0, 0.006, 0.02, 0.02)
    m = HandMarkers(layout, style)
    frame = np.zeros(C, np.float32)
    frame[layout.taxels_of_region(0)] = 1.0  # thumb fully loaded
    arr = m.build(7, {"left": frame, "right": np.zeros(C, np.float32)},
                  {"left": HandSummary("loading", 0.8, 0.9), "right": HandSummary("no_contact", 0.7, 0.1)})
    assert [(k.ns, k.id) for k in arr.markers] == [("left", 0), ("left", 1), ("left", 2),
                                                   ("right", 0), ("right", 1), ("right", 2)]
    regions = arr.markers[1]
    assert len(regions.points) == layout.num_regions
    assert regions.colors[0].r == pytest.approx(intensity_colours(np.array([1.0]))[0, 0])
    assert regions.colors[1].r == pytest.approx(intensity_colours(np.array([0.0]))[0, 0])
    assert arr.markers[2].text == "left: loading 0.80 | contact 0.90"
    # hands drawn spacing/2 either side of 0; the left one mirrored back, so the thumbs face each other
    thumb_x = float(layout.region_centroids[0][0])
    assert thumb_x < 0  # canonical layout: thumb towards -x for both hands
    assert arr.markers[1].points[0].x == pytest.approx(-0.125 - thumb_x)
    assert arr.markers[4].points[0].x == pytest.approx(0.125 + thumb_x)
    with pytest.raises(ValueError, match="hand_spacing_m must be > 0"):
        MarkerStyle("hands", 0.0, 1.0, 0.006, 0.02, 0.02)


# ----------------------------------------------------------------------------- parameters


def test_node_yaml_defaults_cover_every_spec() -> None:
    inf = P.load_defaults(P.INFERENCE_NODE)
    sim = P.load_defaults(P.GLOVE_SIM_NODE)
    assert set(inf) == {s.name for s in P.INFERENCE_SPECS} and inf["sync.slop_ms"] == 8.0
    assert set(sim) == {s.name for s in P.GLOVE_SIM_SPECS}


def test_load_defaults_rejects_unknown_missing_and_bad_values(tmp_path: Path) -> None:
    doc = yaml.safe_load(Path(P.config_path(P.NODE_CONFIG)).read_text())
    doc["inference_node"]["ros__parameters"]["bogus"] = 1
    bad = tmp_path / "node.yaml"
    bad.write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError, match=r"inference_node.ros__parameters: unknown key\(s\) \['bogus'\]"):
        P.load_defaults(P.INFERENCE_NODE, bad)
    del doc["inference_node"]["ros__parameters"]["bogus"]
    doc["inference_node"]["ros__parameters"]["stride"] = 0
    bad.write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError, match=r"ros__parameters.stride: value 0 out of bounds, expected a value in \[1, "):
        P.load_defaults(P.INFERENCE_NODE, bad)
    del doc["inference_node"]["ros__parameters"]["stride"]
    bad.write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError, match=r"inference_node.ros__parameters.stride: missing required key"):
        P.load_defaults(P.INFERENCE_NODE, bad)


def test_check_value_rules() -> None:
    specs = P.spec_table(P.INFERENCE_SPECS)
    assert P.check_value(specs["stride"], 5) is None
    assert P.check_value(specs["stride"], True) == "stride: expected an integer in [1, 100000], got True"
    assert P.check_value(specs["dtype"], "float16") == "dtype: expected one of ['float32', 'bfloat16'], got 'float16'"
    assert P.check_value(specs["stale.timeout_s"], 0.0) == (
        "stale.timeout_s: value 0.0 out of bounds, expected a value in (0, inf)")
    assert P.check_value(specs["device"], "tpu") == (
        r"device: expected a string matching 'cpu|cuda(:\\d+)?|mps', got 'tpu'")
    assert P.check_value(specs["device"], "cuda:1") is None
    assert "model_path: file not found" in P.check_value(specs["model_path"], "/no/such.pt")
    assert P.check_value(specs["model_path"], "") is None
    d = specs["stride"].descriptor()
    assert d.integer_range[0].from_value == 1 and not d.read_only
    assert specs["window"].descriptor().read_only


def test_node_replay_and_window_cache_build_one_stream_settings_from_node_yaml(ros_domain_id: int) -> None:
    """The StreamSettings each of them builds its StreamPipeline with, from the shipped config/node.yaml."""
    import rclpy
    from rclpy.context import Context

    from biview_touch_ros.data.cache_writer import session_pipeline
    from biview_touch_ros.data.windows_config import load_windows_config
    from biview_touch_ros.ros.inference_node import InferenceNode
    from biview_touch_ros.stream.settings import StreamSettings

    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros_domain_id)
    try:
        node = InferenceNode(context=ctx)
        try:
            live = node.stream_settings()
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    replay = StreamSettings.from_node_config()  # what `biview-touch replay` runs with (no overrides)
    cache = load_windows_config().stream  # the window cache: node.yaml's, with windows.yaml's T and stride
    assert live == replay
    assert cache == replay.replace(stride=load_windows_config().stride)
    assert load_windows_config(stride=live.stride).stream == live
    assert (live.slop_ns, live.regression_tolerance_ns, live.stale_gap_ns) == (8_000_000, 500_000_000, 500_000_000)
    pipe = session_pipeline(load_windows_config(), 290, frames=1000)  # offline: the queue bound is lifted
    assert (pipe.window, pipe.stride, pipe.sync.slop_ns, pipe.sync.regression_tolerance_ns) == (
        cache.window, cache.stride, cache.slop_ns, cache.regression_tolerance_ns)
    assert pipe.sync.queue_size == 1000


# ----------------------------------------------------------------------------- diagnostics


def test_rate_meter_and_sample_stats_are_bounded() -> None:
    r = RateMeter(window_s=1.0, max_events=100)
    for i in range(1000):
        r.tick(10.0 + i * 0.001)
    assert r.rate(11.0) == pytest.approx(100.0)  # bounded memory: only the last 100 events are kept
    assert r.rate(100.0) == 0.0
    s = SampleStats(10)
    assert all(np.isnan(s.percentiles(50, 99)))
    for v in range(100):
        s.add(float(v))
    assert s.count == 100 and s.percentiles(0, 100) == (90.0, 99.0)


def _health(**kw) -> NodeHealth:
    base = dict(node_name="n", stamp_ns=1, nominal_rate_hz=60.0, min_rate_fraction=0.5,
                rates_hz={"left": 60.0, "right": 59.0}, received={"left": 5, "right": 5},
                frame_drops={"left": {"wrong_width": 2}, "right": {"wrong_width": 0}},
                sync={"pairs": 3, "resets": 0, "dropped": {"left": {"unmatched": 1}, "right": {}},
                      "queued": {"left": 0, "right": 1}},
                buffer_fill={"left": 30, "right": 30}, window=60, stride=5, model_id="m", inferences=4,
                slot_dropped=1, discarded_after_reset=0, inference_failures=0, inference_ms=(1.0, 2.0),
                latency_ms=(3.0, 4.0), stale={"left": False, "right": False},
                waiting={"left": False, "right": False}, since_last_frame_s={"left": 0.01, "right": None},
                stale_policy="stop", pipeline_resets=0, last_reset_reason="", last_reload="loaded m",
                reload_failed=False)
    base.update(kw)
    return NodeHealth(**base)


def test_diagnostics_levels_and_values() -> None:
    d = diagnostics_to_dict(build_diagnostics(_health()))
    assert {k: v["level"] for k, v in d.items()} == {"n: inputs": 0, "n: sync": 0, "n: inference": 0,
                                                     "n: staleness": 0}
    assert d["n: inputs"]["left.dropped.wrong_width"] == "2" and d["n: sync"]["left.dropped.unmatched"] == "1"
    assert d["n: inference"]["buffer_fill.left"] == "30/60" and d["n: inference"]["latency_ms.p99"] == "4.000"
    d = diagnostics_to_dict(build_diagnostics(_health(stale={"left": False, "right": True}, model_id=None,
                                                      rates_hz={"left": 10.0, "right": 59.0})))
    assert d["n: staleness"]["level"] == DiagnosticStatus.WARN[0] and "right" in d["n: staleness"]["message"]
    assert d["n: inference"]["level"] == DiagnosticStatus.ERROR[0]
    assert d["n: inputs"]["level"] == 1 and "left 10.0 Hz" in d["n: inputs"]["message"]


def test_windowed_counts_stall_timer_and_keyed_throttle() -> None:
    w = WindowedCounts(window_s=1.0)
    assert w.delta() == ({}, 0.0)
    for i in range(31):  # 3 s at 10 Hz; counter "a" grows 5 per sample
        w.sample(i * 0.1, {"a": 5 * i, "b": 7})
    delta, span = w.delta()
    assert delta == {"a": 50, "b": 0} and span == pytest.approx(1.0)
    w.sample(3.1, {"a": 3, "b": 7})  # a counter that restarted counts from 0
    assert w.delta()[0]["a"] == 3
    for i in range(1000):  # dense samples replace the newest one: memory stays bounded
        w.sample(4.0 + i * 1e-4, {"a": i})
    assert len(w._samples) <= 256

    t = StallTimer(idle_s=0.5)
    assert t.stall(0.0) is None
    t.feed(1.0, "left")
    t.feed(1.2, "right")
    t.feed(1.4, "left")
    assert t.stall(1.5) == (pytest.approx(0.5), {"left": 2, "right": 1})
    t.done(1.6)
    assert t.stall(1.7) is None
    t.feed(2.0, "left")
    assert t.stall(2.6) is None  # the inputs paused: staleness, not a stall
    t.feed(3.0, "left")  # a new episode starts after the pause
    assert t.stall(3.1) == (pytest.approx(0.1), {"left": 1})

    th = KeyedThrottle(period_s=5.0)
    assert th.allow(("left", "wrong_width"), 0.0) == 0
    assert th.allow(("left", "non_finite"), 0.1) == 0  # another reason is not throttled by the first
    assert th.allow(("left", "wrong_width"), 1.0) is None and th.allow(("left", "wrong_width"), 2.0) is None
    assert th.allow(("left", "wrong_width"), 5.5) == 2  # the next message says how many were held back


def test_fault_monitor_stalls_and_drop_fractions() -> None:
    lim = FaultLimits(stall_warn_s=0.5, stall_error_s=2.0, drop_window_s=1.0, drop_fraction_warn=0.1,
                      drop_error_after_s=3.0)
    m = FaultMonitor(lim, active_s=0.5, now=0.0)
    drops = {"left": {"duplicate": 0}, "right": {"duplicate": 0}}
    sync = {"received": {"left": 0, "right": 0}, "dropped": {"left": {"unmatched": 0, "reset": 0}, "right": {}}}
    for i in range(1, 41):  # 2 s at 20 Hz per glove; left frames all duplicates, nothing pairs
        t = i * 0.05
        m.received("left", t)
        m.received("right", t)
        drops["left"]["duplicate"] = i
        sync["received"]["right"] = i
        sync["dropped"]["left"]["reset"] = i  # reset drops do not count towards the fraction
        m.sample(t, {"left": i, "right": i}, drops, sync)
    fw = m.frame_window["left"]
    assert fw.fraction == pytest.approx(1.0) and fw.dropped == {"duplicate": 20} and fw.offered == 20
    assert fw.high_for_s == pytest.approx(1.9)  # high since the second sample (the first has no window yet)
    assert m.frame_window["right"] == DropWindow(pytest.approx(1.0), 20, {}, 0.0)
    assert m.sync_window["left"].total == 0
    pair, pred = m.stalls(2.0, fill_s=1.0, window_pairs=65)
    assert pair is not None and pair.age_s == pytest.approx(1.95) and pair.frames == {"left": 39, "right": 40}
    assert pred is not None and pred.excess_s == pytest.approx(0.95) and not pred.pairs_overdue
    m.paired(2.0, 70)  # pairs form but no prediction: overdue without the fill allowance
    pair, pred = m.stalls(2.0, fill_s=1.0, window_pairs=65)
    assert pair is None and pred.pairs_overdue and pred.excess_s == pytest.approx(1.95)
    m.published(2.1)
    assert m.stalls(2.1, 1.0, 65) == (None, None)
    m.received("left", 2.6)  # one glove only (the right one silent for 0.6 s): no pair is due, no stall
    assert m.stalls(2.7, 1.0, 65) == (None, None)
    assert m.sending(2.7) == {"left": True, "right": False}


def test_diagnostics_faults_levels_and_messages() -> None:
    lim = FaultLimits(stall_warn_s=0.5, stall_error_s=2.0, drop_window_s=1.0, drop_fraction_warn=0.1,
                      drop_error_after_s=3.0)
    half = DropWindow(1.0, 60, {"wrong_width": 30}, 0.8)
    d = diagnostics_to_dict(build_diagnostics(_health(
        limits=lim, frame_window={"left": half, "right": DropWindow(1.0, 60)},
        pair_stall=Stall(2.5, 0.0, {"left": 150, "right": 150}),
        inference_stall=Stall(1.2, 0.0, {"left": 70, "right": 70}, allowance_s=1.0),
        rate_problem="paired input rate 100.0 Hz differs from the model's 60.0 Hz by 67 % (tolerance 5 %)",
        pair_rate_hz=100.0, model_rate_hz=60.0, rate_tolerance=0.05,
        pair_dt={"n": 3, "mean_ms": 0.5, "median_ms": 0.25, "p95_abs_ms": 1.0, "max_abs_ms": 2.0},
        type_mismatches={"/left/taxels": ["std_msgs/msg/Float32MultiArray from /probe (expected "
                                          "sensor_msgs/msg/Image)"]})))
    inputs, sync, inf = d["n: inputs"], d["n: sync"], d["n: inference"]
    assert inputs["level"] == 1  # the left glove still sends readable frames: the mismatch is a WARN
    assert "type mismatch on /left/taxels: std_msgs/msg/Float32MultiArray from /probe" in inputs["message"]
    assert "dropped left 30 of 60 frames in 1.0 s (50%: wrong_width 30) > 10% for 0.8 s" in inputs["message"]
    assert "paired input rate 100.0 Hz differs from the model's 60.0 Hz" in inputs["message"]
    assert inputs["left.last_1s.drop.wrong_width"] == "30" and inputs["left.last_1s.drop_fraction"] == "0.500"
    assert inputs["pair_rate_hz"] == "100.000" and inputs["model_rate_hz"] == "60.000"
    assert sync["level"] == 2 and sync["message"].startswith("no pair for 2.5 s while both gloves send (since ")
    assert "300 frames since: left 150, right 150" in sync["message"]
    assert sync["pair_dt.median_ms"] == "0.250" and sync["pair_dt.max_abs_ms"] == "2.000"
    assert inf["level"] == 0  # 1.2 s, of which 1.0 s is a window filling: not overdue yet
    d = diagnostics_to_dict(build_diagnostics(_health(
        limits=lim, frame_window={"left": DropWindow(1.0, 60, {"duplicate": 60}, 3.5), "right": DropWindow()},
        inference_stall=Stall(1.6, 0.0, {"left": 90}, allowance_s=1.0),
        type_mismatches={"/right/taxels": ["sensor_msgs/msg/Image from /x (expected std_msgs/msg/"
                                           "Float32MultiArray)"]})))
    inputs, inf = d["n: inputs"], d["n: inference"]
    assert inputs["level"] == 2  # sustained drops; and nothing readable from the right glove
    assert inputs["message"].startswith("type mismatch on /right/taxels") or inputs["message"].startswith("dropped")
    assert inf["level"] == 1 and "no prediction for 1.6 s while frames arrive" in inf["message"]
    assert "a window fills in 1.0 s" in inf["message"]
    ok = diagnostics_to_dict(build_diagnostics(_health(pair_rate_hz=60.0, model_rate_hz=60.0)))
    assert ok["n: inputs"]["message"] == "inputs at nominal rate (paired 60.0 Hz, model 60 Hz)"
    assert {v["level"] for v in ok.values()} == {0}


def test_fault_limits_come_from_node_yaml() -> None:
    p = P.load_defaults(P.INFERENCE_NODE)
    lim = FaultLimits.from_params(p)
    assert lim == FaultLimits(min_rate_fraction=p["diagnostics.min_rate_fraction"],
                              stall_warn_s=p["diagnostics.stall_warn_s"], stall_error_s=p["diagnostics.stall_error_s"],
                              drop_window_s=p["diagnostics.drop_window_s"],
                              drop_fraction_warn=p["diagnostics.drop_fraction_warn"],
                              drop_error_after_s=p["diagnostics.drop_error_after_s"])
    specs = P.spec_table(P.INFERENCE_SPECS)
    for name in ("stall_warn_s", "stall_error_s", "drop_window_s", "drop_fraction_warn", "drop_error_after_s"):
        spec = specs[f"diagnostics.{name}"]
        assert spec.description and not spec.read_only  # documented, changeable at runtime
    assert "(s)" in specs["diagnostics.stall_warn_s"].description
    assert P.check_value(specs["diagnostics.drop_fraction_warn"], 1.5) is not None


# ----------------------------------------------------------------------------- worker threads


def test_latest_slot_drops_the_oldest() -> None:
    s: LatestSlot[int] = LatestSlot()
    assert s.put(1) is None and s.put(2) == 1 and s.put(3) == 2
    assert s.dropped == 2 and s.take(0.01) == 3 and s.take(0.01) is None


def test_worker_runs_newest_items_off_thread_and_survives_errors() -> None:
    seen, errors = [], []
    gate = threading.Event()

    def handler(x: int) -> None:
        gate.wait(2.0)
        if x == 13:
            raise RuntimeError("boom")
        seen.append((x, threading.current_thread().name))

    w = InferenceWorker(handler, lambda item, exc, tb: errors.append((item, str(exc))))
    try:
        w.submit(1)
        time.sleep(0.1)  # the worker holds item 1 (blocked on the gate)
        for x in range(2, 10):
            w.submit(x)  # burst: only the newest waits
        gate.set()
        assert w.wait_idle(5.0)
        assert [x for x, _ in seen] == [1, 9] and w.slot.dropped == 7
        assert all(name == "biview-inference" for _, name in seen)
        w.submit(13)
        assert w.wait_idle(5.0) and errors == [(13, "boom")] and w.failed == 1
        w.submit(20)
        assert w.wait_idle(5.0) and seen[-1][0] == 20
    finally:
        w.stop()


def test_model_loader_reports_success_failure_and_superseded() -> None:
    done = []
    release = threading.Event()

    def build(req):
        release.wait(2.0)
        if req.path == "bad":
            raise ValueError("corrupt")
        return f"model:{req.path}"

    loader = ModelLoader(build, lambda req, model, err: done.append((req.path, model, err)))
    try:
        loader.request("a", "cpu", "float32")
        time.sleep(0.1)  # "a" is building
        loader.request("b", "cpu", "float32")
        loader.request("bad", "cpu", "float32")  # supersedes the queued "b"
        release.set()
        deadline = time.monotonic() + 5
        while len(done) < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert done[0][0] == "b" and done[0][1] is None and "superseded" in done[0][2]
        assert done[1] == ("a", "model:a", None)
        assert done[2] == ("bad", None, "ValueError: corrupt")
    finally:
        loader.stop()


def test_stale_tracker_transitions() -> None:
    from biview_touch_ros.ros.staleness import StaleTracker

    t = StaleTracker(0.5, now=0.0)
    assert t.check(1.0) == [] and t.waiting(1.0) == {"left": True, "right": True}  # never seen: waiting, not stale
    assert t.arrived("left", 1.0) is False and t.arrived("right", 1.0) is False
    assert t.check(1.5) == []  # exactly the timeout: still live
    assert t.check(1.6) == [("left", pytest.approx(0.6)), ("right", pytest.approx(0.6))]
    assert t.check(2.0) == [] and t.any_stale  # reported once
    assert t.arrived("right", 2.1) is True and t.stale == {"left": True, "right": False}
    assert t.since_last(2.1) == {"left": pytest.approx(1.1), "right": 0.0}
    with pytest.raises(ValueError, match="timeout_s must be > 0"):
        StaleTracker(0.0, 0.0)


def test_type_mismatch_is_logged_once_through_graph_flaps(ros_domain_id: int) -> None:
    """A wrong-type publisher is logged once, even when the graph query first names its node as unknown, then
    misses it, then fails; diagnostics keep naming it (the DDS test saw a second log line under load)."""
    from types import SimpleNamespace

    import rclpy
    from rclpy.context import Context

    from biview_touch_ros.ros.inference_node import InferenceNode

    def info(node: str) -> SimpleNamespace:
        return SimpleNamespace(topic_type="std_msgs/msg/Float32MultiArray", node_name=node, node_namespace="/")

    graph = [[info("_NODE_NAME_UNKNOWN_")], [info("biview_probe")], [], RuntimeError("graph busy"),
             [info("biview_probe")]]
    errors: list[str] = []
    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros_domain_id)
    try:
        node = InferenceNode(context=ctx)
        try:
            def publishers(topic: str):
                answer = graph.pop(0)
                if isinstance(answer, Exception):
                    raise answer
                return answer

            node.get_publishers_info_by_topic = publishers
            node._subs = [SimpleNamespace(topic_name="/left/taxels")]
            logger = node.get_logger()
            node.get_logger = lambda: SimpleNamespace(error=errors.append, warning=logger.warning,
                                                      info=logger.info)
            seen = []
            for _ in range(5):
                node._check_input_types()
                seen.append(dict(node._type_mismatches))
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    assert not graph
    assert len(errors) == 1 and "type mismatch on /left/taxels" in errors[0] and "Float32MultiArray" in errors[0]
    named = "std_msgs/msg/Float32MultiArray from /biview_probe (expected sensor_msgs/msg/Image)"
    assert seen[1] == {"/left/taxels": [named]} and seen[2] == {}  # the diagnostics follow the graph ...
    assert seen[3] == {} and seen[4] == {"/left/taxels": [named]}  # ... and a failed query keeps what was known
