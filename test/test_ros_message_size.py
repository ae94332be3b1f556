"""Message size is bounded: oversized glove messages are dropped before conversion and the memory they grew returns.

Unit part: :func:`~biview_touch_ros.ros.frame_intake.decode_frame` refuses a message of more than
``oversize_factor`` x a frame's values as ``oversized`` (Image, Float32MultiArray, raw counts against
the calibration's wiring width) and leaves a slightly wrong one to ``wrong_width``.

Over DDS: the node (child process, ``float32_multiarray``, reliable QoS at node.yaml's depth) gets
a burst of 16 MB messages on both gloves between normal frames; each is counted as ``oversized``,
the subscriptions are recreated once the burst is over, the node's RSS returns to within
:data:`KEPT_BOUND_MB` of its value before the burst (within 15 s of the first release: a loaded
machine's executor may lag and release mid-burst, then again), and predictions resume.
"""

from __future__ import annotations

import array
import time
from pathlib import Path

import numpy as np
import pytest
import test_ros_node as base
from std_msgs.msg import Float32MultiArray

from biview_touch_ros.core.frame_faults import FrameError
from biview_touch_ros.ros.frame_intake import decode_frame
from biview_touch_ros.ros.graph_probe import GraphProbe
from biview_touch_ros.ros.messages import frame_to_image, frame_to_multiarray, raw_to_int_multiarray

tiny_ckpt, start_node, probe = base.tiny_ckpt, base.start_node, base.probe  # the node tests' fixtures
C, T = base.C, base.T
KIND = "float32_multiarray"
BURST, VALUES = 20, 4_000_000  # 16 MB each
KEPT_BOUND_MB = 64.0  # README "When inputs go wrong": RSS after an oversized burst within this of before


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise AssertionError(f"no VmRSS for pid {pid}")


def _reason(msg, calibration=None, factor: float = 2.0) -> str:
    try:
        decode_frame(msg, C, calibration, "left/taxels", lambda: 1, factor)
    except FrameError as exc:
        return exc.reason
    return "ok"


def test_decode_frame_refuses_oversized_messages_before_conversion() -> None:
    from biview_touch_ros.stream.glove_input import load_calibration

    big = np.zeros(2 * C + 1, np.float32)
    assert _reason(frame_to_multiarray(big)) == "oversized"
    assert _reason(frame_to_multiarray(np.zeros(C + 3, np.float32))) == "wrong_width"  # within the margin
    assert _reason(frame_to_multiarray(np.zeros(C, np.float32))) == "ok"
    assert _reason(frame_to_image(big, 1, "l")) == "oversized"
    assert _reason(frame_to_image(np.zeros(C + 3, np.float32), 1, "l")) == "wrong_width"
    assert _reason(frame_to_multiarray(big), factor=3.0) == "wrong_width"  # the margin is the parameter's
    cal = load_calibration(str(Path(__file__).resolve().parents[1] / "config" / "calibration_example.yaml"),
                           input_type="uint16_multiarray")
    w = cal.wiring_width
    assert _reason(raw_to_int_multiarray(np.zeros(2 * w + 1, np.uint16), "uint16_multiarray"), cal) == "oversized"
    assert _reason(raw_to_int_multiarray(np.zeros(w + 1, np.uint16), "uint16_multiarray"), cal) == "wrong_width"
    try:
        decode_frame(frame_to_multiarray(big), C, None, "left/taxels", lambda: 1, 2.0)
    except FrameError as exc:
        assert str(exc) == (f"left/taxels: message carries {2 * C + 1} values, more than oversize_factor 2 x the "
                            f"{C} of a frame; dropped before conversion")


@pytest.mark.ros
def test_oversized_burst_is_dropped_counted_and_its_memory_returns(tiny_ckpt: Path, start_node,
                                                                    probe: GraphProbe) -> None:
    node = start_node("-p", f"model_path:={tiny_ckpt}", "-p", f"input_type:={KIND}", "-p", "qos.profile:=reliable",
                      "-p", "diagnostics.period_s:=0.2", "-p", "oversize_release_s:=0.5")
    base.ready(probe, node, input_type=KIND)
    n = T + 30
    left, right = base.frames(n, seed=8)
    probe.publish_pairs(left, right, np.zeros(n, np.int64), rate_hz=60.0, input_type=KIND)
    assert probe.wait_for(lambda: len(probe.snapshot()) >= 2, 20.0), node.output()[-3000:]
    time.sleep(0.5)
    before = rss_mb(node.pid)
    msg = Float32MultiArray()
    msg.data = array.array("f", bytes(4 * VALUES))
    pubs = [probe.publisher(s, KIND) for s in ("left", "right")]
    for i in range(BURST):
        pubs[i % 2].publish(msg)
        time.sleep(0.05)
    del msg
    assert probe.wait_for(lambda: node.output().count("re-subscribed to release") >= 2, 20.0), node.output()[-3000:]
    t_end = time.monotonic()  # under load a slow executor may release mid-burst, then again after it
    probe.wait_for(lambda: rss_mb(node.pid) - before < KEPT_BOUND_MB, 15.0, period=0.2)
    after, took = rss_mb(node.pid), time.monotonic() - t_end
    count0 = len(probe.snapshot())
    probe.publish_pairs(left, right, np.zeros(n, np.int64), rate_hz=60.0, input_type=KIND)
    assert probe.wait_for(lambda: len(probe.snapshot()) >= count0 + 2, 20.0), node.output()[-3000:]
    assert probe.wait_for_diagnostics(2)
    inputs = probe.status("inputs")
    dropped = {s: int(inputs[f"{s}.dropped.oversized"]) for s in ("left", "right")}
    assert all(v >= 1 for v in dropped.values()), inputs
    assert int(inputs["left.dropped.wrong_width"]) == 0
    assert "dropped a left frame (oversized)" in node.output() or "dropped a right frame (oversized)" in node.output()
    print(f"\nRSS before {before:.0f} MB, after the burst {after:.0f} MB ({took:.1f} s after two releases); "
          f"oversized dropped {dropped}")
    assert after - before < KEPT_BOUND_MB, f"RSS {before:.0f} MB -> {after:.0f} MB after {BURST} x 16 MB messages"
    assert node.poll() is None
