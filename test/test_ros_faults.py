"""Faults that surface: a live node's /diagnostics and log over real DDS while its inputs go wrong.

Each test starts the node (a child process, own ROS_DOMAIN_ID, reliable QoS, diagnostics every
0.2 s), feeds both gloves from a thread at a steady wall-clock rate and changes what the feeder
sends while it runs: stamps all 0, the right glove half a period off the left (nothing pairs), stamp steps
longer than the stale gap (pairs, but no window ever fills), half the left frames of the wrong
width, 100 Hz stamps against a 60 Hz model, a publisher of the wrong message type. Each fault must
make a status non-OK within 2 s (ERROR once sustained) with a message that names it, and the
statuses return to OK once the gloves send good frames again.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import test_ros_node as base

from biview_touch_ros.ros.graph_probe import GraphProbe
from biview_touch_ros.ros.messages import frame_to_image, frame_to_multiarray

pytestmark = pytest.mark.ros
C, DT_NS, T0_NS, RELIABLE, ready = base.C, base.DT_NS, base.T0_NS, base.RELIABLE, base.ready
tiny_ckpt, start_node, probe = base.tiny_ckpt, base.start_node, base.probe  # the node tests' fixtures
PARTS = ("inputs", "sync", "inference", "staleness")
FAST_DIAG = ["-p", "diagnostics.period_s:=0.2", *RELIABLE]


class Feeder:
    """Publishes a frame per glove every 1 / rate_hz s on a thread; the attributes say what (changeable live).

    Attributes:
        step_ns: stamp increment per tick.
        right_offset_ns: right stamp - left stamp.
        zero_stamps: stamp every frame 0.
        left_fault: ``tick -> Image | None``: a message sent instead of the left frame on that tick.
    """

    def __init__(self, probe: GraphProbe, rate_hz: float = 60.0) -> None:
        self.probe = probe
        self.period = 1.0 / rate_hz
        self.step_ns = DT_NS
        self.right_offset_ns = 0
        self.zero_stamps = False
        self.left_fault: Callable[[int], object | None] | None = None
        self.stamp = T0_NS
        self.ticks = 0
        self._rng = np.random.default_rng(0)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="feeder", daemon=True)

    def __enter__(self) -> Feeder:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5.0)

    def _run(self) -> None:
        left_pub, right_pub = self.probe.publisher("left"), self.probe.publisher("right")
        t_next = time.monotonic()
        while not self._stop.is_set():
            self.stamp += self.step_ns
            ls = 0 if self.zero_stamps else self.stamp
            rs = 0 if self.zero_stamps else self.stamp + self.right_offset_ns
            fault = self.left_fault(self.ticks) if self.left_fault is not None else None
            left = fault if fault is not None else frame_to_image(self._frame(), ls, "left_glove")
            left_pub.publish(left)
            right_pub.publish(frame_to_image(self._frame(), rs, "right_glove"))
            self.ticks += 1
            t_next += self.period
            time.sleep(max(0.0, t_next - time.monotonic()))

    def _frame(self) -> np.ndarray:
        return self._rng.random(C, dtype=np.float32)


def levels(probe: GraphProbe) -> dict[str, int]:
    return {p: probe.status(p).get("level", -1) for p in PARTS}


def all_ok(probe: GraphProbe) -> bool:
    return all(v == 0 for v in levels(probe).values())


def explain(probe: GraphProbe, node) -> str:
    return "\n".join(f"{p}: {probe.status(p)}" for p in PARTS) + "\n--- node log ---\n" + node.output()[-6000:]


def good_then_check_ok(feeder: Feeder, probe: GraphProbe, node, timeout: float = 10.0) -> None:
    """The gloves send good frames again: every status returns to OK and predictions flow."""
    feeder.zero_stamps, feeder.right_offset_ns, feeder.step_ns, feeder.left_fault = False, 0, DT_NS, None
    probe.clear()
    t0 = time.monotonic()
    assert probe.wait_for(lambda: all_ok(probe) and len(probe.snapshot()) > 0, timeout), explain(probe, node)
    took = time.monotonic() - t0
    time.sleep(0.5)
    assert all_ok(probe), explain(probe, node)
    print(f"\nall OK after {took:.2f} s:", {p: probe.status(p)["message"] for p in PARTS})


# --------------------------------------------------------------------------------------------- tests


def test_stamp_zero_frames_are_not_ok_then_error_then_recover(tiny_ckpt: Path, start_node, probe: GraphProbe) -> None:
    """3 s of frames all stamped 0: inputs (drop fraction, duplicate / bad_stamp) and sync (no pair) WARN
    within 2 s and turn ERROR once sustained; inference says no prediction went out; then back to OK."""
    node = start_node("-p", f"model_path:={tiny_ckpt}", *FAST_DIAG, "-p", "diagnostics.stall_error_s:=2.0",
                      "-p", "diagnostics.drop_error_after_s:=1.5")
    ready(probe, node)
    with Feeder(probe) as feeder:
        good_then_check_ok(feeder, probe, node)  # healthy first: every status OK
        feeder.zero_stamps = True
        t0, last_good = time.monotonic(), feeder.stamp
        probe.clear()
        assert probe.wait_for(lambda: probe.status("inputs")["level"] > 0 and probe.status("sync")["level"] > 0,
                              2.0), explain(probe, node)
        warned_after = time.monotonic() - t0
        inputs, sync = probe.status("inputs"), probe.status("sync")
        assert "dropped left" in inputs["message"] and ("duplicate" in inputs["message"]
                                                         or "bad_stamp" in inputs["message"]), inputs
        assert "no pair for" in sync["message"] and "while both gloves send" in sync["message"], sync
        # sustained: ERROR (drop fraction after 1.5 s, the pair stall after 2 s)
        assert probe.wait_for(lambda: probe.status("inputs")["level"] == 2 and probe.status("sync")["level"] == 2,
                              3.5 - (time.monotonic() - t0)), explain(probe, node)
        time.sleep(max(0.0, 3.0 - (time.monotonic() - t0)))
        assert probe.wait_for(lambda: probe.status("inference")["level"] > 0, 1.0), explain(probe, node)
        inf = probe.status("inference")
        assert "no prediction for" in inf["message"], inf
        assert all(r.stamp_ns <= last_good for r in probe.snapshot())  # nothing from the stamp-0 frames
        inputs = probe.status("inputs")
        for side in ("left", "right"):
            dropped = int(inputs[f"{side}.dropped.duplicate"]) + int(inputs[f"{side}.dropped.bad_stamp"])
            assert dropped >= 150 and float(inputs[f"{side}.last_1s.drop_fraction"]) >= 0.95, inputs
        print(f"\nstamp 0: WARN after {warned_after:.2f} s;", {p: probe.status(p)["message"] for p in PARTS})
        good_then_check_ok(feeder, probe, node)
    out = node.output()
    assert "dropped a left frame (duplicate)" in out or "dropped a left frame (bad_stamp)" in out
    assert "sync: ERROR: no pair for" in out and "sync: back to OK" in out  # each level change logged once
    assert node.poll() is None


def test_stalls_pairs_then_predictions_then_recover(tiny_ckpt: Path, start_node, probe: GraphProbe) -> None:
    """Both gloves send but nothing pairs (right half a period off the left: 8.3 ms > slop 8 ms): sync WARN within 2 s.
    Pairs but no window ever fills (stamps 0.9 s apart > the stale gap): inference WARN, and the paired
    rate (1.1 Hz) is named against the model's 60 Hz. Then good frames: every status OK again."""
    node = start_node("-p", f"model_path:={tiny_ckpt}", *FAST_DIAG)
    ready(probe, node)
    with Feeder(probe) as feeder:
        good_then_check_ok(feeder, probe, node)
        feeder.right_offset_ns = DT_NS // 2  # half a period: 8.3 ms from both neighbours > slop 8 ms
        t0 = time.monotonic()
        assert probe.wait_for(lambda: "no pair for" in probe.status("sync").get("message", ""), 2.0), \
            explain(probe, node)
        sync = probe.status("sync")
        assert sync["level"] == 1 and "synchronizer dropped" in sync["message"] and "unmatched" in sync["message"]
        print(f"\nno pairs: WARN after {time.monotonic() - t0:.2f} s:", sync["message"])
        good_then_check_ok(feeder, probe, node)

        feeder.step_ns = 900_000_000
        t0 = time.monotonic()
        # overdue: window + stride pairs formed without a prediction, and 0.5 s (stall_warn_s) without one
        assert probe.wait_for(lambda: "no prediction for" in probe.status("inference").get("message", ""), 2.0), \
            explain(probe, node)
        warned_after, inference = time.monotonic() - t0, probe.status("inference")
        assert "pairs formed since, a window needs 65" in inference["message"], inference
        assert probe.status("sync")["level"] == 0  # pairs do form
        # the paired rate (from the pair stamps: 1.1 Hz) moves once most recent pairs are slow ones
        assert probe.wait_for(lambda: "differs from the model's 60.0 Hz" in probe.status("inputs")["message"], 5.0), \
            explain(probe, node)
        print(f"no windows: inference WARN after {warned_after:.2f} s:", inference["message"], "| then inputs:",
              probe.status("inputs")["message"])
        good_then_check_ok(feeder, probe, node, timeout=15.0)
    assert node.poll() is None


