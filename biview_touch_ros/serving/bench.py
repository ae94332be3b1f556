"""Inference latency and throughput of every runtime, in one run (``biview-touch bench``).

For each model config x runtime cell (:mod:`biview_touch_ros.serving.runtimes`, float32 or bfloat16)
x thread count x batch size, :func:`run_bench` measures of the frozen module
(:class:`~biview_touch_ros.serving.frozen.FrozenBiView`): p50 / p99 latency (ms), windows/s, FLOPs per
window (``torch.utils.flop_counter``), achieved GFLOP/s against the matmul roofline measured in the
same run for that dtype and thread count, the speed-up over eager fp32 at ``threads[0]`` (same config
and batch), the max abs output difference from eager fp32 on a reference window (probabilities and
force separately, tolerances from ``config/runtimes.yaml``) and the build time (cold unless a cache
directory is given). Timing rounds are interleaved over all cells; each round gives every cell
``max_seconds / rounds`` of calls and p50 / p99 pool the rounds. Models are freshly initialized unless
a checkpoint is given. Settings: :class:`~biview_touch_ros.serving.bench_settings.BenchSettings`.
"""

from __future__ import annotations

import os
import platform
import tempfile
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.model import BiViewTouch, ModelConfig
from biview_touch_ros.model.biview import flop_counter
from biview_touch_ros.model.heads import ReadoutHeads
from biview_touch_ros.serving.bench_settings import BenchSettings, RuntimeCell
from biview_touch_ros.serving.checkpoint import build_heads, build_model, load_checkpoint
from biview_touch_ros.serving.frozen import FrozenBiView, output_kind
from biview_touch_ros.serving.inference import Predictor, resolve_dtype
from biview_touch_ros.serving.reference import Reference, derived_reference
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
    configs = [checkpoint] if checkpoint else list(opts.configs)
    own_cache = None
    if cache_dir is None:
        own_cache = tempfile.TemporaryDirectory(prefix="biview-bench-cache-")
        cache_dir = own_cache.name
    base_threads = torch.get_num_threads()
    built = _Built()
    try:
        roof = measure_rooflines(opts)
        for config in configs:
            _build_config(built, config, opts, checkpoint, cache_dir, progress)
        _time_rounds(built.cells, opts, progress)
    finally:
        torch.set_num_threads(base_threads)
        if own_cache is not None:
            own_cache.cleanup()
    rows = _rows(built, opts, roof)
    return {
        "machine": {"platform": platform.platform(), "processor": platform.processor(),
                    "torch": torch.__version__, "cpu_count": os.cpu_count()},
        "baseline": f"torch float32, {opts.threads[0]} thread(s), same config and batch",
        "roofline_gflops": roof,
        "rounds": opts.rounds,
        "rows": [asdict(r) for r in rows],
        "skipped": built.skipped,
    }


@dataclass
class _Built:
    """What the build step of :func:`run_bench` produced: cells, skips, FLOPs per window, parameters."""

    cells: list[_Cell] = field(default_factory=list)
    skipped: list[dict[str, str]] = field(default_factory=list)
    #: (config name, batch) -> FLOPs per window
    flops: dict[tuple[str, int], float] = field(default_factory=dict)
    #: config name -> parameters, millions
    params: dict[str, float] = field(default_factory=dict)


def measure_rooflines(opts: BenchSettings) -> dict[str, float]:
    """``"<dtype>/<threads>"`` -> measured matmul GFLOP/s, for every thread count and cell dtype of ``opts``."""
    roof: dict[str, float] = {}
    for th in opts.threads:
        torch.set_num_threads(th)
        for dt in sorted({c.dtype for c in opts.cells}):
            roof[f"{dt}/{th}"] = matmul_roofline(resolve_dtype(dt), opts.roofline_matmul_n, opts.roofline_seconds)
    return roof


