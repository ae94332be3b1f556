"""``biview-touch node`` and the ``inference_node`` console script: run the inference node.

The node: :class:`~biview_touch_ros.ros.inference_node.InferenceNode`.

Only ROS arguments (``--ros-args ...``). With ``autostart`` (default) the node walks itself to
active; a failed configure / activate exits 1, an invalid parameter exits 2 naming it.
"""

from __future__ import annotations

import argparse
import sys

from biview_touch_ros.commands.ros_main import add_ros_args, run_node, spin
from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.ros.inference_node import InferenceNode


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``biview-touch node``: only ROS arguments (``--ros-args ...``)."""
    add_ros_args(parser)


def _start_and_spin(node: InferenceNode) -> int:
    if node.p.settings.autostart and not node.autostart():
        print("inference_node: start-up failed (configure/activate); see the error above", file=sys.stderr)
        return 1
    return spin(node)


def main(args: argparse.Namespace | list[str] | None = None) -> int:
    """Console script ``inference_node`` (``args`` None: ``sys.argv``): ROS arguments after ``--ros-args``;
    returns the exit code."""
    return run_node("inference_node", args, InferenceNode, _start_and_spin, refuse=(ConfigError,),
                    refuse_prefix="invalid parameter: ")


if __name__ == "__main__":
    sys.exit(main())
