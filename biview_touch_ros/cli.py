"""``biview-touch``: one command, many subcommands.

Each subcommand lives in its own module of :mod:`biview_touch_ros.commands` exposing
``add_arguments(parser)`` and ``main(args) -> int``; modules are imported lazily so ``biview-touch corpus`` never
imports torch or rclpy it does not need.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# subcommand -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "bench": ("biview_touch_ros.commands.bench", "inference latency / throughput benchmark"),
    "corpus": ("biview_touch_ros.commands.corpus", "write a synthetic bimanual glove corpus as rosbag2 bags"),
    "windows": ("biview_touch_ros.commands.windows", "bags -> memory-mappable window cache with labels"),
    "pretrain": ("biview_touch_ros.commands.pretrain", "self-supervised BiView-Touch pretraining from a window cache"),
    "probe": ("biview_touch_ros.commands.probe", "frozen-feature readouts + raw baselines on label budgets"),
    "evaluate": ("biview_touch_ros.commands.evaluate", "metrics, context interventions, dependence maps, report"),
    "node": ("biview_touch_ros.commands.node", "run the online inference node (lifecycle, ROS 2)"),
    "sim-glove": ("biview_touch_ros.commands.sim_glove", "simulated glove drivers publishing the synthetic corpus"),
    "play": ("biview_touch_ros.commands.play", "publish a bag's topics live with /clock (rate, loop, remap)"),
    "replay": ("biview_touch_ros.commands.replay", "bag -> predictions (+ metrics) offline, the node's exact pipeline"),
    "layout": ("biview_touch_ros.commands.layout", "build + check a hand_layout.yaml (+ PNG) from a grid spec or CSV"),
    "demo": ("biview_touch_ros.commands.demo", "simulated gloves + inference node over DDS with a live terminal view"),
    "view": ("biview_touch_ros.commands.view", "the inference node's live view in a browser (heat maps, predictions)"),
    "export": ("biview_touch_ros.commands.export", "checkpoint -> OpenVINO IR / ONNX (frozen model, sidecar, checked)"),
    "reference": ("biview_touch_ros.commands.reference", "embed a reference window (+ fp32 outputs) in a checkpoint"),
}


def build_parser() -> argparse.ArgumentParser:
    """Top-level parser; subparsers are filled in lazily in :func:`main`."""
    parser = argparse.ArgumentParser(
        prog="biview-touch",
        description="BiView-Touch: bimanual tactile representations (ROS 2 Jazzy package tools)",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_) in COMMANDS.items():
        sub.add_parser(name, help=help_, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``biview-touch`` console script."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        parser = build_parser()
        if argv and argv[0] not in ("-h", "--help"):
            parser.print_usage(sys.stderr)
            print(f"biview-touch: unknown command '{argv[0]}' (choose from {', '.join(COMMANDS)})",
                  file=sys.stderr)
            return 2
        parser.print_help()
        return 0
    name = argv[0]
    module = importlib.import_module(COMMANDS[name][0])
    parser = argparse.ArgumentParser(prog=f"biview-touch {name}", description=COMMANDS[name][1])
    module.add_arguments(parser)
    args = parser.parse_args(argv[1:])
    try:
        return int(module.main(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
