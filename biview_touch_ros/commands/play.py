"""``biview-touch play BAG`` and the ``bag_player`` console script: publish a bag's topics live, with ``/clock``.

See :mod:`biview_touch_ros.ros.bag_player` for what is published and how. Exit codes: 0 played,
2 bad arguments (unknown topic, malformed remap, unreadable bag), 3 subscribers not reached in time.
"""

from __future__ import annotations

import argparse
import sys

from biview_touch_ros.commands.ros_main import add_ros_args, run_node
from biview_touch_ros.data.bagio import BagError
from biview_touch_ros.ros.bag_player import BagPlayerNode, PlayError, PlayOptions
from biview_touch_ros.ros.params import QOS_PROFILES


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``biview-touch play`` / ``bag_player``."""
    parser.add_argument("bag", help="bag directory, .mcap or .db3 file")
    parser.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1.0 = real time)")
    parser.add_argument("--loop", action="store_true", help="start over at the end (time jumps back)")
    parser.add_argument("--start-offset", type=float, default=0.0, metavar="S", help="skip the first S seconds")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="play only S seconds of the bag (after the offset)")
    parser.add_argument("--topics", nargs="+", default=None, metavar="T", help="topics to play (default: all)")
    parser.add_argument("--remap", nargs="+", default=[], metavar="FROM:=TO",
                        help="publish bag topic FROM as TO, e.g. /glove/left/taxels:=/left/taxels")
    parser.add_argument("--no-clock", dest="clock", action="store_false", help="do not publish /clock")
    parser.add_argument("--clock-hz", type=float, default=100.0, help="/clock rate between messages (Hz)")
    parser.add_argument("--qos", choices=QOS_PROFILES, default="reliable",
                        help="publisher QoS (reliable also reaches best-effort subscribers)")
    parser.add_argument("--qos-depth", type=int, default=100, help="publisher history depth")
    parser.add_argument("--wait-for-subscribers", type=int, default=0, metavar="N",
                        help="before playing, wait until every topic has N subscribers")
    parser.add_argument("--wait-timeout", type=float, default=30.0, metavar="S",
                        help="give up waiting for subscribers after S seconds (exit code 3)")
    add_ros_args(parser)


def play_options(args: argparse.Namespace) -> PlayOptions:
    """The :class:`PlayOptions` of parsed arguments (:func:`add_arguments`)."""
    return PlayOptions(bag=args.bag, topics=args.topics, remaps=list(args.remap), rate=args.rate, loop=args.loop,
                       start_offset_s=args.start_offset, duration_s=args.duration, clock=args.clock,
                       clock_hz=args.clock_hz, qos=args.qos, qos_depth=args.qos_depth,
                       wait_for_subscribers=args.wait_for_subscribers, wait_timeout_s=args.wait_timeout)


def main(args: argparse.Namespace | None = None) -> int:
    """``bag_player`` console script (``args`` None: ``sys.argv``) and ``biview-touch play``; returns the exit code."""
    if args is None:
        parser = argparse.ArgumentParser(prog="bag_player", description=__doc__.splitlines()[0])
        add_arguments(parser)
        args = parser.parse_args(sys.argv[1:])
    options = play_options(args)
    return run_node("bag_player", args, lambda: BagPlayerNode(options), BagPlayerNode.run,
                    refuse=(PlayError, BagError))


if __name__ == "__main__":
    sys.exit(main())
