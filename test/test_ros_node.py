"""The inference node over real DDS: a publisher (this test process) and the node (a child process).

Every test has its own ROS_DOMAIN_ID (fixture ``ros_domain_id``), runs the node with a tiny,
freshly initialized checkpoint and reliable QoS (so frame counts are exact), and always stops the
node process.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.model import BiViewTouch, ModelConfig
from biview_touch_ros.model.heads import ReadoutHeads
from biview_touch_ros.ros.graph_probe import GraphProbe
from biview_touch_ros.ros.messages import STATUS_NAMES, joint_state_names
from biview_touch_ros.ros.processes import ManagedProcess, executable, ros_env
from biview_touch_ros.serving.checkpoint import save_checkpoint
from biview_touch_ros.serving.inference import Predictor, prediction_names

pytestmark = pytest.mark.ros
C = HandLayout.default().num_taxels
T = 60
DT_NS = 16_666_667  # 60 Hz
T0_NS = 1_700_000_000_000_000_000
RELIABLE = ["-p", "qos.profile:=reliable", "-p", "qos.depth:=200"]


def make_tiny_checkpoint(path: Path, seed: int) -> Path:
    """A freshly initialized tiny model + heads saved as a checkpoint (the shipped model's stand-in)."""
    layout = HandLayout.default()
    torch.manual_seed(seed)
    cfg = ModelConfig.load("tiny")
    model = BiViewTouch(cfg, layout)
    model.set_input_stats(torch.full((layout.num_taxels,), 0.3), torch.full((layout.num_taxels,), 0.2))
    heads = ReadoutHeads(cfg, cfg.num_patches, layout.num_regions)
    return save_checkpoint(path, model, layout, heads, provenance={"command": f"test seed {seed}"})


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny_a.pt", seed=1)


@pytest.fixture
def start_node(tmp_path: Path, ros_domain_id: int) -> Iterator[Callable[..., ManagedProcess]]:
    procs: list[ManagedProcess] = []

    def start(*ros_args: str, name: str = "inference_node") -> ManagedProcess:
        cmd = [*executable("inference_node"), "--ros-args", *ros_args]
        proc = ManagedProcess(cmd, ros_env(ros_domain_id), tmp_path / f"{name}_{len(procs)}.log", name)
        procs.append(proc)
        return proc

    try:
        yield start
    finally:
        for p in procs:
            p.stop()


@pytest.fixture
def probe(ros_domain_id: int) -> Iterator[GraphProbe]:
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    qos = QoSProfile(depth=200, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)
    p = GraphProbe(ros_domain_id, qos=qos)
    try:
        yield p
    finally:
        p.close()


def frames(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.random((n, C), dtype=np.float32), rng.random((n, C), dtype=np.float32)


def ready(probe: GraphProbe, node: ManagedProcess, input_type: str = "image") -> None:
    if not probe.wait_for_node(timeout=60.0, input_type=input_type):
        pytest.fail(f"node did not come up (rc={node.poll()}):\n{node.output()}")
    time.sleep(0.3)  # let the node's prediction publisher match our subscription too


def expected_ends(n: int, stride: int) -> list[int]:
    """Frame indices that end a window for n paired frames."""
    return list(range(T - 1, n, stride))


# --------------------------------------------------------------------------------------------- tests


def test_predictions_names_stamps_count_and_values(tiny_ckpt: Path, start_node, probe: GraphProbe,
                                                   tmp_path: Path) -> None:
    """N frames at stride S -> the expected predictions, named, stamped with the windows' last frames,
    equal to the Predictor run offline on the same windows; parameters from YAML and -p both apply."""
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"inference_node": {"ros__parameters": {
        "stride": 3, "diagnostics": {"period_s": 0.25}, "markers": {"enabled": False}}}}))
    stride = 7
    node = start_node("--params-file", str(params), "-p", f"model_path:={tiny_ckpt}", "-p", f"stride:={stride}",
                      *RELIABLE)
    ready(probe, node)
    got = probe.get_parameters(["stride", "diagnostics.period_s", "markers.enabled", "window"])
    assert got == {"stride": stride, "diagnostics.period_s": 0.25, "markers.enabled": False, "window": T}

    n = T + 4 * stride + 3
    left, right = frames(n, seed=0)
    stamps = T0_NS + DT_NS * np.arange(n, dtype=np.int64)
    probe.publish_pairs(left, right, stamps, rate_hz=60.0)
    ends = expected_ends(n, stride)
    assert probe.wait_for(lambda: len(probe.snapshot()) >= len(ends), timeout=20.0), node.output()
    time.sleep(0.5)
    recs = probe.snapshot()
    assert [r.stamp_ns for r in recs] == [int(stamps[i]) for i in ends]

    pred = Predictor.from_checkpoint(tiny_ckpt)
    names = joint_state_names(prediction_names(pred.horizons_ms))
    assert names[-2:] == list(STATUS_NAMES)
    for rec, end in zip(recs, ends, strict=True):
        assert list(rec.names) == names
        want = pred.predict(left[end - T + 1:end + 1], right[end - T + 1:end + 1]).values()
        np.testing.assert_allclose([rec.values[k] for k in names[:-2]], want, rtol=1e-4, atol=1e-5)
        assert rec.values["status/left_stale"] == 0.0 and rec.values["status/right_stale"] == 0.0

    assert probe.wait_for_diagnostics(2)
    inf = probe.status("inference")
    assert inf["model_id"] == pred.model_id
    assert int(inf["inferences"]) == len(ends)
    assert int(inf["window_dropped_latest_only"]) == 0
    assert float(inf["latency_ms.p99"]) > 0 and float(inf["inference_ms.p50"]) > 0
    assert int(probe.status("sync")["pairs"]) == n
    assert int(probe.status("inputs")["left.received"]) == n


