"""``biview-touch bench``: inference latency and throughput of the full Predictor path.

For each model config × dtype × batch size it measures p50/p99 latency (ms) and windows/s of
``Predictor.predict_batch`` (backbone + readout heads) in one run, the model FLOPs per window
(``torch.utils.flop_counter``), achieved GFLOP/s against the machine's measured matmul roofline
for that dtype, and the speed-up over the eager fp32 figure of the same config and batch size.
Models are freshly initialized (timing does not depend on the weights) unless ``--checkpoint``.
Settings: ``config/bench.yaml`` (:class:`~biview_touch_ros.bench_settings.BenchSettings`).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from biview_touch_ros.bench_settings import BenchSettings
from biview_touch_ros.inference import Predictor, resolve_dtype
from biview_touch_ros.layout import HandLayout
from biview_touch_ros.model import BiViewTouch, ModelConfig
from biview_touch_ros.model.heads import ReadoutHeads
from biview_touch_ros.schema import ConfigError


@dataclass
class BenchRow:
    """One measured cell of the table."""

    config: str
    dtype: str
    batch: int
    iters: int
    p50_ms: float
    p99_ms: float
    windows_per_s: float
    gflop_per_window: float
    achieved_gflops: float
    roofline_gflops: float
    roofline_frac: float
    speedup_vs_fp32: float
    params_m: float


def matmul_roofline(dtype: torch.dtype, n: int, seconds: float) -> float:
    """Measured dense matmul throughput (GFLOP/s) for an n×n×n product in ``dtype``."""
    a = torch.randn(n, n).to(dtype)
    b = torch.randn(n, n).to(dtype)
    for _ in range(3):
        a @ b
    reps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds or reps < 3:
        a @ b
        reps += 1
    dt = time.perf_counter() - t0
    return 2.0 * n**3 * reps / dt / 1e9


def build_predictor(cfg: ModelConfig, layout: HandLayout, dtype: str, seed: int = 0) -> Predictor:
    """A Predictor around a freshly initialized model + heads (deterministic for ``seed``)."""
    torch.manual_seed(seed)
    model = BiViewTouch(cfg, layout)
    heads = ReadoutHeads(cfg, cfg.num_patches, layout.num_regions)
    return Predictor(model, heads, layout, dtype=dtype, model_id=f"{cfg.name}:random-init")


def count_flops(pred: Predictor, batch: int) -> float:
    """FLOPs of one ``predict_batch`` forward of ``batch`` windows (fp32 graph)."""
    x = torch.zeros(batch, pred.window, pred.num_taxels)
    with FlopCounterMode(display=False) as fc, torch.inference_mode():
        pred.heads(*pred.model.features(x, x))
    return float(fc.get_total_flops())


def time_cell(pred: Predictor, batch: int, warmup: int, min_iters: int, max_seconds: float) -> list[float]:
    """Latencies (s) of repeated ``predict_batch`` calls on random windows."""
    rng = np.random.default_rng(0)
    left = rng.random((batch, pred.window, pred.num_taxels), dtype=np.float32)
    right = rng.random((batch, pred.window, pred.num_taxels), dtype=np.float32)
    for _ in range(warmup):
        pred.predict_batch(left, right, batch_size=batch)
    lat: list[float] = []
    t_start = time.perf_counter()
    while len(lat) < min_iters or (time.perf_counter() - t_start) < max_seconds and len(lat) < 10_000:
        t0 = time.perf_counter()
        pred.predict_batch(left, right, batch_size=batch)
        lat.append(time.perf_counter() - t0)
        if len(lat) >= min_iters and time.perf_counter() - t_start >= max_seconds:
            break
    return lat


def run_bench(opts: BenchSettings, checkpoint: str | None = None, progress: bool = True) -> dict:
    """Measure every cell of ``opts``; returns ``{"machine": ..., "roofline": ..., "rows": [BenchRow...]}``."""
    layout = HandLayout.default()
    roof = {d: matmul_roofline(resolve_dtype(d), opts.roofline_matmul_n, opts.roofline_seconds) for d in opts.dtypes}
    rows: list[BenchRow] = []
    for name in opts.configs:
        for dt in opts.dtypes:
            if checkpoint:
                pred = Predictor.from_checkpoint(checkpoint, dtype=dt, layout=layout)
            else:
                pred = build_predictor(ModelConfig.load(name), layout, dt)
            cfg = pred.cfg
            params = sum(p.numel() for p in pred.model.parameters()) / 1e6
            for b in opts.batch_sizes:
                flops = count_flops(pred, b) / b
                lat = np.asarray(time_cell(pred, b, opts.warmup_iters, opts.min_iters, opts.max_seconds))
                p50 = float(np.percentile(lat, 50))
                achieved = flops * b / p50 / 1e9
                base = next((r for r in rows if r.config == cfg.name and r.batch == b and r.dtype == "float32"), None)
                row = BenchRow(
                    config=cfg.name, dtype=dt, batch=b, iters=len(lat), p50_ms=p50 * 1e3,
                    p99_ms=float(np.percentile(lat, 99)) * 1e3, windows_per_s=b / p50,
                    gflop_per_window=flops / 1e9, achieved_gflops=achieved, roofline_gflops=roof[dt],
                    roofline_frac=achieved / roof[dt], speedup_vs_fp32=(base.p50_ms / (p50 * 1e3)) if base else 1.0,
                    params_m=params,
                )
                rows.append(row)
                if progress:
                    print(f"  measured {cfg.name} {dt} batch {b}: p50 {row.p50_ms:.1f} ms", flush=True)
            if checkpoint:
                break
        if checkpoint:
            break
    return {
        "machine": {"platform": platform.platform(), "processor": platform.processor(),
                    "torch": torch.__version__, "threads": torch.get_num_threads()},
        "roofline_gflops": roof,
        "rows": [asdict(r) for r in rows],
    }


def format_table(result: dict) -> str:
    """Markdown table of a :func:`run_bench` result."""
    hdr = ("| config | dtype | batch | p50 ms | p99 ms | windows/s | GFLOP/window | GFLOP/s | roofline GFLOP/s "
           "| % roofline | × eager fp32 |")
    lines = [hdr, "|" + "---|" * 11]
    for r in result["rows"]:
        lines.append(
            f"| {r['config']} | {r['dtype']} | {r['batch']} | {r['p50_ms']:.1f} | {r['p99_ms']:.1f} | "
            f"{r['windows_per_s']:.1f} | {r['gflop_per_window']:.2f} | {r['achieved_gflops']:.1f} | "
            f"{r['roofline_gflops']:.0f} | {100 * r['roofline_frac']:.1f} | {r['speedup_vs_fp32']:.2f} |"
        )
    m = result["machine"]
    roof = ", ".join(f"{k} {v:.0f} GFLOP/s" for k, v in result["roofline_gflops"].items())
    lines.append("")
    lines.append(f"torch {m['torch']}, {m['threads']} threads, {m['platform']}; measured matmul roofline: {roof}")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """CLI flags of ``biview-touch bench``."""
    parser.add_argument("--bench-config", default=None, help="benchmark YAML (default config/bench.yaml)")
    parser.add_argument("--configs", nargs="+", default=None, help="model configs to measure (e.g. paper small)")
    parser.add_argument("--dtypes", nargs="+", default=None, choices=["float32", "bfloat16"])
    parser.add_argument("--batch-sizes", nargs="+", type=int, default=None)
    parser.add_argument("--max-seconds", type=float, default=None, help="measured time per cell")
    parser.add_argument("--checkpoint", default=None, help="bench this checkpoint instead of random-init configs")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    parser.add_argument("--json", default=None, help="also write the result as JSON to this path")
    parser.add_argument("--train", default=None, metavar="CACHE",
                        help="benchmark pretraining throughput on this window cache instead (bench.yaml 'train:')")
    parser.add_argument("--train-config", default=None, metavar="NAME",
                        help="with --train: train settings the candidates run (overrides bench.yaml train.config)")
    parser.add_argument("--rounds", type=int, default=None, help="with --train: interleaved rounds")
    parser.add_argument("--candidates", nargs="+", default=None, metavar="NAME",
                        help="with --train: only these candidates (names from bench.yaml; the first is the baseline)")


def _emit(table: str, result: dict, json_path: str | None) -> int:
    """Print a benchmark's table and, if asked, write its result as JSON; exit code 0."""
    print()
    print(table)
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(result, indent=2))
        print(f"wrote {json_path}")
    return 0


