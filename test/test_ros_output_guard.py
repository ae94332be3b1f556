"""No non-finite prediction is ever published: withheld, counted, ``/diagnostics`` ERROR naming it, then OK.

Two real set-ups with the tiny checkpoint, whose forward overflows float32 on readings of 1e25
(finite inputs, all-NaN outputs):

* in process: a real InferenceNode (own executor thread, own ROS_DOMAIN_ID) is handed windows at its
  worker (the output check must hold whatever the input checks upstream let through); a
  GraphProbe over DDS records what it publishes;
* over DDS: the node as a child process with a ``float32_multiarray`` glove sending 1e25 readings,
  then normal ones.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import test_ros_node as base

from biview_touch_ros.ros.graph_probe import GraphProbe

pytestmark = pytest.mark.ros
tiny_ckpt, start_node, probe = base.tiny_ckpt, base.start_node, base.probe  # the node tests' fixtures
C, T, T0_NS, DT_NS = base.C, base.T, base.T0_NS, base.DT_NS
HUGE = 1e25  # finite float32; the tiny model's normalisation and attention overflow on it
HOLD_S = 1.0


@pytest.fixture
def live_node(tiny_ckpt: Path, ros_domain_id: int) -> Iterator:
    """A configured, active InferenceNode in this process, spinning on its own thread."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from biview_touch_ros.ros.inference_node import InferenceNode

    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros_domain_id)
    overrides = {"model_path": str(tiny_ckpt), "autostart": False, "diagnostics.period_s": 0.2,
                 "diagnostics.output_error_hold_s": HOLD_S, "qos.profile": "reliable", "markers.enabled": False}
    node = InferenceNode(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])
    assert node.autostart()
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    try:
        yield node
    finally:
        executor.shutdown(timeout_sec=2.0)
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        thread.join(2.0)


def submit(node, value: float | None, index: int, seed: int = 0) -> None:
    """One window straight into the node's worker: every reading ``value`` (None: random 0..1)."""
    from biview_touch_ros.ros.telemetry import TimedJob
    from biview_touch_ros.stream.pipeline import WindowJob

    rng = np.random.default_rng(seed + index)
    win = [rng.random((T, C), dtype=np.float32) if value is None else np.full((T, C), value, np.float32)
           for _ in range(2)]
    stamps = T0_NS + DT_NS * (np.arange(T, dtype=np.int64) + index)
    job = WindowJob(index=index, generation=node._pipeline.generation, stamp_ns=int(stamps[-1]), left=win[0],
                    right=win[1], left_stamps=stamps, right_stamps=stamps.copy(), pair_index=np.arange(T) + index)
    now = time.monotonic()
    node._worker.submit(TimedJob(job, now, now, now, now))
    assert node._worker.wait_idle(20.0)


def inference(probe: GraphProbe) -> dict:
    return probe.status("inference")


def all_finite(probe: GraphProbe) -> bool:
    return all(np.isfinite(v) for r in probe.snapshot() for v in r.values.values())


def test_worker_withholds_non_finite_predictions_and_diagnostics_error_then_ok(live_node, probe: GraphProbe) -> None:
    node = live_node
    assert probe.wait_for_node(timeout=30.0), "the in-process node did not come up"
    time.sleep(0.3)
    for i in range(3):
        submit(node, HUGE, i)
    t_last = time.monotonic()  # the last window withheld
    time.sleep(0.3)
    assert probe.snapshot() == [], [r.values for r in probe.snapshot()][:1]  # nothing published
    assert node._tm.withheld == 3 and node._tm.inferences == 0
    assert probe.wait_for(lambda: inference(probe).get("level") == 2, 2.0), inference(probe)
    inf = inference(probe)
    assert "model output non-finite: 3 windows withheld" in inf["message"] and inf["withheld_non_finite"] == "3", inf
    submit(node, None, 10)  # finite again: published
    assert probe.wait_for(lambda: len(probe.snapshot()) == 1, 5.0)
    assert all_finite(probe)
    assert probe.wait_for(lambda: inference(probe).get("level") == 0, HOLD_S + 3.0), inference(probe)
    ok_after = time.monotonic() - t_last
    assert ok_after >= HOLD_S - 0.3, f"ERROR not held: OK {ok_after:.2f} s after the last withheld window"
    assert inference(probe)["withheld_non_finite"] == "3"
    print(f"\nERROR held {ok_after:.2f} s after the last non-finite window (hold {HOLD_S} s)")


def test_huge_float_readings_never_publish_nan_over_dds(tiny_ckpt: Path, start_node, probe: GraphProbe) -> None:
    """1e25 on a float32_multiarray glove: nothing non-finite is published; the node says where it stopped
    them (inputs ``out_of_range`` drops, or the output check's ERROR); good frames serve again."""
    kind = "float32_multiarray"
    node = start_node("-p", f"model_path:={tiny_ckpt}", "-p", f"input_type:={kind}", "-p", "stride:=5",
                      "-p", "diagnostics.period_s:=0.2", "-p", "diagnostics.output_error_hold_s:=3.0",
                      *base.RELIABLE)
    base.ready(probe, node, input_type=kind)
    n = T + 20
    huge = np.full((n, C), HUGE, np.float32)
    probe.publish_pairs(huge, huge, np.zeros(n, np.int64), rate_hz=60.0, input_type=kind)
    assert probe.wait_for_diagnostics(2)
    assert all_finite(probe), "a non-finite prediction was published"
    inputs, inf = probe.status("inputs"), inference(probe)
    stopped_in = int(inputs.get("left.dropped.out_of_range", "0")) + int(inf.get("withheld_non_finite", "0"))
    assert stopped_in > 0, (inputs, inf, node.output()[-3000:])
    if int(inf.get("withheld_non_finite", "0")):
        assert inf["level"] == 2 and "model output non-finite" in inf["message"], inf
    left, right = base.frames(n, seed=5)
    probe.publish_pairs(left, right, np.zeros(n, np.int64), rate_hz=60.0, input_type=kind)
    assert probe.wait_for(lambda: len(probe.snapshot()) >= 3, 20.0), node.output()[-3000:]
    assert all_finite(probe)
    assert probe.wait_for(lambda: inference(probe).get("level") == 0, 3.0 + 5.0), inference(probe)
    assert node.poll() is None
