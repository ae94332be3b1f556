"""``biview-touch``: one command, many subcommands.

Each subcommand lives in its own module exposing ``add_arguments(parser)`` and
``main(args) -> int``; modules are imported lazily so ``biview-touch corpus`` never imports
torch or rclpy it does not need.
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
    "layout": ("biview_touch_ros.commands.layout", "build + check a hand_layout.yaml (and PNG) from a grid spec or CSV"),
    "demo": ("biview_touch_ros.commands.demo", "simulated gloves + inference node over DDS with a live terminal view"),
    "export": ("biview_touch_ros.commands.export", "checkpoint -> OpenVINO IR / ONNX (frozen model, sidecar JSON, checked)"),
    "reference": ("biview_touch_ros.commands.reference", "embed a reference window (+ eager fp32 outputs) into a checkpoint"),
}


def add_bag_input_arguments(parser: argparse.ArgumentParser, *, topic_default: str, rate_of: str) -> None:
    """The bag-reading options ``replay`` and ``windows`` share: topics, ``--strict``, ``--salvage``, ``--accept-rate``,
    ``--resample``.

    Args:
        parser: the subcommand's parser.
        topic_default: where a topic left out comes from (help text).
        rate_of: the rate a bag's paired frame rate is checked against (help text).
    """
    from biview_touch_ros.data.bagio import DEFAULT_TOPICS

    for role in DEFAULT_TOPICS:
        parser.add_argument(f"--{role.replace('_', '-')}-topic", dest=f"topic_{role}", default=None, metavar="TOPIC",
                            help=f"{role.replace('_', ' ')} topic (default: {topic_default}, {DEFAULT_TOPICS[role]})")
    parser.add_argument("--strict", action="store_true",
                        help="abort on the first malformed frame or unusable bag (default: drop malformed frames, "
                             "counting them per topic and reason, and skip a bag that fails as a whole)")
    parser.add_argument("--salvage", action="store_true",
                        help="read a truncated / corrupt MCAP file up to its intact part and report what was lost "
                             "(default: refuse it)")
    parser.add_argument("--accept-rate", action="store_true",
                        help=f"proceed when a bag's paired frame rate differs from {rate_of} beyond node.yaml's "
                             "frame_rate_tolerance, recording the warning in the summary (default: an error naming "
                             "both rates; see --resample)")
    parser.add_argument("--resample", action="store_true",
                        help=f"resample each glove to {rate_of} by linear interpolation on stamps before pairing, "
                             "as the node does with node.yaml's resample: true (default: node.yaml's resample), so "
                             "a 100 or 200 Hz bag passes the rate check")
    parser.add_argument("--calibration", default=None, metavar="FILE",
                        help="calibration YAML of a raw glove whose taxel topics carry ADC counts (UInt8 / UInt16 / "
                             "Int16MultiArray in wiring order): counts -> the model's input units, canonical order "
                             "(biview_touch_ros.stream.glove_input; default: node.yaml's calibration_path; required for raw "
                             "topics)")


def bag_topics(args: argparse.Namespace) -> dict[str, str | None]:
    """Role -> topic given on the command line (None: not given) from :func:`add_bag_input_arguments`."""
    from biview_touch_ros.data.bagio import DEFAULT_TOPICS

    return {role: getattr(args, f"topic_{role}") for role in DEFAULT_TOPICS}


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
