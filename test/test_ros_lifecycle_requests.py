"""Lifecycle requests never kill the node: every invalid ``ChangeState`` is answered ``success: false``.

A real InferenceNode (child process, tiny checkpoint, ``autostart: false``) and a real rclpy client
over DDS on the test's own ROS_DOMAIN_ID. In each primary state (unconfigured, inactive, active)
the client sends every transition that is not available there, by id (every id lifecycle_msgs
names, plus unknown ones) and by label (known labels of other states, unknown labels). Each must
be answered ``success: false`` within the timeout, the node must stay alive in the same state,
``~/get_state`` must keep answering, and the valid transition that follows must succeed. At the
end the active node still turns frames into predictions.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import test_ros_node as base
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState

from biview_touch_ros.ros.graph_probe import GraphProbe

pytestmark = pytest.mark.ros
tiny_ckpt, start_node, probe = base.tiny_ckpt, base.start_node, base.probe  # the node tests' fixtures

#: every transition id lifecycle_msgs declares, and ids it does not
KNOWN_IDS = sorted({getattr(Transition, k) for k in dir(Transition) if k.startswith("TRANSITION_")})
ALL_IDS = [*KNOWN_IDS, 9, 13, 100, 200, 255]
ALL_LABELS = ["configure", "cleanup", "activate", "deactivate", "shutdown", "create", "destroy",
              "on_configure_success", "unconfigured_shutdown", "bogus", "ACTIVATE"]
#: per primary state: the transitions rcl_lifecycle offers there (id, label)
VALID = {
    "unconfigured": {(Transition.TRANSITION_CONFIGURE, "configure"),
                     (Transition.TRANSITION_UNCONFIGURED_SHUTDOWN, "shutdown")},
    "inactive": {(Transition.TRANSITION_CLEANUP, "cleanup"), (Transition.TRANSITION_ACTIVATE, "activate"),
                 (Transition.TRANSITION_INACTIVE_SHUTDOWN, "shutdown")},
    "active": {(Transition.TRANSITION_DEACTIVATE, "deactivate"), (Transition.TRANSITION_ACTIVE_SHUTDOWN, "shutdown")},
}


class LifecycleClient:
    """``change_state`` / ``get_state`` clients of the node, on the probe's (spinning) node."""

    def __init__(self, probe: GraphProbe, timeout: float = 30.0) -> None:
        self.timeout = timeout
        self.change = probe.node.create_client(ChangeState, f"{probe.node_fqn}/change_state")
        self.get = probe.node.create_client(GetState, f"{probe.node_fqn}/get_state")
        for c in (self.change, self.get):
            assert c.wait_for_service(timeout_sec=60.0), f"{c.srv_name} not available"

    def _call(self, client, request):
        future = client.call_async(request)
        deadline = time.monotonic() + self.timeout
        while not future.done():
            if time.monotonic() > deadline:
                client.remove_pending_request(future)
                return None
            time.sleep(0.005)
        return future.result()

    def request(self, tid: int = 0, label: str = "") -> bool | None:
        """The answer's ``success``; None when no answer came within the timeout."""
        req = ChangeState.Request()
        req.transition = Transition(id=tid, label=label)
        res = self._call(self.change, req)
        return None if res is None else bool(res.success)

    def state(self) -> str | None:
        res = self._call(self.get, GetState.Request())
        return None if res is None else str(res.current_state.label)


def invalid_requests(state: str) -> list[tuple[int, str]]:
    """``(id, label)`` requests that name no transition available in ``state`` (label wins when given)."""
    ids = {t for t, _ in VALID[state]}
    labels = {lab for _, lab in VALID[state]}
    return [(t, "") for t in ALL_IDS if t not in ids] + [(0, lab) for lab in ALL_LABELS if lab not in labels]


def refuse_all(client: LifecycleClient, node, state: str) -> int:
    """Send every invalid request of ``state``; each must be answered False and leave the node in ``state``."""
    sent = 0
    for tid, label in invalid_requests(state):
        answer = client.request(tid, label)
        assert answer is False, (f"{state}: transition id={tid} label={label!r} answered {answer!r} "
                                 f"(rc={node.poll()})\n{node.output()[-4000:]}")
        assert node.poll() is None, f"{state}: the node died after id={tid} label={label!r}\n{node.output()[-4000:]}"
        sent += 1
    assert client.state() == state, node.output()[-4000:]
    return sent


def test_every_invalid_transition_in_every_state_is_refused_and_survived(tiny_ckpt: Path, start_node,
                                                                         probe: GraphProbe) -> None:
    node = start_node("-p", f"model_path:={tiny_ckpt}", "-p", "autostart:=false", *base.RELIABLE)
    client = LifecycleClient(probe)
    assert client.state() == "unconfigured", node.output()
    sent = refuse_all(client, node, "unconfigured")
    assert client.request(Transition.TRANSITION_CONFIGURE) is True, node.output()[-4000:]
    sent += refuse_all(client, node, "inactive")
    assert client.request(0, "activate") is True, node.output()[-4000:]  # a valid one by label
    sent += refuse_all(client, node, "active")
    # still served: deactivate, activate again, and frames become predictions
    assert client.request(Transition.TRANSITION_DEACTIVATE) is True
    assert client.state() == "inactive"
    assert client.request(Transition.TRANSITION_ACTIVATE) is True
    assert client.state() == "active"
    base.ready(probe, node)
    n = base.T + 5
    left, right = base.frames(n, seed=4)
    probe.publish_pairs(left, right, base.T0_NS + base.DT_NS * np.arange(n, dtype=np.int64), rate_hz=60.0)
    assert probe.wait_for(lambda: len(probe.snapshot()) >= 2, timeout=20.0), node.output()[-4000:]
    assert node.poll() is None
    out = node.output()
    assert "lifecycle request refused: transition id 3 (activate) is not available in state active" in out, out
    assert "label 'bogus'" in out, out
    print(f"\n{sent} invalid lifecycle requests refused, node alive and serving")


def test_a_stride_beyond_the_window_is_refused_at_runtime_and_at_start(tiny_ckpt: Path, start_node,
                                                                       probe: GraphProbe) -> None:
    """stride 61 or 1000 with a 60-frame window: the parameter set is refused with the reason (the old stride
    stays), and a node started with it exits 2 naming it instead of configuring."""
    node = start_node("-p", f"model_path:={tiny_ckpt}", *base.RELIABLE)
    base.ready(probe, node)
    for stride in (61, 1000):
        [(ok, reason)] = probe.set_parameters({"stride": stride})
        assert not ok and f"stride = {stride} exceeds window = 60" in reason, reason
    assert probe.get_parameters(["stride"]) == {"stride": 5}
    assert probe.set_parameters({"stride": 60}) == [(True, "")]  # a stride of one window is fine
    assert node.poll() is None
    bad = start_node("-p", f"model_path:={tiny_ckpt}", "-p", "stride:=61", "-p", "autostart:=false",
                     "-r", "__node:=inference_node_bad", name="bad")
    rc = bad.wait(60.0)
    assert rc == 2 and "stride = 61 exceeds window = 60" in bad.output(), (rc, bad.output())
