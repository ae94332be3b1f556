"""``biview-touch bench``: inference latency / throughput of every runtime (``--train CACHE``: pretraining
throughput of every execution path), printed as a table and optionally written as JSON."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.serving.bench import format_table, run_bench
from biview_touch_ros.serving.bench_settings import DTYPES, BenchSettings
from biview_touch_ros.serving.runtime_settings import RUNTIME_NAMES
from biview_touch_ros.train.bench_settings import BenchFileSettings, train_bench_settings
from biview_touch_ros.train.trainbench import TrainBenchError, format_train_table, run_train_bench

#: bench.yaml keys the inference options override (argument name = key)
OVERRIDES = ("configs", "batch_sizes", "max_seconds", "threads", "rounds")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """CLI flags of ``biview-touch bench``."""
    parser.add_argument("--bench-config", default=None, help="benchmark YAML (default config/bench.yaml)")
    parser.add_argument("--configs", nargs="+", default=None, help="model configs to measure (e.g. paper small)")
    parser.add_argument("--runtimes", nargs="+", default=None, choices=list(RUNTIME_NAMES),
                        help="only the bench.yaml cells of these runtimes")
    parser.add_argument("--dtypes", nargs="+", default=None, choices=list(DTYPES),
                        help="only the bench.yaml cells of these dtypes")
    parser.add_argument("--batch-sizes", nargs="+", type=int, default=None)
    parser.add_argument("--max-seconds", type=float, default=None, help="measured time per cell")
    parser.add_argument("--checkpoint", default=None, help="bench this checkpoint instead of random-init configs")
    parser.add_argument("--threads", type=int, nargs="+", default=None,
                        help="thread counts to measure (the first is the ratios' baseline); with --train: "
                             "torch.set_num_threads of the parent process")
    parser.add_argument("--cache-dir", default=None,
                        help="runtime cache to build from / into (default: a fresh one, so build times are cold)")
    parser.add_argument("--json", default=None, help="also write the result as JSON to this path")
    parser.add_argument("--train", default=None, metavar="CACHE",
                        help="benchmark pretraining throughput on this window cache instead (bench.yaml 'train:')")
    parser.add_argument("--train-config", default=None, metavar="NAME",
                        help="with --train: train settings the candidates run (overrides bench.yaml train.config)")
    parser.add_argument("--rounds", type=int, default=None, help="interleaved timing rounds (bench.yaml rounds)")
    parser.add_argument("--candidates", nargs="+", default=None, metavar="NAME",
                        help="with --train: only these candidates (names from bench.yaml; the first is the baseline)")


def main(args: argparse.Namespace) -> int:
    """Run the benchmark and print the table; exit code 2 on bad settings or a failed ``--train`` candidate."""
    try:
        opts = BenchFileSettings.load(args.bench_config)
        if args.train:
            if args.threads:
                torch.set_num_threads(args.threads[0])
            return _train_main(args, opts)
        opts = _inference_settings(args, opts)
    except ConfigError as exc:
        print(f"biview-touch bench: {exc}", file=sys.stderr)
        return 2
    cells = ", ".join(f"{c.runtime}/{c.dtype}" for c in opts.cells)
    print(f"biview-touch bench: configs {list(opts.configs)}, cells {cells}, threads {list(opts.threads)}, "
          f"batches {list(opts.batch_sizes)}, {opts.rounds} interleaved rounds")
    result = run_bench(opts, checkpoint=args.checkpoint, cache_dir=getattr(args, "cache_dir", None))
    return _emit(format_table(result), result, args.json)


def _inference_settings(args: argparse.Namespace, opts: BenchSettings) -> BenchSettings:
    """``opts`` with the command line's overrides and cell selection applied."""
    changes = {k: getattr(args, k, None) for k in OVERRIDES if getattr(args, k, None) is not None}
    if changes:
        opts = opts.replace("bench options", **changes)
    if getattr(args, "runtimes", None) is not None or args.dtypes is not None:
        opts = _select_cells(opts, getattr(args, "runtimes", None), args.dtypes)
    return opts


def _select_cells(opts: BenchSettings, runtimes: list[str] | None, dtypes: list[str] | None) -> BenchSettings:
    """``opts`` with only the cells of the given runtimes / dtypes (None: all); an empty selection is an error."""
    cells = [c for c in opts.cells if (runtimes is None or c.runtime in runtimes)
             and (dtypes is None or c.dtype in dtypes)]
    if not cells:
        have = ", ".join(f"{c.runtime}/{c.dtype}" for c in opts.cells)
        raise ConfigError(f"--runtimes {runtimes} / --dtypes {dtypes}: no bench.yaml cell matches (cells: {have})")
    return opts.replace("bench options", cells=[c.to_dict() for c in cells])


def _train_main(args: argparse.Namespace, opts: BenchFileSettings) -> int:
    """``bench --train CACHE``: pretraining throughput per candidate (:mod:`biview_touch_ros.train.trainbench`)."""
    try:
        settings = train_bench_settings(opts, args.bench_config or "config/bench.yaml", config=args.train_config,
                                        rounds=args.rounds, candidates=args.candidates)
        result = run_train_bench(args.train, settings)
    except (TrainBenchError, ConfigError) as exc:
        print(f"biview-touch bench --train: {exc}", file=sys.stderr)
        return 2
    return _emit(format_train_table(result), result, args.json)


def _emit(table: str, result: dict, json_path: str | None) -> int:
    """Print a benchmark's table and, if asked, write its result as JSON; exit code 0."""
    print()
    print(table)
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(result, indent=2))
        print(f"wrote {json_path}")
    return 0
