"""``commands.ros_main.run_node``: the exit codes of every ROS executable's ``main`` (in a fresh process each)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

SCRIPT = """
import sys
import rclpy
from rclpy.node import Node
from biview_touch_ros.commands.ros_main import run_node

def shut_down_then_fail(node):
    # what a SIGINT does to a callback that is publishing: the context goes first, the call fails in rcl
    rclpy.shutdown(context=node.context)
    raise RuntimeError("Failed to publish: publisher's context is invalid")

def fail_while_up(node):
    raise RuntimeError("a real defect")

def refuse():
    raise ValueError("stride must be <= 60")

case = sys.argv[1]
make = refuse if case == "refuse" else (lambda: Node("ros_main_probe"))
run = {"shutdown": shut_down_then_fail, "defect": fail_while_up, "refuse": None}[case]
sys.exit(run_node("ros_main_probe", [], make, run) if run else run_node("ros_main_probe", [], make))
"""


@pytest.mark.parametrize(("case", "code", "text"), [
    ("shutdown", 0, ""),                      # a callback failing because shutdown invalidated the context
    ("defect", 1, "a real defect"),           # anything else still fails loudly
    ("refuse", 2, "ros_main_probe: stride must be <= 60"),
])
def test_run_node_exit_codes(case: str, code: int, text: str, ros_domain_id: int) -> None:
    env = {**os.environ, "ROS_DOMAIN_ID": str(ros_domain_id)}
    proc = subprocess.run([sys.executable, "-c", SCRIPT, case], env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == code, proc.stderr
    assert text in proc.stderr


PARENT = """
import os, sys, time
from biview_touch_ros.ros.processes import ManagedProcess
child = ManagedProcess([sys.executable, "-c", "import time; time.sleep(120)"], os.environ, sys.argv[1], "child")
print(child.pid, flush=True)
time.sleep(120)
"""


def _running(pid: int) -> bool:
    try:
        state = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


def test_a_managed_child_ends_with_its_killed_parent(tmp_path) -> None:
    """A parent killed with SIGKILL (a hung demo a test had to kill) leaves no child running (PR_SET_PDEATHSIG)."""
    import signal
    import time

    parent = subprocess.Popen([sys.executable, "-c", PARENT, str(tmp_path / "child.log")], stdout=subprocess.PIPE,
                              text=True)
    try:
        child = int(parent.stdout.readline())
        assert _running(child)
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + 10
        while _running(child) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _running(child), "the child outlived its killed parent"
    finally:
        if parent.poll() is None:
            parent.kill()
