"""Command-line options shared by the subcommands that read bags (``replay``, ``windows``)."""

from __future__ import annotations

import argparse

from biview_touch_ros.data.bagio import DEFAULT_TOPICS


def add_bag_input_arguments(parser: argparse.ArgumentParser, *, topic_default: str, rate_of: str) -> None:
    """The bag-reading options ``replay`` and ``windows`` share: topics, ``--strict``, ``--salvage``, ``--accept-rate``,
    ``--resample``.

    Args:
        parser: the subcommand's parser.
        topic_default: where a topic left out comes from (help text).
        rate_of: the rate a bag's paired frame rate is checked against (help text).
    """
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
                             "(stream.glove_input; default: node.yaml's calibration_path; required for raw "
                             "topics)")


def bag_topics(args: argparse.Namespace) -> dict[str, str | None]:
    """Role -> topic given on the command line (None: not given) from :func:`add_bag_input_arguments`."""
    return {role: getattr(args, f"topic_{role}") for role in DEFAULT_TOPICS}
