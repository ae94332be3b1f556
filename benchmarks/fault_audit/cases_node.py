"""Fault-audit cases of the online inference node (issue 32): lifecycle requests, non-finite outputs, oversized
messages, a stride above the window.

Real parts: the node as a child process over DDS (its own ROS_DOMAIN_ID from ``BIVIEW_TEST_DOMAINS`` FIRST:COUNT,
default 210:6) with a tiny checkpoint, an rclpy client / :class:`~biview_touch_ros.ros.graph_probe.GraphProbe` in this
process, or a real InferenceNode in this process handed windows at its worker. Each case observes and returns an
:class:`~fault_audit.outcome.Outcome`; the tests (``test/test_ros_lifecycle_requests.py``,
``test/test_ros_output_guard.py``, ``test/test_ros_message_size.py``) assert.
"""

from __future__ import annotations

import array
import itertools
import math
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from fault_audit.outcome import Case, Outcome

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "test"))  # the tests' helpers (tiny checkpoint, lifecycle client)

C, T = 290, 60
T0, PERIOD = 1_700_000_000_000_000_000, 16_666_667
_first, _count = (int(v) for v in os.environ.get("BIVIEW_TEST_DOMAINS", "210:6").split(":"))
_domains = itertools.cycle(range(_first, _first + _count))
FAST = ["-p", "diagnostics.period_s:=0.2", "-p", "qos.profile:=reliable"]
KEPT_BOUND_MB = 64.0  # README "When inputs go wrong"


def _ckpt(workdir: Path) -> Path:
    from test_ros_node import make_tiny_checkpoint

    return make_tiny_checkpoint(workdir / "tiny.pt", seed=1)


@contextmanager
def _node(workdir: Path, *params: str, input_type: str = "image", wait: bool = True) -> Iterator[tuple[Any, Any]]:
    """``(node process, probe)``: the node over DDS on a domain of its own (``wait``: until it is active)."""
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    from biview_touch_ros.ros.graph_probe import GraphProbe
    from biview_touch_ros.ros.processes import ManagedProcess, executable, ros_env

    dom = next(_domains)
    cmd = [*executable("inference_node"), "--ros-args", "-p", f"model_path:={_ckpt(workdir)}",
           "-p", f"input_type:={input_type}", *FAST, *params]
    qos = QoSProfile(depth=200, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)
    with ManagedProcess(cmd, ros_env(dom), workdir / "node.log", "inference_node") as node, \
            GraphProbe(dom, qos=qos) as probe:
        if wait and not probe.wait_for_node(timeout=90.0, input_type=input_type):
            raise RuntimeError(f"node did not come up (rc {node.poll()}): {node.output()[-400:]}")
        time.sleep(0.3)
        yield node, probe


def _nan_count(probe: Any) -> int:
    return sum(any(not math.isfinite(v) for v in r.values.values()) for r in probe.snapshot())


def _feed(probe: Any, n: int, seed: int, input_type: str = "image", value: float | None = None) -> None:
    rng = np.random.default_rng(seed)
    frames = [np.full((n, C), value, np.float32) if value is not None else rng.random((n, C), dtype=np.float32)
              for _ in range(2)]
    stamps = T0 + PERIOD * np.arange(n, dtype=np.int64) if input_type == "image" else np.zeros(n, np.int64)
    probe.publish_pairs(frames[0], frames[1], stamps, rate_hz=60.0, input_type=input_type)


# ----------------------------------------------------------------------------- lifecycle requests


def _invalid_transitions(state: str) -> Callable[[Path], Outcome]:
    """Every transition not available in ``state`` (by id and by label), then a valid one."""

    def run(workdir: Path) -> Outcome:
        from lifecycle_msgs.msg import Transition
        from test_ros_lifecycle_requests import LifecycleClient, invalid_requests

        walk = {"unconfigured": [], "inactive": [Transition.TRANSITION_CONFIGURE],
                "active": [Transition.TRANSITION_CONFIGURE, Transition.TRANSITION_ACTIVATE]}[state]
        with _node(workdir, "-p", "autostart:=false", wait=False) as (node, probe):
            client = LifecycleClient(probe, timeout=30.0)
            if not all(client.request(t) for t in walk):
                return Outcome(handled=False, note=f"could not reach {state}: {node.output()[-300:]}")
            answers = [client.request(t, lab) for t, lab in invalid_requests(state)]
            alive, now = node.poll() is None, client.state() if node.poll() is None else None
            valid = {"unconfigured": Transition.TRANSITION_CONFIGURE, "inactive": Transition.TRANSITION_ACTIVATE,
                     "active": Transition.TRANSITION_DEACTIVATE}[state]
            served = alive and client.request(valid) is True
        refused = sum(a is False for a in answers)
        return Outcome(handled=alive and refused == len(answers) and now == state and served, crashed=not alive,
                       note=f"{refused}/{len(answers)} invalid requests answered success=false; state after: {now}; "
                            f"next valid transition {'served' if served else 'NOT served'}")

    return run


# ----------------------------------------------------------------------------- outputs