def _train_main(args: argparse.Namespace, opts: BenchSettings) -> int:
    """``bench --train CACHE``: pretraining throughput per candidate (train/trainbench.py)."""
    from biview_touch_ros.train.trainbench import TrainBenchError, format_train_table, run_train_bench

    try:
        settings = opts.train
        if settings is None:
            raise ConfigError(f"{args.bench_config or 'config/bench.yaml'}: train: missing (bench --train needs"
                              " the train: section)")
        changes: dict[str, object] = {}
        if args.train_config:
            changes["config"] = args.train_config
        if args.rounds:
            changes["rounds"] = args.rounds
        if args.candidates:
            by_name = {c.name: c for c in settings.candidates}
            unknown = [n for n in args.candidates if n not in by_name]
            if unknown:
                raise ConfigError(f"--candidates: unknown {unknown}; bench.yaml has {list(by_name)}")
            changes["candidates"] = [by_name[n] for n in args.candidates]
        if changes:
            settings = settings.replace("bench --train options", **changes)
        result = run_train_bench(args.train, settings)
    except (TrainBenchError, ConfigError) as exc:
        print(f"biview-touch bench --train: {exc}", file=sys.stderr)
        return 2
    return _emit(format_train_table(result), result, args.json)


def main(args: argparse.Namespace) -> int:
    """Run the benchmark and print the table."""
    try:
        opts = BenchSettings.load(args.bench_config)
        if args.train:
            return _train_main(args, opts)
        changes = {k: getattr(args, k) for k in ("configs", "dtypes", "batch_sizes", "max_seconds")
                   if getattr(args, k) is not None}
        if changes:
            opts = opts.replace("bench options", **changes)
    except ConfigError as exc:
        print(f"biview-touch bench: {exc}", file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"biview-touch bench: configs {list(opts.configs)}, dtypes {list(opts.dtypes)}, batches"
          f" {list(opts.batch_sizes)}")
    result = run_bench(opts, checkpoint=args.checkpoint)
    return _emit(format_table(result), result, args.json)
