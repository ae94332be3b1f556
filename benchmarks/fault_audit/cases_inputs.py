"""Fault-audit cases of the glove inputs (issue 32): impossible readings, saturation, overflowing calibrations,
frames lost without a count, a stride above the window.

Real parts: the node as a child process over DDS (its own ROS_DOMAIN_ID from ``BIVIEW_TEST_DOMAINS`` FIRST:COUNT,
default 216:5; reliable QoS, diagnostics every 0.2 s) fed by a :class:`~biview_touch_ros.ros.graph_probe.GraphProbe`,
real calibration / node.yaml files, a real rosbag2 bag through ``replay``, the stream pipeline itself. Each case
observes and returns an :class:`~fault_audit.outcome.Outcome`; the tests (``test/test_input_ranges.py``) assert.
"""

from __future__ import annotations

import itertools
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import yaml

from fault_audit.outcome import Case, Outcome

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "test"))  # the tests' helpers (tiny checkpoint, bag writer)

EXAMPLE = REPO / "config" / "calibration_example.yaml"
C = 290
T0 = 1_700_000_000_000_000_000
PERIOD = 16_666_667
_first, _count = (int(v) for v in os.environ.get("BIVIEW_TEST_DOMAINS", "216:5").split(":"))
_domains = itertools.cycle(range(_first, _first + _count))
FAST = ["-p", "diagnostics.period_s:=0.2", "-p", "qos.profile:=reliable", "-p", "qos.depth:=200"]


def _ckpt(workdir: Path) -> Path:
    from test_ros_node import make_tiny_checkpoint

    return make_tiny_checkpoint(workdir / "tiny.pt", seed=1)


def _node_run(workdir: Path, params: list[str], input_type: str, feed: Callable, seconds: float = 4.0) -> dict:
    """Start the node over DDS, feed it for ``seconds`` with ``feed(probe, tick)`` at 60 Hz; what it published."""
    from biview_touch_ros.ros.graph_probe import GraphProbe
    from biview_touch_ros.ros.processes import ManagedProcess, executable, ros_env

    dom = next(_domains)
    ckpt = _ckpt(workdir)
    cmd = [*executable("inference_node"), "--ros-args", "-p", f"model_path:={ckpt}", "-p",
           f"input_type:={input_type}", *FAST, *params]
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    qos = QoSProfile(depth=200, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)
    with ManagedProcess(cmd, ros_env(dom), workdir / "node.log", "inference_node") as node, \
            GraphProbe(dom, qos=qos) as probe:
        if not probe.wait_for_node(timeout=90.0, input_type=input_type):
            return {"up": False, "rc": node.poll(), "log": node.output()[-2000:]}
        time.sleep(0.3)
        t0, tick = time.monotonic(), 0
        while time.monotonic() - t0 < seconds:
            feed(probe, tick)
            tick += 1
            time.sleep(max(0.0, t0 + tick / 60.0 - time.monotonic()))
        probe.wait_for_diagnostics(2, timeout=5.0)
        preds = probe.snapshot()
        return {"up": True, "rc": node.poll(), "inputs": probe.status("inputs"), "predictions": len(preds),
                "nan": sum(any(not math.isfinite(v) for v in p.values.values()) for p in preds),
                "log": node.output()[-2000:]}


def _node_outcome(r: dict, want: str, predictions_ok: bool = False) -> Outcome:
    if not r["up"]:
        return Outcome(handled=False, crashed=r["rc"] is not None, note=f"node did not come up: {r['log'][-300:]}")
    msg = r["inputs"].get("message", "")
    served = r["predictions"] > 0 and not predictions_ok
    handled = want in msg and r["inputs"].get("level", 0) >= 1 and not served and r["nan"] == 0
    return Outcome(handled=handled, crashed=r["rc"] is not None, nan_published=r["nan"],
                   note=f"inputs level {r['inputs'].get('level')}: {msg[:220]}; {r['predictions']} predictions")


# ----------------------------------------------------------------------------- over DDS


