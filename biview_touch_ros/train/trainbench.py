"""``biview-touch bench --train``: pretraining throughput of each execution path, side by side, in one run.

Every candidate (compute dtype, intra-op threads, DDP ranks, ``torch.compile``, Delta-source
sampler) runs in a fresh process (so thread pools and compiled kernels never leak between
candidates) on the same cache, config and seed: the same initial weights and, per sampler, the
same batches. Candidates are interleaved over ``rounds`` (the machine is shared and noisy: compare
ratios measured in one run), and each reports

* training windows/s over ``steps`` timed optimizer steps after ``warmup_steps`` untimed ones
  (median over rounds; ratio to the first candidate, the eager fp32 baseline);
* ``windows_per_cpu_s``: the same windows over rank 0's process CPU time (all its threads): a
  figure that other load on the same cores barely moves, for comparing 1-thread candidates on a
  busy machine (it is not a throughput: 2 threads or 2 ranks are not counted twice as fast);
* the loss after ``warmup_steps + steps`` steps and its difference to the loss of the *loss
  reference* of its sampler: the first eager fp32 one-process candidate with the same ``delta_source``
  (candidates of one sampler train on identical batches, so their losses agree up to
  floating-point effects; a ``batch_partner`` run draws other Delta sources than an
  ``independent`` one, so its loss is never compared with the other sampler's). A sampler without
  an eager fp32 candidate gets one added (``eager fp32 (<sampler>) [loss reference]``, 1 thread,
  1 rank), run in the first round only.

Settings: the ``train:`` section of ``config/bench.yaml``
(:class:`~biview_touch_ros.train.bench_settings.TrainBenchSettings`). Pure torch, no ROS.
"""

from __future__ import annotations

import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from biview_touch_ros.serving.runtimes import ISA_FLAGS, cpu_flags, cpu_model, native_bf16
from biview_touch_ros.train.bench_settings import Candidate, TrainBenchSettings

__all__ = ["TrainBenchError", "cpu_facts", "format_train_table", "loss_references", "run_train_bench"]


class TrainBenchError(ValueError):
    """A ``bench --train`` candidate process failed or ran past its timeout (bad settings: ``ConfigError``)."""


