"""Glue between the command line and the ROS executables: argv for ``rclpy.init`` and the one ``main()`` skeleton.

``biview-touch node --ros-args -p stride:=10`` and ``inference_node --ros-args -p stride:=10`` must
mean the same: :func:`add_ros_args` adds a ``--ros-args`` option that swallows the rest of the
line, and :func:`rclpy_argv` rebuilds the argv list ``rclpy.init`` expects from either an argparse
namespace (subcommand) or ``sys.argv`` (console script).

:func:`run_node` is the body of every executable's ``main()`` (``inference_node``,
``glove_sim_node``, ``bag_player``): init rclpy, build the node (a refused setting -> one line on
stderr, exit code 2), run it (Ctrl-C / external shutdown -> exit code 0, also when a callback
failed because the shutdown invalidated the context under it), then always destroy the
node and shut rclpy down.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Any, TypeVar

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node

N = TypeVar("N", bound=Node)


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


def spin(node: Node) -> int:
    """Serve ``node``'s callbacks on a single-threaded executor until shutdown; exit code 0."""
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    executor.spin()
    return 0


def run_node(prog: str, argv: Any, make_node: Callable[[], N], run: Callable[[N], int] = spin, *,
             refuse: tuple[type[BaseException], ...] = (ValueError,), refuse_prefix: str = "") -> int:
    """The ``main()`` of a ROS executable; returns its exit code.

    Args:
        prog: the executable's name (argv[0] for rclpy, prefix of error lines).
        argv: a namespace with ``ros_args``, an argv list, or None for ``sys.argv`` (:func:`rclpy_argv`).
        make_node: builds the node (after ``rclpy.init``).
        run: what to do with it (default :func:`spin`); its return value is the exit code.
        refuse: exceptions of ``make_node`` that mean "bad settings": printed as
            ``<prog>: <refuse_prefix><message>``, exit code 2 (a ConfigError is a ValueError).
        refuse_prefix: text before the message.
    """
    rclpy.init(args=rclpy_argv(argv, prog))
    node: N | None = None
    try:
        try:
            node = make_node()
        except refuse as exc:
            print(f"{prog}: {refuse_prefix}{exc}", file=sys.stderr)
            return 2
        try:
            return run(node)
        except (KeyboardInterrupt, ExternalShutdownException):
            return 0
        except Exception:
            # Ctrl-C / SIGTERM: rclpy's signal handler shuts the context down from the signal, so a callback
            # running at that moment fails inside rcl ("publisher's context is invalid") before Python gets
            # to raise KeyboardInterrupt. That is a shutdown, not a failure; anything else is.
            if node.context.ok():
                raise
            return 0
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
