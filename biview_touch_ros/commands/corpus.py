"""``biview-touch corpus``: write a synthetic bimanual glove corpus as rosbag2 bags + a manifest.

Usage::

    biview-touch corpus --config corpus_small.yaml --out DIR [--hours H] [--participants N]
        [--rate-hz 60] [--seed S] [--storage mcap|sqlite3] [--tasks a,b] [--resume]

The build: :func:`~biview_touch_ros.data.corpus.generate.generate_corpus`; one statistics line per
task is printed (:func:`~biview_touch_ros.data.corpus.stats.summary_lines`).
"""

from __future__ import annotations

import argparse
import sys

from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.data.corpus.config import DEFAULT_CONFIG
from biview_touch_ros.data.corpus.generate import CorpusResult, generate_corpus
from biview_touch_ros.data.corpus.stats import STATS_FILE, summary_lines
from biview_touch_ros.data.corpus.writer import STORAGE


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``biview-touch corpus``."""
    parser.add_argument("--config", default=DEFAULT_CONFIG,
                        help=f"corpus config file or shipped config name (default {DEFAULT_CONFIG})")
    parser.add_argument("--out", required=True, help="output directory (one bag per session + corpus.json)")
    parser.add_argument("--hours", type=float, help="override corpus.hours (target recorded hours)")
    parser.add_argument("--participants", type=int, help="override corpus.participants")
    parser.add_argument("--rate-hz", type=float, help="override glove.rate_hz (glove frame rate)")
    parser.add_argument("--seed", type=int, help="override corpus.seed")
    parser.add_argument("--storage", choices=sorted(STORAGE), help="override corpus.storage")
    parser.add_argument("--tasks", help="comma-separated task names: write only their sessions of the full plan")
    parser.add_argument("--resume", action="store_true", help="keep complete bags of an interrupted run")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--no-stats", action="store_true", help=f"do not compute {STATS_FILE}")


def _report(res: CorpusResult) -> None:
    """What was written, its speed, then one statistics line per task."""
    tot = res.manifest["totals"]
    print(f"wrote {res.written} session bag(s) ({res.skipped} kept) to {res.out_dir}: {tot['hours']:.3f} h recorded,"
          f" {tot['messages']} messages, {res.wall_s:.1f} s wall ({res.speed:.0f}x real time);"
          f" manifest {res.manifest_path}")
    if res.stats is not None:
        print(f"corpus statistics ({res.stats_wall_s:.1f} s) -> {res.stats_path}")
        for line in summary_lines(res.stats):
            print(f"  {line}")


def main(args: argparse.Namespace) -> int:
    """Run ``biview-touch corpus``; returns the exit status (2 on bad input)."""
    overrides = {"hours": args.hours, "participants": args.participants, "rate_hz": args.rate_hz,
                 "seed": args.seed, "storage": args.storage}
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()] if args.tasks else None
    try:
        res = generate_corpus(args.config, args.out, overrides=overrides, tasks=tasks, resume=args.resume,
                              progress=not args.no_progress, stats=not args.no_stats)
    except (ConfigError, FileExistsError) as exc:
        print(f"biview-touch corpus: error: {exc}", file=sys.stderr)
        return 2
    _report(res)
    return 0