# ---------------------------------------------------------------------------------------- worker
def _worker(cache: str, spec: dict[str, Any], result: str) -> None:
    """Run in a fresh process (or each torchrun rank): warm up, time, write JSON (rank 0)."""
    import torch

    from biview_touch_ros.model.attention import set_compiled_attention
    from biview_touch_ros.train import distributed as dist_glue
    from biview_touch_ros.train.config import TrainConfig
    from biview_touch_ros.train.pretrain import Pretrainer

    cand = Candidate(**spec["candidate"])
    torch.set_num_threads(cand.threads)
    set_compiled_attention(cand.compiled_attention)
    total = spec["warmup_steps"] + spec["steps"]
    base = TrainConfig.load(spec["config"])
    cfg = base.replace(batch_size=spec["batch_size"], dtype=cand.dtype, probe_every=0, snapshot_every=0,
                       plateau_patience=0, steps=max(total, base.warmup_steps + 1), delta_source=cand.delta_source)
    ctx = dist_glue.init_distributed("cpu")
    try:
        with tempfile.TemporaryDirectory() as tmp:
            tr = Pretrainer(cache, tmp, cfg, ctx=ctx, progress=False, compile=cand.compile)
            t_first = time.perf_counter()
            losses = []
            for _ in range(spec["warmup_steps"]):
                losses.append(tr.train_step()["loss"])
            warm_s = time.perf_counter() - t_first
            dist_glue.barrier(ctx)
            t0, c0 = time.perf_counter(), time.process_time()
            for _ in range(spec["steps"]):
                losses.append(tr.train_step()["loss"])
            cpu_s = time.process_time() - c0
            dist_glue.barrier(ctx)
            seconds = time.perf_counter() - t0
        mean_loss = dist_glue.all_reduce_mean({"loss": losses[-1]}, ctx)["loss"]
        if ctx.is_main:
            Path(result).write_text(json.dumps({
                "windows_per_s": spec["steps"] * cfg.batch_size / seconds, "seconds": seconds,
                "warmup_seconds": warm_s, "final_loss": mean_loss, "losses_rank0": losses,
                "cpu_seconds_rank0": cpu_s,
                "threads": torch.get_num_threads(), "world_size": ctx.world_size}))
    finally:
        dist_glue.shutdown(ctx)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _launch(cache: str, settings: TrainBenchSettings, cand: Candidate) -> dict[str, Any]:
    spec = {"candidate": asdict(cand), "config": settings.config, "batch_size": settings.batch_size,
            "warmup_steps": settings.warmup_steps, "steps": settings.steps}
    with tempfile.TemporaryDirectory() as tmp:
        result = Path(tmp) / "result.json"
        worker = ["-m", "biview_touch_ros.train.trainbench", cache, json.dumps(spec), str(result)]
        if cand.ranks > 1:
            cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", str(cand.ranks),
                   "--master-addr", "127.0.0.1", "--master-port", str(_free_port()), *worker]
        else:
            cmd = [sys.executable, *worker]
        env = dict(os.environ, OMP_NUM_THREADS=str(cand.threads))
        env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
        try:
            proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=settings.timeout_s)
        except subprocess.TimeoutExpired as exc:
            raise TrainBenchError(f"candidate {cand.name!r} ran past timeout_s={settings.timeout_s:g} s") from exc
        if proc.returncode != 0 or not result.is_file():
            tail = "\n".join((proc.stderr or proc.stdout).strip().splitlines()[-12:])
            raise TrainBenchError(f"candidate {cand.name!r} failed (exit {proc.returncode}):\n{tail}")
        return json.loads(result.read_text())


# ---------------------------------------------------------------------------------------- driver
def run_train_bench(cache: str | os.PathLike, settings: TrainBenchSettings, log=print) -> dict[str, Any]:
    """Every candidate ``rounds`` times, interleaved; returns rows with medians, ratios and loss deltas."""
    cache = str(cache)
    refs, extra = loss_references(settings.candidates)
    runs: dict[str, list[dict[str, Any]]] = {c.name: [] for c in (*settings.candidates, *extra)}
    for r in range(settings.rounds):
        for cand in (*settings.candidates, *(extra if r == 0 else ())):
            res = _launch(cache, settings, cand)
            runs[cand.name].append(res)
            log(f"bench --train round {r + 1}/{settings.rounds} {cand.name}: {res['windows_per_s']:.2f} windows/s,"
                f" loss after {settings.warmup_steps + settings.steps} steps {res['final_loss']:.5f}")
    base = settings.candidates[0]
    base_wps = statistics.median(x["windows_per_s"] for x in runs[base.name])
    rows = []
    for cand in (*settings.candidates, *extra):
        wps = [x["windows_per_s"] for x in runs[cand.name]]
        med = statistics.median(wps)
        loss = runs[cand.name][0]["final_loss"]
        ref = refs[cand.delta_source]
        ref_loss = runs[ref][0]["final_loss"]
        rank0_windows = settings.steps * settings.batch_size / cand.ranks
        per_cpu = statistics.median(rank0_windows / max(x["cpu_seconds_rank0"], 1e-9) for x in runs[cand.name])
        rows.append({**asdict(cand), "windows_per_s": med, "windows_per_s_runs": wps, "ratio": med / base_wps,
                     "windows_per_cpu_s": per_cpu,
                     "final_loss": loss, "loss_reference": ref, "loss_diff": loss - ref_loss,
                     "loss_rel_diff": abs(loss - ref_loss) / max(abs(ref_loss), 1e-12),
                     "auto_reference": cand in extra,
                     "warmup_seconds": statistics.median(x["warmup_seconds"] for x in runs[cand.name])})
    return {"settings": settings.to_dict(),
            "cache": cache, "baseline": base.name, "loss_references": refs, "rows": rows,
            "cpu_count": os.cpu_count(), "cpu": cpu_facts()}


