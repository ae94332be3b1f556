"""``biview-touch sim-glove`` and the ``glove_sim_node`` console script: run the simulated glove drivers.

The node: :class:`~biview_touch_ros.ros.glove_sim_node.GloveSimNode` (synthetic-corpus sessions
published live on the glove wire type its ``input_type`` parameter names). Only ROS arguments
(``--ros-args ...``); an invalid parameter, task name or calibration exits 2 naming it.
"""

from __future__ import annotations

import argparse
import sys

from biview_touch_ros.commands.ros_main import add_ros_args, run_node
from biview_touch_ros.ros.glove_sim_node import GloveSimNode


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``biview-touch sim-glove``: only ROS arguments (``--ros-args ...``)."""
    add_ros_args(parser)


def main(args: argparse.Namespace | list[str] | None = None) -> int:
    """Console script ``glove_sim_node`` (``args`` None: ``sys.argv``); returns the exit code (2: a bad parameter,
    task name or calibration)."""
    return run_node("glove_sim_node", args, GloveSimNode, refuse=(ValueError,))


if __name__ == "__main__":
    sys.exit(main())