def worker_non_finite(workdir: Path) -> Outcome:
    """Windows the model overflows on (1e25) handed straight to a live node's worker (no input check between)."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from test_ros_output_guard import submit

    from biview_touch_ros.ros.graph_probe import GraphProbe
    from biview_touch_ros.ros.inference_node import InferenceNode

    dom, ctx = next(_domains), Context()
    rclpy.init(context=ctx, domain_id=dom)
    overrides = {"model_path": str(_ckpt(workdir)), "diagnostics.period_s": 0.2, "qos.profile": "reliable"}
    node = InferenceNode(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])
    node.autostart()
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    try:
        with GraphProbe(dom) as probe:
            threading.Thread(target=executor.spin, daemon=True).start()
            probe.wait_for_node(timeout=30.0)
            for i in range(5):
                submit(node, 1e25, i)
            probe.wait_for_diagnostics(2)
            inf, nan = probe.status("inference"), _nan_count(probe)
    finally:
        executor.shutdown(timeout_sec=2.0)
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    handled = nan == 0 and inf.get("level") == 2 and "model output non-finite: 5 windows withheld" in inf["message"]
    return Outcome(handled=handled, nan_published=nan, note=f"inference level {inf.get('level')}: "
                                                             f"{inf.get('message', '')[:160]}")


def huge_float_end_to_end(workdir: Path) -> Outcome:
    """1e25 on a float32_multiarray glove, over DDS: no NaN published, wherever it is stopped."""
    with _node(workdir, input_type="float32_multiarray") as (node, probe):
        _feed(probe, T + 20, 0, "float32_multiarray", value=1e25)
        probe.wait_for_diagnostics(2)
        inputs, inf, nan = probe.status("inputs"), probe.status("inference"), _nan_count(probe)
        crashed = node.poll() is not None
    stopped = int(inputs.get("left.dropped.out_of_range", "0")), int(inf.get("withheld_non_finite", "0"))
    return Outcome(handled=nan == 0 and sum(stopped) > 0 and not crashed, crashed=crashed, nan_published=nan,
                   note=f"dropped out_of_range {stopped[0]}, withheld non-finite {stopped[1]}, {nan} NaN published")


# ----------------------------------------------------------------------------- message size


def oversized_burst(workdir: Path) -> Outcome:
    """20 messages of 4e6 float32 (16 MB) on both gloves over reliable QoS: dropped, counted, memory returns."""
    from std_msgs.msg import Float32MultiArray
    from test_ros_message_size import rss_mb

    kind = "float32_multiarray"
    with _node(workdir, "-p", "oversize_release_s:=0.5", input_type=kind) as (node, probe):
        _feed(probe, T + 30, 1, kind)
        time.sleep(0.5)
        before = rss_mb(node.pid)
        msg = Float32MultiArray()
        msg.data = array.array("f", bytes(16_000_000))
        pubs = [probe.publisher(s, kind) for s in ("left", "right")]
        for i in range(20):
            pubs[i % 2].publish(msg)
            time.sleep(0.05)
        del msg
        probe.wait_for(lambda: node.output().count("re-subscribed to release") >= 2, 20.0)
        probe.wait_for(lambda: rss_mb(node.pid) - before < KEPT_BOUND_MB, 15.0, period=0.2)
        after = rss_mb(node.pid)
        n0 = len(probe.snapshot())
        _feed(probe, T + 30, 2, kind)
        resumed = probe.wait_for(lambda: len(probe.snapshot()) >= n0 + 2, 20.0)
        probe.wait_for_diagnostics(2)
        inputs, crashed = probe.status("inputs"), node.poll() is not None
    dropped = sum(int(inputs.get(f"{s}.dropped.oversized", "0")) for s in ("left", "right"))
    handled = dropped > 0 and after - before < KEPT_BOUND_MB and resumed and not crashed
    return Outcome(handled=handled, crashed=crashed,
                   note=f"{dropped} dropped as oversized; RSS {before:.0f} -> {after:.0f} MB "
                        f"(bound +{KEPT_BOUND_MB:g}); predictions {'resumed' if resumed else 'did NOT resume'}")


# ----------------------------------------------------------------------------- stride


def _stride_set(stride: int) -> Callable[[Path], Outcome]:
    def run(workdir: Path) -> Outcome:
        with _node(workdir) as (node, probe):
            [(ok, reason)] = probe.set_parameters({"stride": stride})
            kept = probe.get_parameters(["stride"])["stride"]
            crashed = node.poll() is not None
        return Outcome(handled=not ok and "exceeds window" in reason and kept == 5, crashed=crashed,
                       note=f"set stride {stride}: {'accepted' if ok else 'refused'}: {reason[:160]}; "
                            f"stride now {kept}")

    return run


def stride_at_start(workdir: Path) -> Outcome:
    """A node started with stride 61 (window 60) under autostart: it must refuse to run, naming why."""
    from biview_touch_ros.ros.processes import ManagedProcess, executable, ros_env

    cmd = [*executable("inference_node"), "--ros-args", "-p", f"model_path:={_ckpt(workdir)}", "-p", "stride:=61"]
    with ManagedProcess(cmd, ros_env(next(_domains)), workdir / "node.log", "inference_node") as node:
        rc = node.wait(60.0)
        out = node.output()
    handled = rc == 2 and "stride = 61 exceeds window = 60" in out
    return Outcome(handled=handled, note=f"exit {rc}: {out.strip().splitlines()[-1][:200] if out.strip() else ''}")


CASES: list[Case] = [
    *(Case("node", f"invalid lifecycle transitions while {s}", _invalid_transitions(s))
      for s in ("unconfigured", "inactive", "active")),
    Case("node", "non-finite model output at the worker", worker_non_finite),
    Case("node", "1e25 float readings end to end", huge_float_end_to_end),
    Case("node", "oversized burst 20 x 16 MB (reliable)", oversized_burst),
    Case("node", "stride 61 set at runtime", _stride_set(61)),
    Case("node", "stride 1000 set at runtime", _stride_set(1000)),
    Case("node", "stride 61 at start-up", stride_at_start),
]
