"""``biview-touch view`` and the ``view_node`` console script: the inference node's live view in a browser.

Runs :class:`~biview_touch_ros.ros.view_node.ViewNode` (settings ``config/view.yaml``; ``--host`` /
``--port`` / ``--node`` override it) and prints the page's address. ROS arguments after
``--ros-args`` (``-r left/taxels:=/my/left``). Exit codes: 0 after Ctrl-C, 2 bad settings or a port
that cannot be taken.
"""

from __future__ import annotations

import argparse
import sys

from biview_touch_ros.commands.ros_main import add_ros_args, run_node, spin
from biview_touch_ros.core.layout import LayoutError
from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.ros.view_node import ViewNode
from biview_touch_ros.ros.view_server import ViewServerError
from biview_touch_ros.ros.view_state import ViewSettings


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``biview-touch view``."""
    parser.add_argument("--host", default=None, help="interface to serve on (default: view.yaml, 127.0.0.1)")
    parser.add_argument("--port", type=int, default=None, help="TCP port (default: view.yaml, 8765; 0 = any free)")
    parser.add_argument("--node", default=None, help="the inference node's name (default: /inference_node)")
    parser.add_argument("--config", default=None, help="view settings (default: config/view.yaml)")
    add_ros_args(parser)


def settings_of(args: argparse.Namespace) -> ViewSettings:
    """``config/view.yaml`` (or ``--config``) with the command line's overrides, validated."""
    cfg = ViewSettings.load(args.config)
    changes = {k: v for k, v in (("host", args.host), ("port", args.port), ("node", args.node)) if v is not None}
    return ViewSettings.from_dict({**cfg.to_dict(), **changes}, f"{cfg.FILE} + command line") if changes else cfg


def _serve(node: ViewNode) -> int:
    print(f"biview-touch view: open {node.server.url} in a browser (Ctrl-C stops)", flush=True)
    return spin(node)


def main(args: argparse.Namespace | None = None) -> int:
    """``biview-touch view`` / console script ``view_node`` (``args`` None: ``sys.argv``); returns the exit code."""
    if args is None:
        parser = argparse.ArgumentParser(prog="view_node", description=__doc__.splitlines()[0])
        add_arguments(parser)
        args = parser.parse_args(sys.argv[1:])
    try:
        settings = settings_of(args)
    except (ConfigError, FileNotFoundError) as exc:
        print(f"biview-touch view: {exc}", file=sys.stderr)
        return 2
    return run_node("biview-touch view", args, lambda: ViewNode(settings), _serve,
                    refuse=(ConfigError, LayoutError, ViewServerError, FileNotFoundError))


if __name__ == "__main__":
    sys.exit(main())
