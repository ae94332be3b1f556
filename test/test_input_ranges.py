"""Glove input checks (issue 32): what no glove reports never reaches the model as OK; no frame is lost uncounted.

* counts outside the calibration's ADC range (5000, 65535 on a 12-bit ADC) and calibrated readings outside
  ``input.reading_min..reading_max`` (1e25 on a ``float32_multiarray`` glove) are dropped as ``out_of_range``,
  online (the node) and offline (bag reader, ``stream_recording``);
* persistent saturation is a WARN in the node's ``/diagnostics`` naming the hand and the fraction;
* a calibration whose float32 readings overflow inside its ADC range is refused at load, naming the
  file, the key and the count;
* frames the resampler does not use are counted (``downsampled`` / ``resampled_away``), and stamp gaps of
  sample-stamped input count ``lost`` frames;
* a stride above the window is refused.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from test_bagio import TS, image_msg, write_bag

from biview_touch_ros.core.frame_faults import FRAME_DROP_REASONS, DropCounts, FrameError
from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.data.bagio import read_glove_streams
from biview_touch_ros.stream.glove_input import GloveCalibration, SaturationMeter, load_calibration
from biview_touch_ros.stream.pipeline import ResampleGrid, StreamPipeline, StreamResampler, stream_recording
from biview_touch_ros.stream.settings import INFERENCE_NODE, NodeSettings, StreamSettings

EXAMPLE = "config/calibration_example.yaml"
C = 290
T0 = 1_700_000_000_000_000_000
PERIOD = 16_666_667  # 60 Hz
LEFT, RIGHT = "/glove/left/taxels", "/glove/right/taxels"


def example_doc(repo_root: Path) -> dict:
    return yaml.safe_load((repo_root / EXAMPLE).read_text())


def write_calibration(tmp_path: Path, doc: dict, name: str = "cal.yaml") -> Path:
    p = tmp_path / name
    p.write_text(yaml.safe_dump(doc))
    return p


def pipeline(**kw) -> StreamPipeline:
    settings = StreamSettings.from_node_config()
    return StreamPipeline.from_settings(settings.replace("test", **kw) if kw else settings, 4, model_rate_hz=60.0)


# ----------------------------------------------------------------------------- raw counts: the ADC range


def test_counts_outside_the_adc_range_are_out_of_range_not_clamped(repo_root: Path) -> None:
    cal = GloveCalibration.load(repo_root / EXAMPLE)
    top = cal.apply(np.full(C, 4095, np.uint16))
    for bad in (5000, 65535):
        counts = np.full(C, 1000, np.uint16)
        counts[17] = bad
        with pytest.raises(FrameError, match=rf"1 count\(s\) outside the ADC range \[0, 4095\] .* first {bad} on "
                                             r"wiring channel 17") as exc:
            cal.apply(counts)
        assert exc.value.reason == "out_of_range"
    # saturation inside the range is still converted (clamped to the saturation count) and counted
    out, saturated = cal.apply_counted(np.full(C, 4095, np.uint16))
    assert saturated == C and np.array_equal(out, top) and np.isfinite(out).all()
    # a batch: the bad rows are named and zeroed, the others converted as one by one
    batch = np.array([np.full(C, 100), np.full(C, 5000), np.full(C, 65535), np.full(C, 4095)], np.uint16)
    values, sat, faults = cal.apply_screened(batch)
    assert sorted(faults) == [1, 2] and (values[1:3] == 0).all() and sat.tolist() == [0, 0, 0, C]
    assert np.array_equal(values[3], top) and np.array_equal(values[0], cal.apply(batch[0]))
    with pytest.raises(FrameError, match="first 5000"):
        cal.apply_counted(batch)
    # an Int16 ADC with a negative floor: below min_count is out of range too
    doc = cal.to_dict()
    doc["adc"].update(min_count=-2048, max_count=2047)
    doc["saturation"] = None
    signed = GloveCalibration.from_dict(doc, "signed.yaml")
    with pytest.raises(FrameError, match=r"outside the ADC range \[-2048, 2047\] .* first -3000"):
        signed.apply(np.full(C, -3000, np.int16))


def test_a_raw_bag_with_impossible_counts_counts_them_out_of_range(tmp_path: Path, repo_root: Path) -> None:
    cal = GloveCalibration.load(repo_root / EXAMPLE)
    raw = "std_msgs/msg/UInt16MultiArray"
    L, D = TS.types["std_msgs/msg/MultiArrayLayout"], TS.types["std_msgs/msg/MultiArrayDimension"]

    def counts_msg(counts: np.ndarray):
        return TS.types[raw](layout=L(dim=[D(label="taxels", size=C, stride=C)], data_offset=0),
                             data=np.asarray(counts, np.uint16))

    rng = np.random.default_rng(0)
    msgs = []
    for i in range(40):
        for topic in (LEFT, RIGHT):
            counts = rng.integers(0, 4096, C)
            if topic == LEFT and i in (5, 6, 30):
                counts[i] = 5000 if i != 30 else 65535
            msgs.append((topic, raw, T0 + i * PERIOD, counts_msg(counts)))
    bag = write_bag(tmp_path / "raw", msgs)
    g = read_glove_streams(bag, calibration=cal, left_force_topic=None, right_force_topic=None,
                           left_pose_topic=None, right_pose_topic=None)
    assert g.left.drops == {"out_of_range": 3} and len(g.left) == 37 and len(g.right) == 40
    assert "65535" in g.drop_examples()[LEFT]["out_of_range"] or "5000" in g.drop_examples()[LEFT]["out_of_range"]
    assert g.drops.line() == f"dropped 3 frames: {LEFT} out_of_range 3"


# ----------------------------------------------------------------------------- calibrated readings: the physical range


def test_absurd_float_readings_are_dropped_as_out_of_range_online_and_offline() -> None:
    settings = StreamSettings.from_node_config()
    assert (settings.reading_min, settings.reading_max) == (-1000.0, 1000.0)  # config/node.yaml input.*
    n = 200
    stamps = T0 + np.arange(n, dtype=np.int64) * PERIOD
    frames = np.full((n, 4), 0.5, np.float32)
    bad = [10, 11, 50, 120]
    frames[bad[0], 2] = 1e25
    frames[bad[1], 0] = -1e25
    frames[bad[2], 3] = 3e38
    frames[bad[3], 1] = 1001.0
    live = pipeline(window=8, stride=2)
    jobs = []
    for i in range(n):
        jobs += live.add("left", int(stamps[i]), frames[i])
        if i == bad[0]:
            assert live.last_drop.startswith("out_of_range: 1 reading(s) outside the physical range [-1000, 1000]")
        jobs += live.add("right", int(stamps[i]), frames[0])
    jobs += live.flush()
    assert live.drops.as_dict() == {"left": {"out_of_range": 4}}
    assert all(np.isfinite(j.left).all() and np.abs(j.left).max() <= 1.0 for j in jobs)
    assert live.pairs_pushed == n - 4
    for order in ("arrival", "epochs"):
        off = pipeline(window=8, stride=2)
        offline = list(stream_recording(off, stamps, frames, stamps, np.repeat(frames[:1], n, 0), order=order))
        assert off.drops.as_dict() == {"left": {"out_of_range": 4}} and off.pairs_pushed == n - 4
        assert [j.stamp_ns for j in offline] == [j.stamp_ns for j in jobs]


def test_drop_counts_know_the_new_reasons() -> None:
    for reason in ("out_of_range", "resampled_away", "downsampled", "lost"):
        assert reason in FRAME_DROP_REASONS
    d = DropCounts()
    d.add("left", "out_of_range", 2)
    d.add("left", "resampled_away")
    assert d.line() == "dropped 3 frames: left out_of_range 2, resampled_away 1"


def test_a_reading_range_that_is_empty_is_refused(tmp_path: Path, repo_root: Path) -> None:
    doc = yaml.safe_load((repo_root / "config/node.yaml").read_text())
    doc[INFERENCE_NODE]["ros__parameters"]["input"]["reading_min"] = 5.0
    doc[INFERENCE_NODE]["ros__parameters"]["input"]["reading_max"] = 5.0
    p = tmp_path / "node.yaml"
    p.write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError, match=r"input\.reading_min = 5 is not below input\.reading_max = 5"):
        NodeSettings.load(p)


# ----------------------------------------------------------------------------- calibrations that overflow float32


def first_overflow(doc: dict) -> int:
    """The first count whose float32 reading overflows, by brute force from the formulas (independent of the code)."""
    adc = doc["adc"]
    u = adc["offset"] + adc["scale"] * np.arange(adc["min_count"], adc["max_count"] + 1, dtype=np.float64)
    if "linear" in doc:
        f = (u - doc["linear"]["offset"]) * doc["linear"]["gain"]
    else:
        pl = doc["power_law"]
        with np.errstate(over="ignore"):
            f = (np.maximum(u - pl["c"], 0.0) / pl["a"]) ** (1.0 / pl["b"])
    with np.errstate(over="ignore"):
        return adc["min_count"] + int(np.flatnonzero(~np.isfinite(f.astype(np.float32)))[0])


@pytest.mark.parametrize(("model", "change", "key"), [
    ("power_law", {"b": 0.01}, "power_law.b"),
    ("linear", {"offset": 0.0, "gain": 1e300}, "linear.gain"),
    ("linear", {"offset": 0.0, "gain": 2e38}, "linear.gain"),
])
def test_a_calibration_overflowing_float32_in_its_adc_range_is_refused(tmp_path: Path, repo_root: Path,
                                                                       model: str, change: dict, key: str) -> None:
    doc = example_doc(repo_root)
    if model == "linear":
        doc.pop("power_law")
        doc["linear"] = change
    else:
        doc["power_law"].update(change)
    count = first_overflow(doc)
    assert 0 < count < 4095  # inside the range; the old float64 check passed these (finite at 4095 in float64)
    path = write_calibration(tmp_path, doc)
    with pytest.raises(ConfigError, match=rf"{path}: {key}: taxel 0 .* reads inf at count {count}, inside the ADC "
                                          r"range \[0, 4095\]: the conversion overflows float32") as exc:
        load_calibration(path)
    assert str(exc.value).startswith("calibration_path: ")
    # the count named is the first that overflows: one below it is finite in float32
    ok = dict(doc, adc=dict(doc["adc"], max_count=count - 1)) if count > 1 else None
    if ok is not None:
        cal = GloveCalibration.from_dict(ok, "below.yaml")
        assert np.isfinite(cal.apply(np.full(C, count - 1, np.uint16))).all()


def test_an_overflowing_per_taxel_value_names_its_index_and_a_wide_adc_is_bisected(tmp_path: Path,
                                                                                   repo_root: Path) -> None:
    doc = example_doc(repo_root)
    doc["power_law"]["b"] = [0.5025] * (C - 1) + [0.01]
    with pytest.raises(ConfigError, match=r"power_law\.b\[289\]: taxel 289 \(a 0\.7216, b 0\.01"):
        GloveCalibration.load(write_calibration(tmp_path, doc))
    # a 32-bit ADC range: a grid of 2**16 counts, then bisection to the exact first count
    doc = example_doc(repo_root)
    doc.pop("power_law")
    doc["adc"] = {"scale": 1.0, "offset": 0.0, "min_count": 0, "max_count": 2**31 - 1}
    doc["linear"] = {"offset": 0.0, "gain": 1e30}
    with pytest.raises(ConfigError, match=r"linear\.gain: taxel 0 .* at count (\d+),") as exc:
        GloveCalibration.from_dict(doc, "wide.yaml")
    first = int(str(exc.value).split(" at count ")[1].split(",")[0])
    assert np.isinf(np.float32(np.float64(first) * 1e30)) and np.isfinite(np.float32(np.float64(first - 1) * 1e30))


def test_the_conversion_is_monotone_so_the_ends_decide(repo_root: Path) -> None:
    """The load-time check evaluates the ends and relies on monotonicity (module docstring): checked here."""
    cal = GloveCalibration.load(repo_root / EXAMPLE)
    counts = np.arange(0, 4096)
    every = cal._float32(counts)
    assert (np.diff(every, axis=0) >= 0).all() and np.isfinite(every).all()
    doc = cal.to_dict()
    doc.pop("power_law")
    doc["linear"] = {"offset": [0.5] * C, "gain": list(np.linspace(0.1, 1e3, C))}
    lin = GloveCalibration.from_dict(doc, "lin.yaml")
    assert (np.diff(lin._float32(counts), axis=0) >= 0).all()


# ----------------------------------------------------------------------------- persistent saturation


def test_the_saturation_meter_measures_a_window_of_frames() -> None:
    m = SaturationMeter(4, 0.25)
    for _ in range(3):
        m.add(290, 290)
    assert m.fraction == 1.0 and not m.persistent()  # not a full window yet
    m.add(0, 290)
    assert m.fraction == 0.75 and m.persistent()
    for _ in range(3):
        m.add(29, 290)
    assert m.fraction == pytest.approx(0.075) and not m.persistent()


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from biview_touch_ros.core.layout import HandLayout
    from biview_touch_ros.model import BiViewTouch, ModelConfig
    from biview_touch_ros.model.heads import ReadoutHeads
    from biview_touch_ros.serving.checkpoint import save_checkpoint

    layout = HandLayout.default()
    torch.manual_seed(3)
    mcfg = ModelConfig.load("tiny")
    model = BiViewTouch(mcfg, layout)
    model.set_input_stats(torch.full((layout.num_taxels,), 0.3), torch.full((layout.num_taxels,), 0.2))
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny_inputs.pt", model, layout,
                           ReadoutHeads(mcfg, mcfg.num_patches, layout.num_regions))


def run_node(params: list, feed) -> dict:
    """An inference node in process (its input callback fed by ``feed(node)``); its ``/diagnostics`` as a dict."""
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from biview_touch_ros.ros.diagnostics import build_diagnostics, diagnostics_to_dict
    from biview_touch_ros.ros.inference_node import InferenceNode

    ctx = Context()
    rclpy.init(context=ctx)
    try:
        node = InferenceNode(context=ctx, parameter_overrides=[Parameter("autostart", value=False),
                                                               *(Parameter(k, value=v) for k, v in params)])
        try:
            node.trigger_configure()
            feed(node)
            health = node.health()
            out = diagnostics_to_dict(build_diagnostics(health))
            out["_health"] = health
            out["_pipeline"] = node._pipeline
            node.trigger_cleanup()
            return out
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def counts_message(counts: np.ndarray):
    from std_msgs.msg import UInt16MultiArray

    msg = UInt16MultiArray()
    msg.data = np.asarray(counts, np.uint16).tolist()
    return msg


def raw_params(tiny_ckpt: Path, repo_root: Path) -> list:
    return [("model_path", str(tiny_ckpt)), ("input_type", "uint16_multiarray"),
            ("calibration_path", str(repo_root / EXAMPLE))]


def test_persistent_saturation_warns_naming_the_hand_and_the_fraction(tiny_ckpt: Path, repo_root: Path,
                                                                      ros_domain_id: int) -> None:
    rng = np.random.default_rng(1)

    def feed(node) -> None:
        for _ in range(130):
            node._on_frame("left", counts_message(np.full(C, 4095)))  # every taxel saturated, every frame
            node._on_frame("right", counts_message(rng.integers(100, 3000, C)))

    d = run_node(raw_params(tiny_ckpt, repo_root), feed)
    inputs = next(v for k, v in d.items() if k.endswith(": inputs"))
    assert inputs["level"] >= 1, inputs["message"]
    assert ("persistent saturation: left glove 100% of its taxel readings saturated over its last 120 frames "
            "(> 25%, input.saturation_warn_fraction)") in inputs["message"]
    assert "right glove" not in inputs["message"]
    assert float(inputs["left.saturated_fraction"]) == 1.0 and float(inputs["right.saturated_fraction"]) == 0.0


def test_counts_and_readings_no_glove_reports_are_dropped_by_the_node(tiny_ckpt: Path, repo_root: Path,
                                                                      ros_domain_id: int) -> None:
    from std_msgs.msg import Float32MultiArray

    rng = np.random.default_rng(2)

    def feed_counts(node) -> None:
        for i in range(80):
            bad = np.full(C, 2000)
            bad[i % C] = 5000 if i % 2 else 65535
            node._on_frame("left", counts_message(bad))
            node._on_frame("right", counts_message(rng.integers(100, 3000, C)))

    d = run_node(raw_params(tiny_ckpt, repo_root), feed_counts)
    h = d["_health"]
    assert h.frame_drops["left"]["out_of_range"] == 80 and h.frame_drops["right"]["out_of_range"] == 0
    assert d["_pipeline"].sync.stats.as_dict()["received"]["left"] == 0  # none reached the model
    assert d["_health"].inferences == 0

    def feed_floats(node) -> None:
        for _ in range(80):
            msg = Float32MultiArray()
            msg.data = [1e25] * C
            node._on_frame("left", msg)
            good = Float32MultiArray()
            good.data = [0.3] * C
            node._on_frame("right", good)

    d = run_node([("model_path", str(tiny_ckpt)), ("input_type", "float32_multiarray")], feed_floats)
    h = d["_health"]
    assert h.frame_drops["left"]["out_of_range"] == 80 and h.inferences == 0
    assert d["_pipeline"].pairs_pushed == 0


# ----------------------------------------------------------------------------- frames the resampler does not use


def bursts(n_bursts: int, size: int = 5, burst_period: int = 5 * PERIOD, spacing: int = 200_000) -> np.ndarray:
    """Headerless frames stamped on arrival in bursts: ``size`` frames ``spacing`` ns apart every ``burst_period``."""
    starts = T0 + np.arange(n_bursts, dtype=np.int64) * burst_period
    return (starts[:, None] + np.arange(size, dtype=np.int64)[None, :] * spacing).ravel()


def test_headerless_bursts_count_the_frames_the_grid_never_uses() -> None:
    stamps = bursts(40)
    frames = np.full((stamps.size, 4), 0.5, np.float32)
    p = pipeline(resample=True, sample_stamped=False)  # headerless: stamped on arrival
    for i in range(stamps.size):
        p.add("left", int(stamps[i]), frames[i])
        p.add("right", int(stamps[i]), frames[i])
    p.flush()
    r = p.resamplers["left"]
    # per burst: the first frame completes the grid stamps of the gap, the last is their left end; the 3
    # between are used by no grid frame, and the rate ratio (60 Hz in, 60 Hz out) explains none of them.
    # The first burst's 3 come before the grid's next stamp, when nothing tells a fast glove from a burst
    assert p.drops.get("left", "resampled_away") == r.resampled_away == 3 * 39
    assert p.drops.get("left", "downsampled") == 3
    assert r.resampled_away / r.received > 0.55  # 60 % of the frames: far above drop_fraction_warn
    assert r.emitted >= 5 * 39 - 1
    # offline, the same counts
    for order in ("arrival", "epochs"):
        off = pipeline(resample=True, sample_stamped=False)
        list(stream_recording(off, stamps, frames, stamps, frames, order=order))
        assert off.drops.as_dict() == p.drops.as_dict()


def test_a_faster_glove_is_downsampled_not_resampled_away() -> None:
    n = 800
    stamps = T0 + np.arange(n, dtype=np.int64) * 5_000_000 + np.random.default_rng(3).integers(-500_000, 500_000, n)
    r = StreamResampler(ResampleGrid(60.0), 500_000_000)
    for i in range(n):
        r.add(int(stamps[i]), np.zeros(4, np.float32))
    assert r.resampled_away == 0 and 0.35 < r.downsampled / n < 0.45
    # a late (out-of-order) frame is resampled away
    r.add(int(stamps[-1]) - 1_000_000, np.zeros(4, np.float32))
    assert r.late == 1 and r.resampled_away == 1


def test_stamp_gaps_of_sample_stamped_input_count_lost_frames() -> None:
    n = 300
    keep = np.ones(n, bool)
    keep[[50, 51, 52, 140, 200]] = False  # 5 frames lost in transport
    stamps = (T0 + np.arange(n, dtype=np.int64) * PERIOD)[keep]
    frames = np.full((stamps.size, 4), 0.5, np.float32)
    stamped = pipeline(sample_stamped=True)
    assert stamped.count_lost
    for i in range(stamps.size):
        stamped.add("left", int(stamps[i]), frames[i])
    assert stamped.drops.get("left", "lost") == 5
    for order in ("arrival", "epochs"):  # offline, the same count
        off = pipeline(sample_stamped=True)
        list(stream_recording(off, stamps, frames, stamps, frames, order=order))
        assert off.drops.as_dict() == {"left": {"lost": 5}, "right": {"lost": 5}}
    # frames received but dropped before the pipeline (decoding) are no loss
    noted = pipeline(sample_stamped=True)
    j = 0
    for i in range(n):
        if keep[i]:
            noted.add("left", int(stamps[j]), frames[j])
            j += 1
        else:
            noted.note_unusable("left")
    assert noted.drops.get("left", "lost") == 0
    # headerless input (stamped on arrival): a gap is no evidence of a loss
    plain = pipeline(sample_stamped=False)
    for i in range(stamps.size):
        plain.add("left", int(stamps[i]), frames[i])
    assert plain.drops.get("left", "lost") == 0
    # the node's image input is sample-stamped
    params = NodeSettings.load().parameters(INFERENCE_NODE)
    assert StreamSettings.from_params(params).sample_stamped is True
    assert StreamSettings.from_params({**params, "input_type": "float32_multiarray"}).sample_stamped is False


def test_frames_the_bag_reader_dropped_are_not_counted_lost_too(tmp_path: Path) -> None:
    """An Image bag with a wrong-width frame and 2 missing frames: wrong_width 1, lost 2 (not 3), in replay's
    path (bag reader -> ``stream_recording`` with the topics as ``sources``); a headerless topic counts none."""
    rng = np.random.default_rng(5)
    msgs = []
    for i in range(200):
        if i in (60, 61):
            continue  # never recorded: lost
        for topic in (LEFT, RIGHT):
            frame = rng.random(C if not (topic == LEFT and i == 100) else C - 1, dtype=np.float32)
            msgs.append((topic, "sensor_msgs/msg/Image", T0 + i * PERIOD + 1_000_000,
                         image_msg(T0 + i * PERIOD, frame)))
    bag = write_bag(tmp_path / "img", msgs)
    g = read_glove_streams(bag, left_force_topic=None, right_force_topic=None, left_pose_topic=None,
                           right_pose_topic=None)
    assert g.left.drops == {"wrong_width": 1}
    for order in ("arrival", "epochs"):
        pipe = StreamPipeline.from_settings(StreamSettings.from_node_config(), C)
        list(stream_recording(pipe, g.left.stamps_ns, g.left.values, g.right.stamps_ns, g.right.values, order=order,
                              sources={"left": g.left, "right": g.right}))
        assert pipe.drops.as_dict() == {"left": {"lost": 2}, "right": {"lost": 2}}, order
    # headerless (log time) topics: no loss is inferred from gaps
    g.left.stamp_source = g.right.stamp_source = "log_time"
    pipe = StreamPipeline.from_settings(StreamSettings.from_node_config(), C)
    list(stream_recording(pipe, g.left.stamps_ns, g.left.values, g.right.stamps_ns, g.right.values,
                          sources={"left": g.left, "right": g.right}))
    assert pipe.drops.as_dict() == {}


# ----------------------------------------------------------------------------- stride vs window


@pytest.mark.parametrize("stride", [61, 1000])
def test_a_stride_above_the_window_is_refused(stride: int, tmp_path: Path, repo_root: Path) -> None:
    with pytest.raises(ConfigError, match=rf"stride = {stride} exceeds window = 60: .* expected 1 <= stride <= "
                                          r"window \(60\)"):
        StreamSettings.from_node_config(stride=stride)
    doc = yaml.safe_load((repo_root / "config/node.yaml").read_text())
    doc[INFERENCE_NODE]["ros__parameters"]["stride"] = stride
    p = tmp_path / "node.yaml"
    p.write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError, match=rf"{p}: stride = {stride} exceeds window = 60"):
        NodeSettings.load(p)
    params = NodeSettings.load().parameters(INFERENCE_NODE)
    with pytest.raises(ConfigError, match="exceeds window"):
        StreamSettings.from_params({**params, "stride": stride})
    assert StreamSettings.from_node_config(stride=60).stride == 60  # non-overlapping windows: allowed


def test_the_node_refuses_a_stride_above_its_window_at_runtime(ros_domain_id: int) -> None:
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from biview_touch_ros.ros.inference_node import InferenceNode

    ctx = Context()
    rclpy.init(context=ctx)
    try:
        node = InferenceNode(context=ctx, parameter_overrides=[Parameter("autostart", value=False)])
        try:
            result = node.set_parameters([Parameter("stride", value=61)])[0]
            assert not result.successful and "stride = 61 exceeds window = 60" in result.reason
            assert node.get_parameter("stride").value == 5  # unchanged
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