def float_1e25(workdir: Path) -> Outcome:
    """Finite but absurd readings (1e25) on a float32_multiarray glove."""
    rng = np.random.default_rng(0)

    def feed(probe, tick: int) -> None:
        probe.publish_frame("left", np.full(C, 1e25, np.float32), 0, "float32_multiarray")
        probe.publish_frame("right", rng.random(C, dtype=np.float32), 0, "float32_multiarray")

    return _node_outcome(_node_run(workdir, [], "float32_multiarray", feed), "out_of_range")


def counts_beyond_adc(workdir: Path) -> Outcome:
    """Counts of 5000 and 65535 on a 12-bit ADC (uint16_multiarray + the example calibration)."""
    rng = np.random.default_rng(1)

    def feed(probe, tick: int) -> None:
        bad = rng.integers(0, 4096, C)
        bad[tick % C] = 5000 if tick % 2 else 65535
        probe.publish_frame("left", bad.astype(np.uint16), 0, "uint16_multiarray")
        probe.publish_frame("right", rng.integers(0, 4096, C).astype(np.uint16), 0, "uint16_multiarray")

    r = _node_run(workdir, ["-p", f"calibration_path:={EXAMPLE}"], "uint16_multiarray", feed)
    return _node_outcome(r, "out_of_range")


def all_saturated(workdir: Path) -> Outcome:
    """Every left frame saturated (4095 on every taxel): served, but /diagnostics must WARN naming the hand."""
    rng = np.random.default_rng(2)

    def feed(probe, tick: int) -> None:
        probe.publish_frame("left", np.full(C, 4095, np.uint16), 0, "uint16_multiarray")
        probe.publish_frame("right", rng.integers(0, 3000, C).astype(np.uint16), 0, "uint16_multiarray")

    r = _node_run(workdir, ["-p", f"calibration_path:={EXAMPLE}"], "uint16_multiarray", feed)
    return _node_outcome(r, "persistent saturation: left glove 100%", predictions_ok=True)


def headerless_bursts(workdir: Path) -> Outcome:
    """Headerless frames in bursts of 5 every 83 ms with ``resample: true``: the frames the grid never uses."""
    rng = np.random.default_rng(3)

    def feed(probe, tick: int) -> None:
        if tick % 5 == 0:
            for _ in range(5):
                for side in ("left", "right"):
                    probe.publish_frame(side, rng.random(C, dtype=np.float32), 0, "float32_multiarray")

    r = _node_run(workdir, ["-p", "resample:=true"], "float32_multiarray", feed)
    return _node_outcome(r, "resampled_away", predictions_ok=True)


# ----------------------------------------------------------------------------- files and the pipeline


def _calibration_case(workdir: Path, change: Callable[[dict], None], key: str) -> Outcome:
    from biview_touch_ros.core.schema import ConfigError
    from biview_touch_ros.stream.glove_input import load_calibration

    doc = yaml.safe_load(EXAMPLE.read_text())
    change(doc)
    path = workdir / "calibration_bad.yaml"
    path.write_text(yaml.safe_dump(doc))
    try:
        load_calibration(path, input_type="uint16_multiarray")
    except ConfigError as exc:
        text = str(exc)
        return Outcome(handled=str(path) in text and key in text and " at count " in text, note=text[:240])
    return Outcome(handled=False, note="accepted")


def power_law_b(workdir: Path) -> Outcome:
    """``power_law.b: 0.01``: float32 overflow at mid counts."""
    return _calibration_case(workdir, lambda d: d["power_law"].update(b=0.01), "power_law.b")


def linear_gain(workdir: Path) -> Outcome:
    """A linear gain of 1e300."""
    def change(d: dict) -> None:
        d.pop("power_law")
        d["linear"] = {"offset": 0.0, "gain": 1e300}

    return _calibration_case(workdir, change, "linear.gain")