def test_invalid_parameter_changes_are_refused(tiny_ckpt: Path, start_node, probe: GraphProbe) -> None:
    node = start_node("-p", f"model_path:={tiny_ckpt}", *RELIABLE)
    ready(probe, node)
    results = probe.set_parameters({"stride": 0})
    assert results[0][0] is False and "stride" in results[0][1]
    results = probe.set_parameters({"stale.policy": "bogus"})
    assert results[0] == (False, "stale.policy: expected one of ['stop', 'flag'], got 'bogus'")
    results = probe.set_parameters({"model_path": "/nonexistent/model.pt"})
    assert results[0][0] is False and "file not found" in results[0][1]
    results = probe.set_parameters({"window": 30})
    assert results[0][0] is False and "read-only" in results[0][1]
    assert probe.get_parameters(["stride", "stale.policy", "model_path"]) == {
        "stride": 5, "stale.policy": "stop", "model_path": str(tiny_ckpt)}
    assert probe.set_parameters({"stride": 9}) == [(True, "")]
    assert probe.get_parameters(["stride"]) == {"stride": 9}
    assert node.poll() is None


def test_bad_messages_are_dropped_counted_and_survived(tiny_ckpt: Path, start_node, probe: GraphProbe) -> None:
    from sensor_msgs.msg import Image

    from biview_touch_ros.ros.messages import frame_to_image

    node = start_node("-p", f"model_path:={tiny_ckpt}", "-p", "diagnostics.period_s:=0.2", *RELIABLE)
    ready(probe, node)
    pub = probe.publisher("left")
    wide = frame_to_image(np.zeros(C + 3, np.float32), T0_NS, "left_glove")
    mono = frame_to_image(np.zeros(C, np.float32), T0_NS, "left_glove")
    mono.encoding = "mono8"
    nan = np.zeros(C, np.float32)
    nan[17] = np.nan
    inf = np.zeros(C, np.float32)
    inf[3] = np.inf
    bad: list[Image] = [wide, wide, mono, frame_to_image(nan, T0_NS, "l"), frame_to_image(inf, T0_NS, "l")]
    for msg in bad:
        pub.publish(msg)
    n = T + 5
    left, right = frames(n, seed=3)
    stamps = T0_NS + DT_NS * np.arange(1, n + 1, dtype=np.int64)
    probe.publish_pairs(left, right, stamps, rate_hz=60.0)
    assert probe.wait_for(lambda: len(probe.snapshot()) >= 2, timeout=20.0), node.output()
    assert probe.wait_for_diagnostics(2)
    st = probe.status("inputs")
    assert (st["left.dropped.wrong_width"], st["left.dropped.wrong_encoding"], st["left.dropped.non_finite"]) == (
        "2", "1", "2")
    assert st["right.dropped.non_finite"] == "0"
    assert [r.stamp_ns for r in probe.snapshot()] == [int(stamps[T - 1]), int(stamps[T + 4])]
    assert node.poll() is None
    assert "dropped a left frame (wrong_width)" in node.output()


