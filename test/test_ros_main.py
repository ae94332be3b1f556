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
