"""Per-stage profile of ``BiViewTouch.features`` + readout heads against a measured matmul roofline.

Prints figures, asserts nothing. For each (config, batch, threads, mode, implementation) cell it times
the whole call (no hooks) and, in a separate call of the same round, each stage through forward
hooks; rounds are interleaved over all cells and every figure is a median over rounds (this machine
is noisy: one core of two usually runs a training job). Modes: ``fp32`` (eager), ``bf16-autocast``
(fp32 weights under ``torch.autocast``, what ``Predictor(dtype="bfloat16")`` does today) and
``bf16-cast`` (weights cast to bf16 once, bf16 inputs). FLOPs per stage come from
``torch.utils.flop_counter`` (2 x multiply-accumulates of matmuls and attention; element-wise ops
count 0), measured in the same hooks; the roofline is the best fp32 / bf16 GEMM throughput over a
square 1024^3 product and the encoder-MLP shapes of each config, measured in the same rounds.

Stages (module paths of :class:`~biview_touch_ros.model.biview.BiViewTouch`):

    embed          taxel_encoder minus its blocks: DSW patch embedding, mask token, learned embeddings
    time_attn      blocks.*.time_norm + time_attn: per-taxel attention over the P patches
    cross_taxel    blocks.*.taxel_norm + cross_taxel: router (or full) attention over the C taxels
    enc_mlp        blocks.*.{time,taxel}_mlp_norm + {time,taxel}_mlp: the four encoder MLPs
    tsa_glue       the rest of the TSA blocks: residual adds, layout changes between the two stages
    region_pool    region_encoder minus its layers: anatomy-masked pooling of taxels into regions
    region_layers  region_encoder.layers: factorized temporal + region attention + MLP
    dec_self       decoder.blocks.*.self_attn (incl. its LayerNorm and residual)
    dec_cross      decoder.blocks.*.source (cross-attention or dense fusion)
    dec_mlp        decoder.blocks.*.mlp_norm + mlp
    dec_other      the rest of the decoder: geometry table, role projections, block glue, final norm
    heads          ReadoutHeads (all five tasks)
    other          the rest of the call: input checks, normalisation, concatenation

``--baseline DIR`` loads the model modules of another source tree (e.g. a copy taken before a change)
under a private package name and adds it as a second implementation, built from the *same* state dict
(the keys must match), interleaved with the current one; the JSON and the tables then hold
before/after figures and the max abs difference of the features between the two.

``--attention`` adds a table per attention call site (shapes recorded from a forward): SDPA vs the
batched-matmul path of :func:`biview_touch_ros.model.attention.attend`, fp32 and bf16, forward and
forward + backward, interleaved -- the measurements behind the rule in ``model/attention.py``.

Run (one core; core 0 is usually busy)::

    OMP_WAIT_POLICY=PASSIVE taskset -c 1 .venv/bin/python benchmarks/profile_stages.py \\
        --configs paper small --batches 1 8 --threads 1 --json artifacts/profile_stages.json
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch / OpenMP start

import argparse  # noqa: E402
import copy  # noqa: E402
import importlib.util  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import types  # noqa: E402
from collections.abc import Callable  # noqa: E402
from contextlib import nullcontext  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402
from torch import Tensor, nn  # noqa: E402

from biview_touch_ros.core.layout import HandLayout  # noqa: E402
from biview_touch_ros.core.resources import config_path  # noqa: E402
from biview_touch_ros.model.biview import flop_counter  # noqa: E402
from biview_touch_ros.model.config import ModelConfig  # noqa: E402
from biview_touch_ros.model.heads import ReadoutHeads, probabilities  # noqa: E402

STAGES: tuple[str, ...] = ("embed", "time_attn", "cross_taxel", "enc_mlp", "tsa_glue", "region_pool", "region_layers",
                           "dec_self", "dec_cross", "dec_mlp", "dec_other", "heads", "other")
MODES: tuple[str, ...] = ("fp32", "bf16-autocast", "bf16-cast")
MODULE_FILES = ("guards", "config", "attention", "embedding", "region", "encoder", "decoder", "predictor", "biview")


# ---------------------------------------------------------------------------------------- models
def load_model_package(src: Path, alias: str = "_baseline_model") -> types.ModuleType:
    """Import ``src/biview_touch_ros/model/{biview,...}.py`` as package ``alias`` (imports of
    ``biview_touch_ros.model.X`` inside those files are pointed at ``alias.X``); returns ``alias.biview``."""
    root = Path(src) / "biview_touch_ros" / "model"
    if not (root / "biview.py").is_file():
        raise SystemExit(f"--baseline {src}: no biview_touch_ros/model/biview.py under it")
    pkg = types.ModuleType(alias)
    pkg.__path__ = [str(root)]
    sys.modules[alias] = pkg
    for name in MODULE_FILES:
        path = root / f"{name}.py"
        if not path.is_file():
            continue
        text = path.read_text().replace("biview_touch_ros.model.", f"{alias}.")
        spec = importlib.util.spec_from_loader(f"{alias}.{name}", loader=None, origin=str(path))
        mod = importlib.util.module_from_spec(spec)
        mod.__file__ = str(path)
        sys.modules[f"{alias}.{name}"] = mod
        exec(compile(text, str(path), "exec"), mod.__dict__)  # noqa: S102 - a benchmark loading a source copy
        setattr(pkg, name, mod)
    return sys.modules[f"{alias}.biview"]


def freeze(module: nn.Module) -> nn.Module:
    module.eval()
    for p in module.parameters():
        p.requires_grad_(False)
    return module


@dataclass
class Impl:
    """One implementation of one config: fp32 model + heads and their bf16 copies."""

    name: str
    model: nn.Module
    heads: nn.Module
    model_bf16: nn.Module | None = None
    heads_bf16: nn.Module | None = None

    def for_mode(self, mode: str) -> tuple[nn.Module, nn.Module]:
        if mode != "bf16-cast":
            return self.model, self.heads
        if self.model_bf16 is None:
            self.model_bf16 = copy.deepcopy(self.model).to(torch.bfloat16)
            self.heads_bf16 = copy.deepcopy(self.heads).to(torch.bfloat16)
        return self.model_bf16, self.heads_bf16


def build_impls(cfg: ModelConfig, layout: HandLayout, baseline: types.ModuleType | None) -> list[Impl]:
    from biview_touch_ros.model.biview import BiViewTouch

    torch.manual_seed(0)
    model = freeze(BiViewTouch(cfg, layout))
    heads = freeze(ReadoutHeads(cfg, cfg.num_patches, layout.num_regions))
    impls = [Impl("current", model, heads)]
    if baseline is not None:
        old = baseline.BiViewTouch(cfg, layout)
        old.load_state_dict(model.state_dict(), strict=True)  # identical keys and shapes, or this raises
        impls.append(Impl("baseline", freeze(old), heads))
    return impls


def call(model: nn.Module, heads: nn.Module, x: Tensor, mode: str) -> tuple[tuple[Tensor, Tensor], dict[str, Tensor]]:
    ctx = torch.autocast("cpu", dtype=torch.bfloat16) if mode == "bf16-autocast" else nullcontext()
    with torch.inference_mode(), ctx:
        feats = model.features(x, x.flip(0))
        return feats, heads(*feats)


# ---------------------------------------------------------------------------------------- stage meter
def stage_of(path: str) -> str | None:
    """Module path (relative to BiViewTouch) -> exclusive stage key, or None (a container)."""
    parts = path.split(".")
    if path.startswith("encoder.taxel_encoder.blocks.") and len(parts) == 5:
        leaf = parts[4]
        if leaf in ("time_norm", "time_attn"):
            return "time_attn"
        if leaf in ("taxel_norm", "cross_taxel"):
            return "cross_taxel"
        if leaf in ("time_mlp_norm", "time_mlp", "taxel_mlp_norm", "taxel_mlp"):
            return "enc_mlp"
    if path.startswith("encoder.region_encoder.layers.") and len(parts) == 4:
        return "region_layers"
    if path.startswith("decoder.blocks.") and len(parts) == 4:
        return {"self_attn": "dec_self", "source": "dec_cross", "mlp_norm": "dec_mlp", "mlp": "dec_mlp"}.get(parts[3])
    return None


class StageMeter:
    """Forward hooks that accumulate a clock (seconds or FLOPs) per stage, exclusive of nested stages."""

    CONTAINERS = ("encoder.taxel_encoder", "encoder.region_encoder", "decoder")

    def __init__(self, model: nn.Module, heads: nn.Module, clock: Callable[[], float]) -> None:
        self.clock = clock
        self.handles: list = []
        self.acc: dict[str, float] = dict.fromkeys(STAGES, 0.0)
        self.inclusive: dict[str, float] = {}
        for path, mod in model.named_modules():
            if stage_of(path) is not None or path in self.CONTAINERS or (
                    path.startswith("encoder.taxel_encoder.blocks.") and path.count(".") == 3):
                self._hook(mod, path)
        self._hook(heads, "@heads")
        self._stack: list[float] = []

    def _hook(self, mod: nn.Module, path: str) -> None:
        def pre(_m, _a):  # noqa: ANN001
            self._stack.append(self.clock())

        def post(_m, _a, _o):  # noqa: ANN001
            dt = self.clock() - self._stack.pop()
            self.inclusive[path] = self.inclusive.get(path, 0.0) + dt

        self.handles += [mod.register_forward_pre_hook(pre), mod.register_forward_hook(post)]

    def remove(self) -> None:
        for h in self.handles:
            h.remove()

    def stages(self, total: float) -> dict[str, float]:
        inc = self.inclusive
        out = dict.fromkeys(STAGES, 0.0)
        for path, v in inc.items():
            s = stage_of(path)
            if s is not None:
                out[s] += v
        blocks = sum(v for p, v in inc.items() if p.startswith("encoder.taxel_encoder.blocks.") and p.count(".") == 3)
        leaves = sum(v for p, v in inc.items() if p.startswith("encoder.taxel_encoder.blocks.") and p.count(".") == 4)
        out["tsa_glue"] = blocks - leaves
        out["embed"] = inc.get("encoder.taxel_encoder", 0.0) - blocks
        region_layers = out["region_layers"]
        out["region_pool"] = inc.get("encoder.region_encoder", 0.0) - region_layers
        dec_parts = out["dec_self"] + out["dec_cross"] + out["dec_mlp"]
        out["dec_other"] = inc.get("decoder", 0.0) - dec_parts
        out["heads"] = inc.get("@heads", 0.0)
        out["other"] = total - out["heads"] - sum(inc.get(p, 0.0) for p in self.CONTAINERS)
        return out


def stage_flops(impl: Impl, x: Tensor) -> dict[str, float]:
    counter = flop_counter()
    with counter:
        meter = StageMeter(impl.model, impl.heads, lambda: float(counter.get_total_flops()))
        t0 = float(counter.get_total_flops())
        call(impl.model, impl.heads, x, "fp32")
        total = float(counter.get_total_flops()) - t0
        meter.remove()
    out = meter.stages(total)
    out["total"] = total
    return out


# ---------------------------------------------------------------------------------------- roofline
def gemm_gflops(m: int, k: int, n: int, dtype: torch.dtype, seconds: float = 0.25,
                clock: Callable[[], float] = time.perf_counter) -> float:
    a = torch.randn(m, k).to(dtype)
    b = torch.randn(k, n).to(dtype)
    for _ in range(2):
        a @ b
    reps, t0 = 0, clock()
    while reps < 3 or clock() - t0 < seconds:
        a @ b
        reps += 1
    return 2.0 * m * k * n * reps / (clock() - t0) / 1e9


# ---------------------------------------------------------------------------------------- attention paths
def attention_sites(impl: Impl, x: Tensor) -> list[dict]:
    """Shapes of every MultiHeadAttention call in one forward: dict(site, N, H, Lq, Lk, E, mask, shared_q)."""
    from biview_touch_ros.model.attention import MultiHeadAttention

    sites: dict[tuple, dict] = {}
    handles = []
    for path, mod in impl.model.named_modules():
        if isinstance(mod, MultiHeadAttention):
            def hook(m, args, kwargs, path=path):  # noqa: ANN001
                q_in, k_in = args[0], args[1]
                mask = kwargs.get("attn_mask", args[3] if len(args) > 3 else None)
                n = k_in.shape[0]
                key = (path.split(".")[-1] if "blocks" not in path else ".".join(p for p in path.split(".")
                                                                              if not p.isdigit())[-40:],
                       n, m.heads, q_in.shape[-2], k_in.shape[-2], m.dim // m.heads, mask is not None)
                sites.setdefault(key, dict(site=key[0], N=n, H=m.heads, Lq=int(q_in.shape[-2]), Lk=int(k_in.shape[-2]),
                                           E=m.dim // m.heads, mask=mask is not None, calls=0))
                sites[key]["calls"] += 1
            handles.append(mod.register_forward_pre_hook(hook, with_kwargs=True))
    call(impl.model, impl.heads, x, "fp32")
    for h in handles:
        h.remove()
    return list(sites.values())


def attention_paths_table(sites: list[dict], rounds: int, clock: Callable[[], float] = time.perf_counter) -> list[dict]:
    """Median ms of attend(path='sdpa') vs attend(path='matmul') per site, dtype and fwd / fwd+bwd."""
    import inspect

    from biview_touch_ros.model import attention as A

    if "path" not in inspect.signature(A.attend).parameters:
        print("(--attention: this attend() has no path= argument; skipped)")
        return []
    cells = []
    g = torch.Generator().manual_seed(0)
    for s in sites:
        for dtype in (torch.float32, torch.bfloat16):
            for bwd in (False, True):
                N, H, Lq, Lk, E = s["N"], s["H"], s["Lq"], s["Lk"], s["E"]
                # strided (N, H, L, E) views of a fused projection, as MultiHeadAttention passes them
                q_src = torch.randn(N, Lq, H * E, generator=g).to(dtype)
                kv_src = torch.randn(N, Lk, 2 * H * E, generator=g).to(dtype)
                mask = None
                if s["mask"]:
                    mask = torch.rand(Lq, Lk, generator=g) < 0.1
                    mask[:, 0] = True
                cells.append(dict(site=s["site"], N=N, H=H, Lq=Lq, Lk=Lk, E=E, mask=s["mask"], backward=bwd,
                                  dtype=str(dtype)[6:], q_src=q_src, kv_src=kv_src, attn_mask=mask,
                                  ms={"sdpa": [], "matmul": []}))

    def run(c: dict, path: str) -> None:
        q_src = c["q_src"].requires_grad_(c["backward"])
        kv_src = c["kv_src"].requires_grad_(c["backward"])
        H, E = c["H"], c["E"]
        with torch.set_grad_enabled(c["backward"]):
            q = q_src.unflatten(-1, (H, E)).transpose(-2, -3)
            k, v = (t.unflatten(-1, (H, E)).transpose(-2, -3) for t in kv_src.chunk(2, dim=-1))
            out = A.attend(q, k, v, attn_mask=c["attn_mask"], path=path)
            if c["backward"]:
                out.float().sum().backward()

    for c in cells:
        for path in ("sdpa", "matmul"):
            run(c, path)
    for r in range(rounds):
        for c in cells:
            for path in ("sdpa", "matmul") if r % 2 == 0 else ("matmul", "sdpa"):
                t0 = clock()
                run(c, path)
                c["ms"][path].append((clock() - t0) * 1e3)
    rows = []
    for c in cells:
        sd, mm = statistics.median(c["ms"]["sdpa"]), statistics.median(c["ms"]["matmul"])
        rows.append({k: c[k] for k in ("site", "N", "H", "Lq", "Lk", "E", "mask", "dtype", "backward")}
                    | {"sdpa_ms": sd, "matmul_ms": mm, "matmul_over_sdpa": mm / sd,
                       "rule": A.attention_path(c["Lq"], c["Lk"], getattr(torch, c["dtype"]), c["backward"],
                                                c["N"] * c["H"] * c["Lq"])})
    return rows


# ---------------------------------------------------------------------------------------- the run
@dataclass
class Cell:
    config: str
    batch: int
    threads: int
    mode: str
    impl: str
    total_ms: list[float] = field(default_factory=list)
    hooked_ms: list[float] = field(default_factory=list)
    stage_ms: dict[str, list[float]] = field(default_factory=lambda: {s: [] for s in STAGES})
    faults: list[float] = field(default_factory=list)


def median(xs: list[float]) -> float:
    return statistics.median(xs) if xs else float("nan")


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", nargs="+", default=["paper", "small"], help="model_<name>.yaml configs")
    ap.add_argument("--batches", nargs="+", type=int, default=[1, 8], help="bimanual windows per call")
    ap.add_argument("--threads", nargs="+", type=int, default=[1], help="torch intra-op threads (pin with taskset)")
    ap.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    ap.add_argument("--rounds", type=int, default=5, help="interleaved rounds (medians over rounds)")
    ap.add_argument("--reps", type=int, default=2, help="un-hooked calls per cell and round")
    ap.add_argument("--baseline", type=Path, help="source tree whose model/ is timed as a second implementation")
    ap.add_argument("--attention", action="store_true", help="also time SDPA vs matmul attention per call site")
    ap.add_argument("--attention-rounds", type=int, default=7)
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                    help="wall: perf_counter; cpu: process CPU time (1 thread: ignores time the core ran others)")
    ap.add_argument("--json", type=Path, help="write every sample and median here")
    args = ap.parse_args(argv)

    if args.clock == "cpu" and max(args.threads) > 1:
        ap.error("--clock cpu sums the CPU time of all threads: use it with --threads 1 only")
    clock = time.perf_counter if args.clock == "wall" else time.process_time
    layout = HandLayout.default()
    baseline = load_model_package(args.baseline) if args.baseline else None
    impls = {c: build_impls(ModelConfig.load(config_path(f"model_{c}.yaml")), layout, baseline) for c in args.configs}
    cfgs = {c: impls[c][0].model.cfg for c in args.configs}
    gen = torch.Generator().manual_seed(1)
    inputs = {(c, b): torch.randn(b, cfgs[c].window, layout.num_taxels, generator=gen)
              for c in args.configs for b in args.batches}

    # FLOPs per stage (fp32 graph of the current implementation; identical for the baseline)
    flops = {(c, b): stage_flops(impls[c][0], inputs[(c, b)]) for c in args.configs for b in args.batches}

    # accuracy: bf16 modes and the baseline against current fp32
    accuracy: dict[str, float] = {}
    for c in args.configs:
        for b in args.batches:
            x = inputs[(c, b)]
            ref_f, ref_h = call(impls[c][0].model, impls[c][0].heads, x, "fp32")
            ref_p = probabilities(ref_h)
            for impl in impls[c]:
                for mode in args.modes:
                    if impl.name == "current" and mode == "fp32":
                        continue
                    m, h = impl.for_mode(mode)
                    f, out = call(m, h, x.to(torch.bfloat16) if mode == "bf16-cast" else x, mode)
                    p = probabilities(out)
                    accuracy[f"{c}|b{b}|{mode}|{impl.name}|features"] = max(
                        float((a.float() - r).abs().max()) for a, r in zip(f, ref_f, strict=True))
                    accuracy[f"{c}|b{b}|{mode}|{impl.name}|probs"] = max(
                        float((p[k].float() - ref_p[k]).abs().max()) for k in ref_p if k != "force")

    cells = [Cell(c, b, t, mode, impl.name) for c in args.configs for b in args.batches for t in args.threads
             for mode in args.modes for impl in impls[c]]
    roof_shapes: dict[str, tuple[int, int, int]] = {"square1024": (1024, 1024, 1024)}
    for c in args.configs:
        cfg = cfgs[c]
        hidden = int(round(cfg.d_e * cfg.mlp_ratio))
        m = 2 * max(args.batches) * cfg.num_patches * layout.num_taxels
        roof_shapes[f"{c}_mlp_up"] = (m, cfg.d_e, hidden)
        roof_shapes[f"{c}_mlp_down"] = (m, hidden, cfg.d_e)
    roof: dict[tuple[int, str, str], list[float]] = {}

    impl_of = {(c, i.name): i for c in args.configs for i in impls[c]}
    for cell in cells:  # warm-up
        torch.set_num_threads(cell.threads)
        m, h = impl_of[(cell.config, cell.impl)].for_mode(cell.mode)
        x = inputs[(cell.config, cell.batch)]
        x = x.to(torch.bfloat16) if cell.mode == "bf16-cast" else x
        for _ in range(2):
            call(m, h, x, cell.mode)
    for r in range(args.rounds):
        for cell in cells:
            torch.set_num_threads(cell.threads)
            m, h = impl_of[(cell.config, cell.impl)].for_mode(cell.mode)
            x = inputs[(cell.config, cell.batch)]
            x = x.to(torch.bfloat16) if cell.mode == "bf16-cast" else x
            for _ in range(args.reps):
                f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
                t0 = clock()
                call(m, h, x, cell.mode)
                cell.total_ms.append((clock() - t0) * 1e3)
                cell.faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
            meter = StageMeter(m, h, clock)
            t0 = clock()
            call(m, h, x, cell.mode)
            total = clock() - t0
            meter.remove()
            cell.hooked_ms.append(total * 1e3)
            for s, v in meter.stages(total).items():
                cell.stage_ms[s].append(v * 1e3)
        for t in args.threads:
            torch.set_num_threads(t)
            for dt in (torch.float32, torch.bfloat16):
                for name, (mm, kk, nn_) in roof_shapes.items():
                    roof.setdefault((t, str(dt)[6:], name), []).append(gemm_gflops(mm, kk, nn_, dt, clock=clock))
        print(f"round {r + 1}/{args.rounds} done", file=sys.stderr, flush=True)

    roofline = {(t, d): max(median(v) for (tt, dd, _), v in roof.items() if tt == t and dd == d)
                for t in args.threads for d in ("float32", "bfloat16")}

    attn_rows: list[dict] = []
    if args.attention:
        torch.set_num_threads(args.threads[0])
        for c in args.configs:
            sites = attention_sites(impls[c][0], inputs[(c, args.batches[0])])
            for row in attention_paths_table(sites, args.attention_rounds, clock):
                attn_rows.append({"config": c, "batch": args.batches[0]} | row)

    # ------------------------------------------------------------------ report
    lines = [f"# profile_stages: torch {torch.__version__}, {platform.processor() or platform.machine()}, "
             f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}, rounds={args.rounds}, clock={args.clock}, affinity="
             f"{sorted(os.sched_getaffinity(0))}", ""]
    lines.append("## Roofline (median GEMM GFLOP/s per shape; roofline = best shape)")
    lines.append("")
    lines.append("| threads | dtype | " + " | ".join(f"{n} {s}" for n, s in roof_shapes.items()) + " | roofline |")
    lines.append("|---|---|" + "---|" * (len(roof_shapes) + 1))
    for t in args.threads:
        for d in ("float32", "bfloat16"):
            lines.append(f"| {t} | {d} | " + " | ".join(f"{median(roof[(t, d, n)]):.0f}" for n in roof_shapes)
                         + f" | {roofline[(t, d)]:.0f} |")
    lines.append("")
    lines.append("## Totals (p50 of un-hooked calls; ratio = fp32 current / cell, same config, batch, threads)")
    lines.append("")
    lines.append("| config | batch | threads | mode | impl | p50 ms | p10-p90 ms | hooked ms | speed-up vs fp32 | "
                 "GFLOP | GFLOP/s | % roofline | minor faults/call | max abs feat diff | max abs prob diff |")
    lines.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    by_key = {(c.config, c.batch, c.threads, c.mode, c.impl): c for c in cells}
    for cell in cells:
        base = by_key[(cell.config, cell.batch, cell.threads, "fp32", "current")]
        p50 = median(cell.total_ms)
        q = statistics.quantiles(cell.total_ms, n=10) if len(cell.total_ms) >= 2 else [p50] * 9
        gf = flops[(cell.config, cell.batch)]["total"] / 1e9
        rate = gf / (p50 / 1e3)
        roof_d = roofline[(cell.threads, "float32" if cell.mode == "fp32" else "bfloat16")]
        acc_f = accuracy.get(f"{cell.config}|b{cell.batch}|{cell.mode}|{cell.impl}|features", 0.0)
        acc_p = accuracy.get(f"{cell.config}|b{cell.batch}|{cell.mode}|{cell.impl}|probs", 0.0)
        lines.append(f"| {cell.config} | {cell.batch} | {cell.threads} | {cell.mode} | {cell.impl} | {p50:.1f} | "
                     f"{q[0]:.1f}-{q[-1]:.1f} | {median(cell.hooked_ms):.1f} | {median(base.total_ms) / p50:.2f}x | "
                     f"{gf:.2f} | {rate:.0f} | {100 * rate / roof_d:.1f} % | {median(cell.faults):.0f} | "
                     f"{acc_f:.1e} | {acc_p:.1e} |")
    for c in args.configs:
        for b in args.batches:
            for t in args.threads:
                group = [cell for cell in cells if (cell.config, cell.batch, cell.threads) == (c, b, t)]
                fl = flops[(c, b)]
                lines += ["", f"## Stages: {c}, batch {b}, {t} thread(s) (ms = median of hooked calls; "
                              f"% roof = stage GFLOP/s over the roofline of its dtype)", ""]
                hdr = "| stage | GFLOP | " + " | ".join(f"{g.mode} {g.impl} ms | % roof" for g in group) + " |"
                lines += [hdr, "|---|---|" + "---|---|" * len(group)]
                for s in STAGES + ("total",):
                    row = [s, f"{fl[s] / 1e9:.3f}"]
                    for g in group:
                        ms = median(g.hooked_ms) if s == "total" else median(g.stage_ms[s])
                        roof_d = roofline[(t, "float32" if g.mode == "fp32" else "bfloat16")]
                        frac = (fl[s] / 1e9) / (ms / 1e3) / roof_d if ms > 0 and fl[s] > 0 else 0.0
                        row += [f"{ms:.2f}", f"{100 * frac:.1f} %" if fl[s] > 0 else "-"]
                    lines.append("| " + " | ".join(row) + " |")
    if attn_rows:
        lines += ["", "## Attention paths per call site (median ms; matmul/sdpa < 1: the matmul path is faster)", "",
                  "| config | site | N | H | Lq | Lk | E | mask | dtype | bwd | sdpa ms | matmul ms | matmul/sdpa "
                  "| rule |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in attn_rows:
            lines.append(f"| {r['config']} | {r['site']} | {r['N']} | {r['H']} | {r['Lq']} | {r['Lk']} | {r['E']} | "
                         f"{'yes' if r['mask'] else 'no'} | {r['dtype']} | {'fwd+bwd' if r['backward'] else 'fwd'} | "
                         f"{r['sdpa_ms']:.2f} | {r['matmul_ms']:.2f} | {r['matmul_over_sdpa']:.2f} | {r['rule']} |")
    print("\n".join(lines))

    result = {
        "torch": torch.__version__, "args": {k: str(v) for k, v in vars(args).items()},
        "affinity": sorted(os.sched_getaffinity(0)),
        "roofline_gflops": {f"{t}|{d}": v for (t, d), v in roofline.items()},
        "gemm_samples": {f"{t}|{d}|{n}": v for (t, d, n), v in roof.items()},
        "flops": {f"{c}|b{b}": v for (c, b), v in flops.items()},
        "accuracy": accuracy,
        "cells": [{"config": c.config, "batch": c.batch, "threads": c.threads, "mode": c.mode, "impl": c.impl,
                   "p50_ms": median(c.total_ms), "total_ms": c.total_ms, "hooked_ms": c.hooked_ms,
                   "minor_faults": c.faults,
                   "stage_ms_p50": {s: median(v) for s, v in c.stage_ms.items()}, "stage_ms": c.stage_ms}
                  for c in cells],
        "attention_paths": attn_rows,
    }
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