@pytest.mark.parametrize("policy", ["stop", "flag"])
def test_stale_glove_then_recovery(policy: str, tiny_ckpt: Path, start_node, probe: GraphProbe) -> None:
    node = start_node("-p", f"model_path:={tiny_ckpt}", "-p", f"stale.policy:={policy}", "-p", "stride:=10",
                      "-p", "stale.timeout_s:=0.3", "-p", "diagnostics.period_s:=0.1", *RELIABLE)
    ready(probe, node)
    rate = 60.0
    stop, back, n = 70, 190, 300
    left, right = frames(n, seed=4)
    stamps = T0_NS + DT_NS * np.arange(n, dtype=np.int64)
    probe.publish_pairs(left[:stop], right[:stop], stamps[:stop], rate)  # both live: 2 windows
    assert probe.wait_for(lambda: len(probe.snapshot()) >= 2, timeout=20.0), node.output()
    # the right glove stops for 2 s while the left one keeps going
    for i in range(stop, back):
        probe.publish_frame("left", left[i], int(stamps[i]))
        time.sleep(1.0 / rate)
    assert probe.wait_for(lambda: probe.status("staleness").get("right.stale") == "True", timeout=5.0)
    st = probe.status("staleness")
    assert st["level"] == 1 and "right" in st["message"] and st["left.stale"] == "False"
    during = [r for r in probe.snapshot() if int(stamps[stop]) <= r.stamp_ns <= int(stamps[back - 1])]
    if policy == "stop":
        assert during == []
    else:  # the windows refill with the left frames + the right glove's last frame, flagged
        assert len(during) >= 3
        assert all(r.values["status/right_stale"] == 1.0 and r.values["status/left_stale"] == 0.0 for r in during)
    # the right glove returns: a fresh window must fill before predictions resume (no mixing)
    probe.clear()
    probe.publish_pairs(left[back:], right[back:], stamps[back:], rate)
    out = node.output()  # before both gloves go stale at the end
    assert probe.wait_for(lambda: len(probe.snapshot()) >= 3, timeout=20.0), node.output()
    after = [r for r in probe.snapshot() if r.values["status/right_stale"] == 0.0]
    assert after and after[0].stamp_ns == int(stamps[back + T - 1])
    assert all(r.stamp_ns >= int(stamps[back + T - 1]) for r in after)
    assert probe.wait_for(lambda: probe.status("staleness").get("level") == 0, timeout=5.0)
    # every pipeline reset is logged once, with its reason
    assert out.count("right glove recovered; the windows restart") == 1, out
    assert out.count("right glove stale; the windows restart") == (1 if policy == "stop" else 0), out