def test_high_drop_fraction_per_reason_then_recover(tiny_ckpt: Path, start_node, probe: GraphProbe) -> None:
    """Half of the left frames too wide (and one NaN frame): inputs WARN within 2 s naming wrong_width;
    both reasons are logged although they come within one throttle period (throttled per reason)."""
    node = start_node("-p", f"model_path:={tiny_ckpt}", *FAST_DIAG)
    ready(probe, node)
    wide = frame_to_image(np.zeros(C + 3, np.float32), T0_NS, "left_glove")
    nan = np.zeros(C, np.float32)
    nan[5] = np.nan
    nan_msg = frame_to_image(nan, T0_NS, "left_glove")
    with Feeder(probe) as feeder:
        good_then_check_ok(feeder, probe, node)
        start = feeder.ticks
        feeder.left_fault = lambda i: nan_msg if i == start + 31 else (wide if i % 2 else None)
        t0 = time.monotonic()
        assert probe.wait_for(lambda: "wrong_width" in probe.status("inputs").get("message", ""), 2.0), \
            explain(probe, node)
        warned_after = time.monotonic() - t0
        assert probe.status("inputs")["level"] == 1 and "dropped left" in probe.status("inputs")["message"]
        time.sleep(1.2)  # a full window of the fault
        inputs = probe.status("inputs")
        assert inputs["level"] == 1 and "dropped left" in inputs["message"], inputs
        assert float(inputs["left.last_1s.drop_fraction"]) == pytest.approx(0.5, abs=0.1), inputs
        assert inputs["right.last_1s.drop_total"] == "0"
        print(f"\nhalf too wide: WARN after {warned_after:.2f} s:", inputs["message"])
        good_then_check_ok(feeder, probe, node)
    out = node.output()
    assert "dropped a left frame (wrong_width)" in out and "dropped a left frame (non_finite)" in out, out
    assert out.count("dropped a left frame (wrong_width)") == 1  # the rest held back by the per-reason throttle
    assert node.poll() is None


