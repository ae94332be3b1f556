"""Glue between ``biview-touch <subcommand>`` (argparse) and the ROS executables' command lines.

``biview-touch node --ros-args -p stride:=10`` and ``inference_node --ros-args -p stride:=10`` must
mean the same: :func:`add_ros_args` adds a ``--ros-args`` option that swallows the rest of the
line, and :func:`rclpy_argv` rebuilds the argv list ``rclpy.init`` expects from either an argparse
namespace (subcommand) or ``sys.argv`` (console script).
"""

from __future__ import annotations

import argparse
import sys
from typing import Any


def add_ros_args(parser: argparse.ArgumentParser) -> None:
    """``--ros-args ...``: everything after it goes to ROS (remapping ``-r``, ``-p``, ``--params-file``)."""
    parser.add_argument("--ros-args", dest="ros_args", nargs=argparse.REMAINDER, default=[],
                        help="ROS arguments, e.g. --ros-args --params-file config/node.yaml -r left/taxels:=/x")


def rclpy_argv(args: Any, prog: str) -> list[str]:
    """argv for ``rclpy.init``: from a namespace with ``ros_args``, a list, or ``sys.argv`` when None."""
    if args is None:
        return list(sys.argv)
    if isinstance(args, argparse.Namespace):
        extra = list(getattr(args, "ros_args", []) or [])
        return [prog, "--ros-args", *extra] if extra else [prog]
    return list(args)