def test_stamp_regression_resets_without_mixing(tiny_ckpt: Path, start_node, probe: GraphProbe) -> None:
    node = start_node("-p", f"model_path:={tiny_ckpt}", "-p", "stride:=20", *RELIABLE)
    ready(probe, node)
    left, right = frames(140, seed=5)
    first = T0_NS + DT_NS * np.arange(70, dtype=np.int64)
    second = T0_NS - 10_000_000_000 + DT_NS * np.arange(70, dtype=np.int64)  # bag loop: 10 s back
    probe.publish_pairs(left[:70], right[:70], first, 60.0)
    probe.publish_pairs(left[70:], right[70:], second, 60.0)
    assert probe.wait_for(lambda: len(probe.snapshot()) >= 2, timeout=20.0), node.output()
    time.sleep(0.5)
    recs = probe.snapshot()
    assert [r.stamp_ns for r in recs] == [int(first[T - 1]), int(second[T - 1])]
    # the post-reset window is exactly the new data
    pred = Predictor.from_checkpoint(tiny_ckpt)
    names = joint_state_names(prediction_names(pred.horizons_ms))[:-2]
    want = pred.predict(left[70:70 + T], right[70:70 + T]).values()
    np.testing.assert_allclose([recs[1].values[k] for k in names], want, rtol=1e-4, atol=1e-5)
    assert probe.wait_for_diagnostics(2)
    assert int(probe.status("sync")["resets"]) == 1  # exactly the one regression
    # every reset logged once with its reason: the regression, then (the gloves stop) the stale ones
    out = node.output()
    assert out.count("pipeline reset #1: left stamp regression") == 1, out
    assert out.count("pipeline reset #") == int(probe.status("inference")["pipeline_resets"]), out