def _stride_case(stride: int) -> Callable[[Path], Outcome]:
    def run(workdir: Path) -> Outcome:
        from biview_touch_ros.core.schema import ConfigError
        from biview_touch_ros.stream.settings import INFERENCE_NODE, NodeSettings

        doc = yaml.safe_load((REPO / "config" / "node.yaml").read_text())
        doc[INFERENCE_NODE]["ros__parameters"]["stride"] = stride
        path = workdir / "node.yaml"
        path.write_text(yaml.safe_dump(doc))
        try:
            NodeSettings.load(path)
        except ConfigError as exc:
            return Outcome(handled="stride" in str(exc) and "window" in str(exc), note=str(exc)[:240])
        return Outcome(handled=False, note=f"stride {stride} with a 60-frame window accepted")

    return run


def lost_frames(workdir: Path) -> Outcome:
    """Sample-stamped (Image) frames with 5 of 300 missing: counted as ``lost``, online and offline."""
    from biview_touch_ros.stream.pipeline import StreamPipeline, stream_recording
    from biview_touch_ros.stream.settings import StreamSettings

    keep = np.ones(300, bool)
    keep[[40, 41, 120, 200, 250]] = False
    stamps = (T0 + np.arange(300, dtype=np.int64) * PERIOD)[keep]
    frames = np.full((stamps.size, C), 0.3, np.float32)
    settings = StreamSettings.from_node_config()
    pipe = StreamPipeline.from_settings(settings, C)
    list(stream_recording(pipe, stamps, frames, stamps, frames))
    lost = pipe.drops.get("left", "lost")
    return Outcome(handled=lost == 5, data_lost=lost != 5, note=f"pipeline drops {pipe.drops.as_dict()}")


def replay_raw_bag(workdir: Path) -> Outcome:
    """``replay`` of a raw uint16 bag with counts beyond the ADC: dropped and counted per topic, the rest used."""
    from test_bagio import TS, write_bag

    from biview_touch_ros import cli

    raw = "std_msgs/msg/UInt16MultiArray"
    L, D = TS.types["std_msgs/msg/MultiArrayLayout"], TS.types["std_msgs/msg/MultiArrayDimension"]
    rng = np.random.default_rng(4)
    msgs = []
    for i in range(240):
        for topic in ("/glove/left/taxels", "/glove/right/taxels"):
            counts = rng.integers(100, 3000, C)
            if topic.startswith("/glove/left") and i % 20 == 0:
                counts[3] = 5000
            msgs.append((topic, raw, T0 + i * PERIOD, TS.types[raw](
                layout=L(dim=[D(label="taxels", size=C, stride=C)], data_offset=0), data=counts.astype(np.uint16))))
    bag = write_bag(workdir / "raw_bag", msgs)
    out = workdir / "replay"
    rc = cli.main(["replay", str(bag), "--out", str(out), "--model", str(_ckpt(workdir)), "--calibration",
                   str(EXAMPLE)])
    import json

    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    drops = summary.get("frame_drops", {})
    n = drops.get("/glove/left/taxels", {}).get("out_of_range", 0)
    return Outcome(handled=rc == 0 and n == 12, crashed=rc not in (0, 1, 2), data_lost=n != 12,
                   note=f"rc {rc}; frame_drops {drops}; pipeline_drops {summary.get('pipeline_drops')}")


CASES: list[Case] = [
    Case("inputs", "float32 glove reads 1e25 (node over DDS)", float_1e25),
    Case("inputs", "counts 5000 / 65535 on a 12-bit ADC (node over DDS)", counts_beyond_adc),
    Case("inputs", "every frame saturated at 4095 (node over DDS)", all_saturated),
    Case("inputs", "headerless bursts with resample: true (node over DDS)", headerless_bursts),
    Case("inputs", "calibration power_law.b 0.01 overflows float32", power_law_b),
    Case("inputs", "calibration linear.gain 1e300 overflows float32", linear_gain),
    Case("inputs", "stride 61 with a 60-frame window", _stride_case(61)),
    Case("inputs", "stride 1000 with a 60-frame window", _stride_case(1000)),
    Case("inputs", "5 of 300 sample-stamped frames missing", lost_frames),
    Case("inputs", "replay of a raw bag with counts beyond the ADC", replay_raw_bag),
]