def cpu_facts() -> dict[str, Any]:
    """What decides which candidate wins here: the CPU model, its vector / matrix ISA flags, native bf16."""
    return {"model": cpu_model(), "isa": sorted(f for f in ISA_FLAGS if f in cpu_flags()),
            "native_bf16": native_bf16("torch")}


def loss_references(candidates: tuple[Candidate, ...]) -> tuple[dict[str, str], list[Candidate]]:
    """Per Delta-source sampler, the name of its loss reference, and the reference candidates to add.

    The reference of a sampler is its first eager fp32 one-process candidate; a sampler that has none gets
    ``eager fp32 (<sampler>) [loss reference]`` (1 thread, 1 rank), returned in the list.
    """
    refs: dict[str, str] = {}
    for c in candidates:
        if c.is_loss_reference and c.delta_source not in refs:
            refs[c.delta_source] = c.name
    extra = []
    for c in candidates:
        if c.delta_source not in refs:
            add = Candidate(name=f"eager fp32 ({c.delta_source}) [loss reference]", dtype="float32", threads=1,
                            ranks=1, compile=False, delta_source=c.delta_source, compiled_attention="elementwise")
            refs[c.delta_source] = add.name
            extra.append(add)
    return refs, extra


def format_train_table(result: dict[str, Any]) -> str:
    """Markdown table of :func:`run_train_bench`'s result."""
    s = result["settings"]
    lines = [f"pretraining throughput, train config {s['config']!r}, batch {s['batch_size']}, "
             f"{s['steps']} timed steps after {s['warmup_steps']} warm-up steps, median of {s['rounds']} "
             f"interleaved rounds (auto-added loss references: 1 run), ratios vs {result['baseline']}; loss after"
             f" {s['warmup_steps'] + s['steps']} steps vs the eager fp32 run of the same Delta source (loss ref)",
             *_cpu_line(result.get("cpu")),
             "",
             "| candidate | dtype | threads x ranks | compile (short-key fp32 attention) | Delta source | windows/s |"
             " vs baseline | windows/CPU-s (rank 0) | loss | loss diff | loss ref |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        ref = "itself" if r["loss_reference"] == r["name"] else r["loss_reference"]
        compiled = f"yes ({r.get('compiled_attention', 'sdpa')})" if r["compile"] else "no"
        lines.append(f"| {r['name']} | {r['dtype']} | {r['threads']} x {r['ranks']} | {compiled}"
                     f" | {r.get('delta_source', 'independent')} | {r['windows_per_s']:.2f} | {r['ratio']:.2f}x |"
                     f" {r.get('windows_per_cpu_s', float('nan')):.2f} | {r['final_loss']:.4f} |"
                     f" {r['loss_diff']:+.2e} | {ref} |")
    return "\n".join(lines)


def _cpu_line(cpu: dict[str, Any] | None) -> list[str]:
    if not cpu:
        return []
    return [f"CPU: {cpu.get('model') or 'unknown'}; native bf16: {'yes' if cpu.get('native_bf16') else 'no'}"
            f" (flags: {', '.join(cpu.get('isa', [])) or 'none'})"]


def main(argv: list[str] | None = None) -> int:
    """Worker entry point: ``python -m biview_touch_ros.train.trainbench CACHE SPEC_JSON RESULT_FILE`` (internal)."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 3:
        print("usage: python -m biview_touch_ros.train.trainbench CACHE SPEC_JSON RESULT_FILE (internal: the"
              " bench --train candidate worker)", file=sys.stderr)
        return 2
    cache, spec, result = args
    _worker(cache, json.loads(spec), result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
