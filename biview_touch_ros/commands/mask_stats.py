"""The mask-incentive statistic of a written corpus (:mod:`biview_touch_ros.data.corpus.mask_stats`).

Usage::

    python -m biview_touch_ros.commands.mask_stats CORPUS --p 0 0.25 0.5 0.75 0.9 --out JSON

Writes the result as JSON to ``--out`` and its markdown table beside it (``.md``), and prints the table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from biview_touch_ros.data.corpus.mask_stats import format_markdown, masking_incentive


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of the mask-incentive statistic."""
    parser.add_argument("corpus", help="a written corpus directory (biview-touch corpus)")
    parser.add_argument("--p", nargs="+", type=float, default=[0.0, 0.25, 0.5, 0.75, 0.9], help="distractor rates")
    parser.add_argument("--draws", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", required=True, help="JSON output path (a .md table is written beside it)")


def main(args: argparse.Namespace) -> int:
    """Compute and write the statistic; returns the exit status (2 on a ``--p`` outside [0, 1])."""
    bad = [p for p in args.p if not 0.0 <= p <= 1.0]
    if bad:
        print(f"mask_stats: --p values must be in [0, 1], got {bad}")
        return 2
    res = masking_incentive(args.corpus, args.p, args.draws, args.seed)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))
    table = format_markdown(res)
    out.with_suffix(".md").write_text(table + "\n")
    print(table)
    return 0


if __name__ == "__main__":
    _parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(_parser)
    sys.exit(main(_parser.parse_args()))
