"""``biview-touch probe CACHE --out DIR``: frozen-backbone readouts and raw baselines
(:func:`biview_touch_ros.train.probe.run_probe`), shard merging and the Predictor export."""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path

import torch

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.serving.checkpoint import CheckpointError
from biview_touch_ros.train.baselines import BASELINES
from biview_touch_ros.train.cachedata import open_cache
from biview_touch_ros.train.probe import (
    PROBE_FILE,
    ProbeError,
    ProbeSettings,
    export_checkpoint,
    merge_parts,
    parse_backbones,
    part_file,
    run_probe,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``biview-touch probe``."""
    parser.add_argument("cache", help="window cache directory")
    parser.add_argument("--out", required=True, help="probe directory (features, heads, predictions, probe.json)")
    parser.add_argument("--backbone", action="append", default=[], metavar="NAME=CHECKPOINT",
                        help="a pretrained backbone to probe (repeat for several methods)")
    parser.add_argument("--baselines", nargs="*", default=None, metavar="NAME",
                        help=f"supervised baselines to train ({', '.join(BASELINES)}; default: all in the settings)")
    parser.add_argument("--config", default=None, help="probe settings YAML (default: config/probe.yaml)")
    parser.add_argument("--export", default=None, metavar="FILE",
                        help="also write a Predictor checkpoint (backbone + heads) to FILE")
    parser.add_argument("--export-backbone", default=None, metavar="NAME",
                        help="backbone to export (default: the first --backbone)")
    parser.add_argument("--part", default=None, metavar="NAME",
                        help="run a shard of the methods in its own process: write probe.part-NAME.json")
    parser.add_argument("--no-random-init", action="store_true",
                        help="leave the random-init control out of this run (another --part trains it)")
    parser.add_argument("--random-init-from", default=None, metavar="CHECKPOINT",
                        help="architecture and input statistics of the random-init control (default: the first"
                             " --backbone); lets a controls shard run before the backbones are trained")
    parser.add_argument("--merge-parts", action="store_true",
                        help="only join OUT/probe.part-*.json into OUT/probe.json (no training)")
    parser.add_argument("--layout", default=None,
                        help="hand layout YAML the cache was built with (default: shipped config/hand_layout.yaml)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0 = default)")
    parser.add_argument("--no-progress", action="store_true")


def main(args: argparse.Namespace) -> int:
    """Entry point of ``biview-touch probe``."""
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        if args.merge_parts:
            merge_parts(args.out)
            return 0
        settings = ProbeSettings.load(args.config)
        backbones = parse_backbones(args.backbone)
        baselines = list(settings.baseline_names) if args.baselines is None else list(args.baselines)
        unknown = [b for b in baselines if b not in BASELINES]
        if unknown:
            raise ProbeError(f"unknown baseline(s) {unknown}; choose from {', '.join(BASELINES)}")
        if not backbones and not baselines and not args.random_init_from:
            raise ProbeError("nothing to probe: give --backbone NAME=CHECKPOINT and/or --baselines")
        layout = HandLayout.from_file(args.layout) if args.layout else HandLayout.default()
        record = run_probe(args.cache, args.out, backbones, baselines, settings, layout, progress=not args.no_progress,
                           part=args.part, random_init=not args.no_random_init,
                           random_init_from=Path(args.random_init_from) if args.random_init_from else None)
        if args.export:
            name = args.export_backbone or next(iter(backbones), None)
            if name not in backbones:
                raise ProbeError(f"--export-backbone {name!r} is not one of the --backbone names {list(backbones)}")
            path = export_checkpoint(args.export, backbones[name], Path(args.out), open_cache(args.cache, layout),
                                     settings, layout, record, name=name)
            print(f"exported {path}")
    except (ProbeError, ConfigError, CheckpointError, ValueError, FileNotFoundError) as exc:
        print(f"biview-touch probe: {exc}", file=sys.stderr)
        return 2
    with contextlib.suppress(Exception):
        where = Path(args.out) / (PROBE_FILE if args.part is None else part_file(args.part))
        print(f"probe: {len(record['runs'])} readouts trained; results in {where}")
    return 0