def _rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def test_burst_at_ten_times_rate_stays_bounded(tiny_ckpt: Path, start_node, probe: GraphProbe) -> None:
    node = start_node("-p", f"model_path:={tiny_ckpt}", "-p", "stride:=1", "-p", "diagnostics.period_s:=0.2",
                      *RELIABLE)
    ready(probe, node)
    steady, burst = 200, 1200
    left, right = frames(steady + burst, seed=6)
    # stamps follow the wall clock (the node measures stamp -> publish latency on its clock)
    t0 = time.time_ns() + 50_000_000
    stamps = np.concatenate([t0 + DT_NS * np.arange(steady, dtype=np.int64),
                             t0 + DT_NS * steady + (DT_NS // 10) * np.arange(burst, dtype=np.int64)])
    probe.publish_pairs(left[:steady], right[:steady], stamps[:steady], rate_hz=60.0)  # steady state first
    rss0 = _rss_kib(node.pid)
    probe.publish_pairs(left[steady:], right[steady:], stamps[steady:], rate_hz=600.0)  # 10x burst, 2 s
    # the newest window gets processed soon after the burst: no growing queue
    assert probe.wait_for(lambda: probe.snapshot()[-1].stamp_ns == int(stamps[-1]), timeout=5.0), node.output()
    assert probe.wait_for_diagnostics(2)
    rss1 = _rss_kib(node.pid)
    inf = probe.status("inference")
    assert node.poll() is None
    assert int(inf["window_dropped_latest_only"]) > 0, "a 10x burst at stride 1 must drop pending windows"
    # the DDS reader history (qos.depth) is bounded too: under the burst it may overwrite its oldest frames
    received = min(int(probe.status("inputs")[f"{s}.received"]) for s in ("left", "right"))
    assert steady + burst // 2 <= received <= steady + burst
    assert int(probe.status("sync")["pairs"]) >= 0.9 * received
    assert rss1 - rss0 < 60_000, f"RSS grew by {rss1 - rss0} KiB during the burst"
    assert float(inf["latency_ms.p99"]) < 1000.0, inf
    published = [r for r in probe.snapshot() if r.stamp_ns > int(stamps[steady])]
    assert len(published) < burst // 2, "most burst windows must have been dropped, not queued"


def test_float32_multiarray_input(tiny_ckpt: Path, start_node, probe: GraphProbe) -> None:
    node = start_node("-p", f"model_path:={tiny_ckpt}", "-p", "input_type:=float32_multiarray", "-p", "stride:=10",
                      *RELIABLE)
    ready(probe, node, input_type="float32_multiarray")
    n = T + 12  # arrival stamps differ per side: a pair is released on the next frame, so 71 pairs
    left, right = frames(n, seed=7)
    sent = probe.publish_pairs(left, right, np.zeros(n, np.int64), rate_hz=60.0, input_type="float32_multiarray")
    assert probe.wait_for(lambda: len(probe.snapshot()) >= 2, timeout=20.0), node.output()
    recs = probe.snapshot()
    # headerless input is stamped on arrival with the node clock (system time here): the window ending at
    # pair j is stamped after pair j - 1 was sent (its sides may pair across neighbouring frames) and before
    # we read it; load delays arrivals, never advances them, so these bounds hold on a busy machine too
    ends = expected_ends(n - 1, 10)[:2]  # pairs 59, 69
    assert [r.stamp_ns for r in recs[:2]] == sorted({r.stamp_ns for r in recs[:2]})  # strictly increasing
    for rec, end in zip(recs[:2], ends, strict=True):
        assert sent[end - 1] <= rec.stamp_ns <= time.time_ns(), (end, rec.stamp_ns, sent[end - 1], node.output())


def test_reload_swaps_and_refuses_bad_models_and_lifecycle(tiny_ckpt: Path, start_node, probe: GraphProbe,
                                                           tmp_path: Path) -> None:
    node = start_node("-p", f"model_path:={tiny_ckpt}", "-p", "diagnostics.period_s:=0.1", *RELIABLE)
    ready(probe, node)
    first_id = probe.status("inference")["model_id"]
    other = make_tiny_checkpoint(tmp_path / "tiny_b.pt", seed=2)
    assert probe.set_parameters({"model_path": str(other)}) == [(True, "")]
    assert probe.wait_for(lambda: probe.status("inference").get("model_id", "").endswith("tiny_b.pt"), 20.0)

    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(other.read_bytes()[:5000])
    assert probe.set_parameters({"model_path": str(corrupt)}) == [(True, "")]
    assert probe.wait_for(lambda: "refused" in probe.status("inference").get("last_reload", ""), 20.0)
    inf = probe.status("inference")
    assert inf["model_id"].endswith("tiny_b.pt") and inf["level"] == 1
    assert probe.get_parameters(["model_path"]) == {"model_path": str(other)}  # restored

    # reload service: the file behind model_path changed -> new weights served under the same path
    make_tiny_checkpoint(other, seed=3)
    ok, message = probe.reload()
    assert ok, message
    assert probe.wait_for(lambda: probe.status("inference").get("level") == 0, 20.0)
    assert first_id != probe.status("inference")["model_id"]

    # lifecycle: deactivate -> no predictions; activate -> predictions again
    left, right = frames(T + 10, seed=8)
    stamps = T0_NS + DT_NS * np.arange(T + 10, dtype=np.int64)
    assert probe.lifecycle("deactivate")
    assert probe.lifecycle_state() == "inactive"
    probe.publish_pairs(left, right, stamps, 120.0)
    time.sleep(0.5)
    assert probe.snapshot() == []
    assert probe.lifecycle("cleanup")  # releases the model and publishers ...
    assert probe.lifecycle_state() == "unconfigured"
    assert probe.lifecycle("configure")  # ... and configure loads it again
    assert probe.lifecycle("activate")
    assert probe.wait_for(lambda: all(p.get_subscription_count() > 0 for p in
                                      (probe.publisher("left"), probe.publisher("right"))), 10.0)
    assert probe.wait_for(lambda: probe.node.count_publishers("/inference_node/prediction") > 0, 10.0)
    time.sleep(0.3)
    again = stamps + 60 * DT_NS * 100
    probe.publish_pairs(left, right, again, 120.0)
    # 3 windows (stride 5 over T + 10 pairs); a busy worker may drop a pending one (latest-only slot), never the last
    assert probe.wait_for(lambda: probe.snapshot() and probe.snapshot()[-1].stamp_ns == int(again[-1]),
                          timeout=20.0), node.output()
    assert 1 <= len(probe.snapshot()) <= 3


def test_missing_or_mismatched_checkpoint_fails_at_startup(tiny_ckpt: Path, start_node, tmp_path: Path) -> None:
    node = start_node("-p", f"model_path:={tmp_path / 'missing.pt'}")
    assert node.wait(60) == 2
    assert "file not found" in node.output() and "missing.pt" in node.output()

    node = start_node("-p", f"model_path:={tiny_ckpt}", "-p", "window:=30")
    assert node.wait(60) == 1
    out = node.output()
    assert "window T=60" in out and "window=30" in out

    layout_doc = yaml.safe_load(Path(HandLayout.default().source).read_text())
    layout_doc["name"] = "another_glove"
    layout_doc["regions"][0], layout_doc["regions"][1] = layout_doc["regions"][1], layout_doc["regions"][0]
    other_layout = tmp_path / "other_layout.yaml"
    other_layout.write_text(yaml.safe_dump(layout_doc))
    node = start_node("-p", f"model_path:={tiny_ckpt}", "-p", f"layout_path:={other_layout}")
    assert node.wait(60) == 1
    assert "fingerprint" in node.output()


def test_raw_uint16_glove_is_calibrated_and_needs_a_valid_calibration(tiny_ckpt: Path, start_node,
                                                                      probe: GraphProbe, tmp_path: Path) -> None:
    from biview_touch_ros.core.resources import config_path
    from biview_touch_ros.stream.glove_input import GloveCalibration

    example = config_path("calibration_example.yaml")
    node = start_node("-p", f"model_path:={tiny_ckpt}", "-p", "input_type:=uint16_multiarray")
    assert node.wait(60) == 1
    assert "needs a calibration" in node.output() and "calibration_path" in node.output()
    doc = yaml.safe_load(example.read_text())
    doc["power_law"]["b"] = -0.5
    bad = tmp_path / "bad_calibration.yaml"
    bad.write_text(yaml.safe_dump(doc))
    node = start_node("-p", f"model_path:={tiny_ckpt}", "-p", "input_type:=uint16_multiarray",
                      "-p", f"calibration_path:={bad}")
    assert node.wait(60) == 1
    assert f"{bad}: power_law.b" in node.output() and "out of bounds" in node.output()

    node = start_node("-p", f"model_path:={tiny_ckpt}", "-p", "input_type:=uint16_multiarray",
                      "-p", f"calibration_path:={example}", "-p", "stride:=10", *RELIABLE)
    ready(probe, node, input_type="uint16_multiarray")
    cal = GloveCalibration.load(example)
    n = T + 12
    left, right = frames(n, seed=8)
    raw_left, raw_right = cal.to_raw(left).astype(np.uint16), cal.to_raw(right).astype(np.uint16)
    raw_left[3, :2] = 4095  # two saturated readings
    probe.publish_frame("left", raw_left[0][:100], 0, input_type="uint16_multiarray")  # a wrong-width frame
    probe.publish_pairs(raw_left, raw_right, np.zeros(n, np.int64), rate_hz=60.0, input_type="uint16_multiarray")
    assert probe.wait_for(lambda: len(probe.snapshot()) >= 2, timeout=20.0), node.output()
    assert probe.wait_for(lambda: probe.status("inference").get("left.saturated_readings") == "2", timeout=5.0)
    inf = probe.status("inference")
    assert "calibration_example.yaml" in inf["calibration"] and inf["right.saturated_readings"] == "0"
    assert probe.wait_for(lambda: probe.status("inputs").get("left.dropped.wrong_width") == "1", timeout=5.0), \
        probe.status("inputs")
    # a runtime change to an invalid calibration is refused with the key path; the old one keeps serving
    ((ok, reason),) = probe.set_parameters({"calibration_path": str(bad)})
    assert not ok and "power_law.b" in reason
    assert "calibration_example.yaml" in probe.status("inference")["calibration"]
