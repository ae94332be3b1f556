"""Rate-aware settling in the live node over real DDS, and the /diagnostics that say where the latency goes.

One node process (its own ROS_DOMAIN_ID, reliable QoS, the tiny checkpoint of the node tests), fed
gloves 1 ms apart: with ``sync.rate_aware`` (node.yaml's default) every window's last pair is
released by the arrival of its own second frame, so the ``sync_wait`` stage is exactly 0; with the old
rule it waits for the next left frame. The cross-key rule (jitter below the period) is enforced on
runtime changes too.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import test_ros_node as base

from biview_touch_ros.ros.diagnostics import LATENCY_STAGES
from biview_touch_ros.ros.graph_probe import GraphProbe

pytestmark = pytest.mark.ros
C, T, DT_NS, T0_NS, RELIABLE, ready = base.C, base.T, base.DT_NS, base.T0_NS, base.RELIABLE, base.ready
tiny_ckpt, start_node, probe = base.tiny_ckpt, base.start_node, base.probe  # the node tests' fixtures
STRIDE = 5
OFFSET_NS = 1_000_000  # the right glove 1 ms after the left


def publish_offset(probe: GraphProbe, n: int, first: int, seed: int) -> list[int]:
    """n frames per glove at 60 Hz, the right one stamped (and sent) after the left; returns the right stamps."""
    rng = np.random.default_rng(seed)
    t0 = time.monotonic()
    stamps = []
    for i in range(n):
        stamp = T0_NS + (first + i) * DT_NS
        probe.publish_frame("left", rng.random(C, dtype=np.float32), stamp)
        probe.publish_frame("right", rng.random(C, dtype=np.float32), stamp + OFFSET_NS)
        stamps.append(stamp + OFFSET_NS)
        time.sleep(max(0.0, t0 + (i + 1) * DT_NS / 1e9 - time.monotonic()))
    return stamps


def test_near_simultaneous_gloves_pair_on_arrival_and_the_latency_stages_are_reported(
        tiny_ckpt: Path, start_node, probe: GraphProbe) -> None:
    node = start_node("-p", f"model_path:={tiny_ckpt}", "-p", f"stride:={STRIDE}", "-p", "diagnostics.period_s:=0.2",
                      "-p", "markers.enabled:=false", *RELIABLE)
    ready(probe, node)
    n = T + 3 * STRIDE
    right = publish_offset(probe, n, 0, seed=1)
    assert probe.wait_for(lambda: len(probe.snapshot()) >= 1, timeout=20.0), node.output()
    time.sleep(0.5)
    # a window's stamp is its last pair's: the later (right) frame's
    assert {r.stamp_ns for r in probe.snapshot()} <= {right[i] for i in range(T - 1, n, STRIDE)}
    assert probe.wait_for_diagnostics(2)
    inf, sync = probe.status("inference"), probe.status("sync")
    for key in ("latency_minus_inference_ms", *(f"stage_ms.{s}" for s in LATENCY_STAGES)):
        for q in ("p50", "p99"):
            assert np.isfinite(float(inf[f"{key}.{q}"])), (key, inf)
    assert inf["stage_ms.sync_wait.p99"] == "0.000", inf  # released by its own second frame, every window
    # per window, stamp -> publish = inference + the rest: 0 <= rest <= stamp -> publish
    assert 0.0 <= float(inf["latency_minus_inference_ms.p50"]) <= float(inf["latency_ms.p50"]), inf
    assert (sync["left.min_spacing_ms"], sync["right.min_spacing_ms"]) == ("12.667", "12.667")  # 60 Hz - 4 ms
    assert (sync["left.spacing_violations"], sync["right.spacing_violations"]) == ("0", "0")
    assert sync["level"] == 0 and int(sync["pairs"]) == n

    # the jitter bound must stay below the period, on runtime changes too (the value is kept)
    (ok, reason), = probe.set_parameters({"sync.jitter_ms": 17.0})
    assert not ok and "sync.jitter_ms = 17 ms is not below the frame period 16.667 ms" in reason, reason
    (ok, reason), = probe.set_parameters({"frame_rate_hz": 250.0})
    assert not ok and "sync.jitter_ms = 4 ms is not below the frame period 4.000 ms" in reason, reason
    assert probe.get_parameters(["sync.jitter_ms", "frame_rate_hz"]) == {"sync.jitter_ms": 4.0,
                                                                         "frame_rate_hz": 60.0}

    # the old rule: each pair waits for the next left frame (the pipeline is rebuilt)
    assert probe.set_parameters({"sync.rate_aware": False}) == [(True, "")]
    before = int(inf["inferences"])
    publish_offset(probe, n, n + 60, seed=2)
    assert probe.wait_for(lambda: int(probe.status("inference").get("inferences", 0)) > before, timeout=20.0), \
        node.output()
    time.sleep(0.5)
    assert probe.wait_for_diagnostics(2)
    inf, sync = probe.status("inference"), probe.status("sync")
    assert sync["left.min_spacing_ms"] == "0.000"  # 1 ns
    assert float(inf["stage_ms.sync_wait.p99"]) > 1.0, inf
    assert node.poll() is None


def test_spacing_violations_warn_while_recent_and_the_stages_are_listed() -> None:
    """/diagnostics without a node: recent spacing violations are a sync WARN naming the spacing now in force;
    once they are older than drop_window_s the status is OK again, the counts stay."""
    from biview_touch_ros.ros.diagnostics import NodeHealth, build_diagnostics, diagnostics_to_dict

    sync = {"pairs": 9, "resets": 0, "dropped": {"left": {}, "right": {}}, "queued": {"left": 0, "right": 0},
            "spacing_violations": {"left": 2, "right": 0}, "min_spacing_ns": {"left": 9_000_000, "right": 9_000_000}}
    base = dict(node_name="n", stamp_ns=1, nominal_rate_hz=60.0, min_rate_fraction=0.5,
                rates_hz={"left": 60.0, "right": 60.0}, received={"left": 9, "right": 9},
                frame_drops={"left": {}, "right": {}}, sync=sync, buffer_fill={"left": 9, "right": 9}, window=60,
                stride=5, model_id="m", inferences=1, slot_dropped=0, discarded_after_reset=0, inference_failures=0,
                inference_ms=(20.0, 25.0), latency_ms=(22.0, 28.0), stale={"left": False, "right": False},
                waiting={"left": False, "right": False}, since_last_frame_s={"left": 0.01, "right": 0.01},
                stale_policy="stop", pipeline_resets=0, last_reset_reason="", last_reload="loaded m",
                reload_failed=False, overhead_ms=(2.0, 3.0),
                stage_ms={k: (0.5, 1.0) for k in LATENCY_STAGES})
    recent = diagnostics_to_dict(build_diagnostics(NodeHealth(**base, spacing_window={"left": 2})))["n: sync"]
    assert recent["level"] == 1
    assert recent["message"].startswith("frames closer than the minimum spacing in the last 1 s: left 2 (now "
                                        "settling on 9.000 ms)"), recent
    later = diagnostics_to_dict(build_diagnostics(NodeHealth(**base, spacing_window={"left": 0})))
    assert later["n: sync"]["level"] == 0
    assert (later["n: sync"]["left.spacing_violations"], later["n: sync"]["left.min_spacing_ms"]) == ("2", "9.000")
    inf = later["n: inference"]
    assert (inf["latency_minus_inference_ms.p50"], inf["latency_minus_inference_ms.p99"]) == ("2.000", "3.000")
    assert [k for k in inf if k.startswith("stage_ms.")] == [f"stage_ms.{s}.p{q}" for s in LATENCY_STAGES
                                                             for q in (50, 99)]


def test_fault_monitor_counts_spacing_violations_over_the_drop_window() -> None:
    from biview_touch_ros.ros.diagnostics import FaultLimits, FaultMonitor

    mon = FaultMonitor(FaultLimits(drop_window_s=1.0), active_s=0.5, now=0.0)

    def sample(t: float, left: int) -> dict[str, int]:
        mon.sample(t, {"left": 0, "right": 0}, {}, {"spacing_violations": {"left": left, "right": 0}})
        return dict(mon.spacing_window)

    assert sample(0.0, 0) == {"left": 0, "right": 0}
    assert sample(0.5, 2) == {"left": 2, "right": 0}
    assert sample(1.2, 3) == {"left": 3, "right": 0}
    assert sample(2.5, 3) == {"left": 0, "right": 0}  # none in the last second