def _build_config(built: _Built, config: str, opts: BenchSettings, checkpoint: str | None,
                  cache_dir: str | os.PathLike, progress: bool) -> None:
    """One model config (or the checkpoint): its FLOPs, parameters and every (cell, threads) runtime."""
    frozen = build_frozen(config, HandLayout.default(), checkpoint=checkpoint)
    name = frozen.model.cfg.name
    built.params[name] = sum(p.numel() for p in frozen.model.parameters()) / 1e6
    for b in opts.batch_sizes:
        built.flops[(name, b)] = count_flops(frozen, b) / b
    reference = derived_reference(frozen)
    for cell in opts.cells:
        for th in opts.threads:
            torch.set_num_threads(th)
            label = f"{name} {cell.runtime} {cell.dtype} {th} thread(s)"
            try:
                rt = build_runtime(cell.runtime, frozen, dtype=cell.dtype, threads=th, cache_dir=cache_dir)
            except RuntimeBuildError as exc:
                built.skipped.append({"cell": label, "reason": str(exc)})
                if progress:
                    print(f"  skipped {label}: {exc}", flush=True)
                continue
            c = _checked_cell(name, cell, th, rt, frozen, reference)
            for b in opts.batch_sizes:  # warm-up (first dynamic-batch compilation included)
                inputs = _inputs(frozen, b)
                for _ in range(opts.warmup_iters):
                    rt(*inputs)
            built.cells.append(c)
            if progress:
                print(f"  built {label} in {rt.prepare_seconds:.1f} s; max abs diff vs eager fp32: "
                      f"probabilities {c.diff_prob:.2g}, force {c.diff_force:.2g} N"
                      f"{'' if c.passed else ' (BEYOND TOLERANCE)'}", flush=True)


def _checked_cell(name: str, cell: RuntimeCell, threads: int, rt: Runtime, frozen: FrozenBiView,
                  reference: Reference) -> _Cell:
    """A built runtime with its worst probability / force difference from eager fp32 on ``reference``."""
    check = check_runtime(rt, reference)
    diff = check.max_abs_diff
    prob = max(v for k, v in diff.items() if output_kind(k) == "probability")
    force = max(v for k, v in diff.items() if output_kind(k) == "force_n")
    return _Cell(name, cell, threads, rt, frozen, prob, force, check.passed, {})


def _time_rounds(cells: list[_Cell], opts: BenchSettings, progress: bool) -> None:
    """``opts.rounds`` interleaved rounds: each gives every (cell, batch) ``max_seconds / rounds`` of calls."""
    per_round = opts.max_seconds / opts.rounds
    calls = max(1, -(-opts.min_iters // opts.rounds))
    for r in range(opts.rounds):
        for c in cells:
            for b in opts.batch_sizes:
                _time_calls(c, b, _inputs(c.frozen, b), calls, per_round)
        if progress:
            print(f"  timing round {r + 1}/{opts.rounds} done", flush=True)


def _rows(built: _Built, opts: BenchSettings, roof: dict[str, float]) -> list[BenchRow]:
    """One row per (cell, batch): percentiles, rates, achieved vs roofline GFLOP/s, speed-up over eager fp32."""
    p50s = {(c.config, c.cell.runtime, c.cell.dtype, c.threads, b): float(np.percentile(c.latencies[b], 50))
            for c in built.cells for b in opts.batch_sizes}
    rows: list[BenchRow] = []
    for c in built.cells:
        for b in opts.batch_sizes:
            lat = np.asarray(c.latencies[b])
            p50 = p50s[(c.config, c.cell.runtime, c.cell.dtype, c.threads, b)]
            f = built.flops[(c.config, b)]
            achieved = f * b / p50 / 1e9
            rf = roof[f"{c.cell.dtype}/{c.threads}"]
            base = p50s.get((c.config, "torch", "float32", opts.threads[0], b))
            rows.append(BenchRow(
                config=c.config, runtime=c.cell.runtime, dtype=c.cell.dtype, threads=c.threads, batch=b,
                iters=int(lat.size), p50_ms=p50 * 1e3, p99_ms=float(np.percentile(lat, 99)) * 1e3,
                windows_per_s=b / p50, gflop_per_window=f / 1e9, achieved_gflops=achieved, roofline_gflops=rf,
                roofline_frac=achieved / rf, speedup_vs_eager_fp32=(base / p50) if base else float("nan"),
                max_abs_diff_prob=c.diff_prob, max_abs_diff_force=c.diff_force, check_passed=c.passed,
                build_seconds=c.runtime.prepare_seconds, params_m=built.params[c.config]))
    return rows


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