def test_100hz_input_against_a_60hz_model_warns(tiny_ckpt: Path, start_node, probe: GraphProbe) -> None:
    node = start_node("-p", f"model_path:={tiny_ckpt}", *FAST_DIAG)
    ready(probe, node)
    with Feeder(probe, rate_hz=100.0) as feeder:
        feeder.step_ns = 10_000_000
        assert probe.wait_for(lambda: "differs from the model" in probe.status("inputs").get("message", ""), 3.0), \
            explain(probe, node)
        time.sleep(2.5)  # steady state: the rate meters have filled; only the mismatch remains
        inputs = probe.status("inputs")
        assert inputs["level"] == 1
        assert inputs["message"] == "paired input rate 100.0 Hz differs from the model's 60.0 Hz by 67 % " \
                                    "(tolerance 5 %)", inputs
        assert {p: probe.status(p)["level"] for p in ("sync", "inference", "staleness")} == {
            "sync": 0, "inference": 0, "staleness": 0}, explain(probe, node)
        assert float(inputs["pair_rate_hz"]) == pytest.approx(100.0, rel=0.02)
        assert float(inputs["model_rate_hz"]) == 60.0
        print("\n100 Hz:", inputs["message"])
    assert probe.wait_for(lambda: "paired input rate 100.0 Hz" in node.output(), 3.0)
    assert "input rate: paired input rate 100.0 Hz differs from the model's 60.0 Hz" in node.output()
    assert node.poll() is None


def test_topic_type_mismatch_is_named(tiny_ckpt: Path, start_node, probe: GraphProbe) -> None:
    """A Float32MultiArray publisher on the left topic of an Image node: its type and node are named."""
    node = start_node("-p", f"model_path:={tiny_ckpt}", *FAST_DIAG)
    wrong = probe.publisher("left", "float32_multiarray")
    right = probe.publisher("right")
    assert probe.wait_for(lambda: right.get_subscription_count() > 0 and probe.diagnostics_count > 0, 60.0), \
        node.output()
    for i in range(20):
        wrong.publish(frame_to_multiarray(np.zeros(C, np.float32)))
        right.publish(frame_to_image(np.zeros(C, np.float32), T0_NS + i * DT_NS, "right_glove"))
        time.sleep(0.05)
    assert probe.wait_for(lambda: "std_msgs/msg/Float32MultiArray" in probe.status("inputs").get("message", ""),
                          10.0), explain(probe, node)
    inputs = probe.status("inputs")
    assert inputs["level"] == 2, inputs  # nothing readable arrives from the left glove
    assert "type mismatch on /left/taxels" in inputs["message"] and "biview_probe" in inputs["message"]
    assert "expected sensor_msgs/msg/Image" in inputs["message"]
    assert inputs["left.received"] == "0"
    print("\ntype mismatch:", inputs["message"])
    assert probe.wait_for(lambda: "type mismatch on /left/taxels" in node.output(), 3.0)
    assert node.output().count("type mismatch on /left/taxels: a publisher sends") == 1  # logged once
    assert node.poll() is None
