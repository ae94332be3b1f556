"""``biview-touch bench``: inference latency and throughput of every runtime, in one run.

For each model config x runtime cell (``torch`` eager / ``torch-compile`` / ``openvino``, each in
float32 or bfloat16; :mod:`biview_touch_ros.serving.runtimes`) x thread count x batch size it measures p50 /
p99 latency (ms) and windows/s of the frozen module (backbone + readout heads + probabilities,
:class:`~biview_touch_ros.serving.frozen.FrozenBiView`), the model FLOPs per window
(``torch.utils.flop_counter``), achieved GFLOP/s against the matmul roofline measured in the same
run for that dtype and thread count, the speed-up over eager fp32 at the baseline thread count
(``threads[0]``) for the same config and batch, the max abs output difference against eager fp32
on a reference window (probabilities and force separately, with the runtime's tolerance from
``config/runtimes.yaml``), and the build time (conversion / compilation, cold: a fresh cache unless
``--cache-dir``). Timing rounds are interleaved over all cells (the machine is shared and noisy):
each round gives every cell ``max_seconds / rounds`` of calls; p50 / p99 pool the rounds.
Models are freshly initialized (timing does not depend on the weights) unless ``--checkpoint``.
Settings: ``config/bench.yaml`` (:class:`~biview_touch_ros.serving.bench_settings.BenchSettings`).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.model import BiViewTouch, ModelConfig
from biview_touch_ros.model.biview import flop_counter
from biview_touch_ros.model.heads import ReadoutHeads
from biview_touch_ros.serving.bench_settings import DTYPES, BenchSettings, RuntimeCell
from biview_touch_ros.serving.checkpoint import build_heads, build_model, load_checkpoint
from biview_touch_ros.serving.frozen import FrozenBiView, output_kind
from biview_touch_ros.serving.inference import Predictor, resolve_dtype
from biview_touch_ros.serving.reference import derived_reference
from biview_touch_ros.serving.runtime_settings import RUNTIME_NAMES
from biview_touch_ros.serving.runtimes import Runtime, RuntimeBuildError, build_runtime, check_runtime


@dataclass
class BenchRow:
    """One measured cell of the table (times in ms, rates in windows/s, GFLOP/s; diffs unitless / N)."""

    config: str
    runtime: str
    dtype: str
    threads: int
    batch: int
    iters: int
    p50_ms: float
    p99_ms: float
    windows_per_s: float
    gflop_per_window: float
    achieved_gflops: float
    roofline_gflops: float
    roofline_frac: float
    speedup_vs_eager_fp32: float
    max_abs_diff_prob: float
    max_abs_diff_force: float
    check_passed: bool
    build_seconds: float
    params_m: float


def matmul_roofline(dtype: torch.dtype, n: int, seconds: float) -> float:
    """Measured dense matmul throughput (GFLOP/s) for an n x n x n product in ``dtype`` (torch's threads)."""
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


def build_frozen(config: str, layout: HandLayout, checkpoint: str | None = None, seed: int = 0) -> FrozenBiView:
    """The frozen module of a checkpoint, or of a freshly initialized ``config`` (deterministic for ``seed``)."""
    if checkpoint:
        ckpt = load_checkpoint(checkpoint)
        return FrozenBiView(build_model(ckpt, layout), build_heads(ckpt))
    cfg = ModelConfig.load(config)
    torch.manual_seed(seed)
    return FrozenBiView(BiViewTouch(cfg, layout), ReadoutHeads(cfg, cfg.num_patches, layout.num_regions))


def count_flops(frozen: FrozenBiView, batch: int) -> float:
    """FLOPs of one forward of ``batch`` windows through the frozen module (fp32 graph)."""
    x = torch.zeros(batch, frozen.window, frozen.num_taxels)
    with flop_counter() as fc, torch.inference_mode():
        frozen(x, x)
    return float(fc.get_total_flops())


@dataclass
class _Cell:
    """One (config, runtime cell, threads) built runtime and its latencies per batch size (s)."""

    config: str
    cell: RuntimeCell
    threads: int
    runtime: Runtime
    frozen: FrozenBiView
    diff_prob: float
    diff_force: float
    passed: bool
    latencies: dict[int, list[float]]


def _inputs(frozen: FrozenBiView, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(batch)
    shape = (batch, frozen.window, frozen.num_taxels)
    return torch.rand(shape, generator=g), torch.rand(shape, generator=g)


def _time_calls(c: _Cell, batch: int, inputs: tuple[torch.Tensor, torch.Tensor], calls: int, seconds: float) -> None:
    """At least ``calls`` timed calls, more until ``seconds`` elapsed (appended to ``c.latencies[batch]``)."""
    torch.set_num_threads(c.threads)  # the torch runtimes share the process-wide pool; OpenVINO has its own
    lat = c.latencies.setdefault(batch, [])
    t_start = time.perf_counter()
    n = 0
    while n < calls or time.perf_counter() - t_start < seconds:
        t0 = time.perf_counter()
        c.runtime(*inputs)
        lat.append(time.perf_counter() - t0)
        n += 1
        if n >= 10_000:
            break


def run_bench(opts: BenchSettings, checkpoint: str | None = None, progress: bool = True,
              cache_dir: str | os.PathLike | None = None) -> dict:
    """Measure every cell of ``opts``; returns ``{"machine", "roofline_gflops", "rows": [BenchRow...], ...}``.

    Builds happen first (cold unless ``cache_dir`` holds entries), then ``opts.rounds`` interleaved
    timing rounds over every (cell, batch). A cell whose runtime cannot be built (a missing package,
    a failed conversion) is listed in ``skipped`` with the reason.
    """
    layout = HandLayout.default()
    configs = [checkpoint] if checkpoint else list(opts.configs)
    own_cache = None
    if cache_dir is None:
        own_cache = tempfile.TemporaryDirectory(prefix="biview-bench-cache-")
        cache_dir = own_cache.name
    base_threads = torch.get_num_threads()
    roof: dict[str, float] = {}
    for th in opts.threads:
        torch.set_num_threads(th)
        for dt in sorted({c.dtype for c in opts.cells}):
            roof[f"{dt}/{th}"] = matmul_roofline(resolve_dtype(dt), opts.roofline_matmul_n, opts.roofline_seconds)
    cells: list[_Cell] = []
    skipped: list[dict[str, str]] = []
    flops: dict[tuple[str, int], float] = {}
    names: dict[str, str] = {}
    params: dict[str, float] = {}
    try:
        for config in configs:
            frozen = build_frozen(config, layout, checkpoint=checkpoint)
            name = frozen.model.cfg.name
            names[config] = name
            params[name] = sum(p.numel() for p in frozen.model.parameters()) / 1e6
            for b in opts.batch_sizes:
                flops[(name, b)] = count_flops(frozen, b) / b
            reference = derived_reference(frozen)
            for cell in opts.cells:
                for th in opts.threads:
                    torch.set_num_threads(th)
                    label = f"{name} {cell.runtime} {cell.dtype} {th} thread(s)"
                    try:
                        rt = build_runtime(cell.runtime, frozen, dtype=cell.dtype, threads=th, cache_dir=cache_dir)
                    except RuntimeBuildError as exc:
                        skipped.append({"cell": label, "reason": str(exc)})
                        if progress:
                            print(f"  skipped {label}: {exc}", flush=True)
                        continue
                    check = check_runtime(rt, reference)
                    diff = check.max_abs_diff
                    prob = max(v for k, v in diff.items() if output_kind(k) == "probability")
                    force = max(v for k, v in diff.items() if output_kind(k) == "force_n")
                    c = _Cell(name, cell, th, rt, frozen, prob, force, check.passed, {})
                    for b in opts.batch_sizes:  # warm-up (first dynamic-batch compilation included)
                        inputs = _inputs(frozen, b)
                        for _ in range(opts.warmup_iters):
                            rt(*inputs)
                    cells.append(c)
                    if progress:
                        print(f"  built {label} in {rt.prepare_seconds:.1f} s; max abs diff vs eager fp32: "
                              f"probabilities {prob:.2g}, force {force:.2g} N"
                              f"{'' if check.passed else ' (BEYOND TOLERANCE)'}", flush=True)
        per_round = opts.max_seconds / opts.rounds
        calls = max(1, -(-opts.min_iters // opts.rounds))
        for r in range(opts.rounds):
            for c in cells:
                for b in opts.batch_sizes:
                    _time_calls(c, b, _inputs(c.frozen, b), calls, per_round)
            if progress:
                print(f"  timing round {r + 1}/{opts.rounds} done", flush=True)
    finally:
        torch.set_num_threads(base_threads)
        if own_cache is not None:
            own_cache.cleanup()
    rows: list[BenchRow] = []
    p50s: dict[tuple[str, str, str, int, int], float] = {}
    for c in cells:
        for b in opts.batch_sizes:
            lat = np.asarray(c.latencies[b])
            p50s[(c.config, c.cell.runtime, c.cell.dtype, c.threads, b)] = float(np.percentile(lat, 50))
    for c in cells:
        for b in opts.batch_sizes:
            lat = np.asarray(c.latencies[b])
            p50 = p50s[(c.config, c.cell.runtime, c.cell.dtype, c.threads, b)]
            f = flops[(c.config, b)]
            achieved = f * b / p50 / 1e9
            rf = roof[f"{c.cell.dtype}/{c.threads}"]
            base = p50s.get((c.config, "torch", "float32", opts.threads[0], b))
            rows.append(BenchRow(
                config=c.config, runtime=c.cell.runtime, dtype=c.cell.dtype, threads=c.threads, batch=b,
                iters=int(lat.size), p50_ms=p50 * 1e3, p99_ms=float(np.percentile(lat, 99)) * 1e3,
                windows_per_s=b / p50, gflop_per_window=f / 1e9, achieved_gflops=achieved, roofline_gflops=rf,
                roofline_frac=achieved / rf, speedup_vs_eager_fp32=(base / p50) if base else float("nan"),
                max_abs_diff_prob=c.diff_prob, max_abs_diff_force=c.diff_force, check_passed=c.passed,
                build_seconds=c.runtime.prepare_seconds, params_m=params[c.config]))
    return {
        "machine": {"platform": platform.platform(), "processor": platform.processor(),
                    "torch": torch.__version__, "cpu_count": os.cpu_count()},
        "baseline": f"torch float32, {opts.threads[0]} thread(s), same config and batch",
        "roofline_gflops": roof,
        "rounds": opts.rounds,
        "rows": [asdict(r) for r in rows],
        "skipped": skipped,
    }


def format_table(result: dict) -> str:
    """Markdown table of a :func:`run_bench` result."""
    hdr = ("| config | runtime | dtype | threads | batch | p50 ms | p99 ms | windows/s | GFLOP/window | GFLOP/s "
           "| % roofline | x eager fp32 | max abs diff prob / force N | build s |")
    lines = [hdr, "|" + "---|" * 14]
    for r in result["rows"]:
        flag = "" if r["check_passed"] else " **beyond tolerance**"
        lines.append(
            f"| {r['config']} | {r['runtime']} | {r['dtype']} | {r['threads']} | {r['batch']} | {r['p50_ms']:.1f} | "
            f"{r['p99_ms']:.1f} | {r['windows_per_s']:.1f} | {r['gflop_per_window']:.2f} | "
            f"{r['achieved_gflops']:.1f} | {100 * r['roofline_frac']:.1f} | {r['speedup_vs_eager_fp32']:.2f} | "
            f"{r['max_abs_diff_prob']:.1e} / {r['max_abs_diff_force']:.1e}{flag} | {r['build_seconds']:.1f} |"
        )
    m = result["machine"]
    roof = ", ".join(f"{k.replace('/', ' ')} thread(s) {v:.0f}" for k, v in result["roofline_gflops"].items())
    lines.append("")
    lines.append(f"torch {m['torch']}, {m['platform']}; ratios vs {result['baseline']}; {result['rounds']} "
                 f"interleaved timing rounds; measured matmul roofline (GFLOP/s): {roof}")
    for s in result.get("skipped", []):
        lines.append(f"- skipped {s['cell']}: {s['reason']}")
    return "\n".join(lines)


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


def _select_cells(opts: BenchSettings, runtimes: list[str] | None, dtypes: list[str] | None) -> BenchSettings:
    """``opts`` with only the cells of the given runtimes / dtypes (None: all); an empty selection is an error."""
    cells = [c for c in opts.cells if (runtimes is None or c.runtime in runtimes)
             and (dtypes is None or c.dtype in dtypes)]
    if not cells:
        have = ", ".join(f"{c.runtime}/{c.dtype}" for c in opts.cells)
        raise ConfigError(f"--runtimes {runtimes} / --dtypes {dtypes}: no bench.yaml cell matches (cells: {have})")
    return opts.replace("bench options", cells=[c.to_dict() for c in cells])


def main(args: argparse.Namespace) -> int:
    """Run the benchmark and print the table."""
    try:
        opts = BenchSettings.load(args.bench_config)
        if args.train:
            if args.threads:
                torch.set_num_threads(args.threads[0])
            return _train_main(args, opts)
        changes = {k: getattr(args, k, None) for k in ("configs", "batch_sizes", "max_seconds", "threads", "rounds")
                   if getattr(args, k, None) is not None}
        if changes:
            opts = opts.replace("bench options", **changes)
        if getattr(args, "runtimes", None) is not None or args.dtypes is not None:
            opts = _select_cells(opts, getattr(args, "runtimes", None), args.dtypes)
    except ConfigError as exc:
        print(f"biview-touch bench: {exc}", file=sys.stderr)
        return 2
    cells = ", ".join(f"{c.runtime}/{c.dtype}" for c in opts.cells)
    print(f"biview-touch bench: configs {list(opts.configs)}, cells {cells}, threads {list(opts.threads)}, "
          f"batches {list(opts.batch_sizes)}, {opts.rounds} interleaved rounds")
    result = run_bench(opts, checkpoint=args.checkpoint, cache_dir=getattr(args, "cache_dir", None))
    return _emit(format_table(result), result, args.json)
