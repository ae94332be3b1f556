"""``biview-touch evaluate PROBE``: score a probe run (:func:`biview_touch_ros.train.evaluate.run_evaluate`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.serving.checkpoint import CheckpointError
from biview_touch_ros.train.evaluate import EVAL_FILE, STAGES, EvaluateError, run_evaluate
from biview_touch_ros.train.evaluate_settings import EvaluateSettings


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``biview-touch evaluate``."""
    parser.add_argument("probe", help="probe directory (from `biview-touch probe`)")
    parser.add_argument("--out", default=None, help="output directory (default: PROBE/eval)")
    parser.add_argument("--cache", default=None, help="window cache (default: the one the probe run used)")
    parser.add_argument("--config", default=None, help="evaluate settings YAML (default: config/evaluate.yaml)")
    parser.add_argument("--report", default=None, metavar="DIR", help="also write the markdown report + PNGs to DIR")
    parser.add_argument("--skip", nargs="*", default=[], choices=STAGES, help="stages to skip")
    parser.add_argument("--layout", default=None,
                        help="hand layout YAML the cache was built with (default: shipped config/hand_layout.yaml)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0 = default)")


def main(args: argparse.Namespace) -> int:
    """Entry point of ``biview-touch evaluate``; 2 on a bad probe run, settings or checkpoint."""
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        settings = EvaluateSettings.load(args.config)
        layout = HandLayout.from_file(args.layout) if args.layout else None
        res = run_evaluate(args.probe, args.out, settings, cache=args.cache, skip=args.skip, report_dir=args.report,
                           layout=layout)
    except (EvaluateError, ConfigError, CheckpointError, ValueError, FileNotFoundError) as exc:
        print(f"biview-touch evaluate: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path(args.probe) / "eval"
    print(f"evaluate: wrote {out / EVAL_FILE}" + (f" and the report in {args.report}" if args.report else "")
          + f" (stage seconds: {res['timing_s']})")
    return 0
