"""Markdown report (plus PNG plots) rendered from an ``evaluation.json``; every number comes from it.

Tables follow the seed's shapes: label efficiency (bAcc % at each budget for phase / contact /
wrist), the L_sync ablation (bAcc at 5 % / 25 % and the whole-source temporal-shift drop), the
L_layout ablation (region-permutation drop), the intervention grid (bAcc drop vs correct pairing
per target visibility), future transitions on the held-out task, force regression under target
masking, and region dependence maps against the ground truth. A "findings" section answers the
questions the evaluation must answer, computed from the same numbers (yes / no with the value).

Cells show ``mean ± std`` over head seeds in percent (bAcc, AUPRC) or newtons (force); ``n/a``
where a method or condition was not run.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from biview_touch_ros.model.heads import PHASE_CLASSES, WRIST_CLASSES
from biview_touch_ros.train import plots
from biview_touch_ros.train.runlog import read_jsonl

__all__ = ["render_markdown", "write_report"]

REPORT_FILE = "REPORT.md"
NA = "n/a"


# ---------------------------------------------------------------------------------------- cells
def _get(d: Any, *path: Any) -> Any:
    for p in path:
        if not isinstance(d, Mapping) or p not in d:
            return None
        d = d[p]
    return d


def _ms(stat: Mapping | None, scale: float = 100.0, digits: int = 2) -> str:
    """``mean ± std`` cell from a mean_spread record."""
    if not stat or stat.get("mean") is None or not math.isfinite(stat["mean"]):
        return NA
    m = stat["mean"] * scale
    s = (stat.get("std") or 0.0) * scale
    return f"{m:.{digits}f} ± {s:.{digits}f}" if stat.get("n", 0) > 1 else f"{m:.{digits}f}"


def _mean(stat: Mapping | None) -> float:
    if not stat or stat.get("mean") is None:
        return float("nan")
    return float(stat["mean"])


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _budget_keys(res: Mapping) -> list[str]:
    return [f"{b:g}" for b in sorted(res.get("budgets", []))]


def _pct(b: str) -> str:
    return f"{100 * float(b):g}%"


def _method_order(res: Mapping) -> list[str]:
    methods = list(res.get("methods", {}))
    sup = [m for m in methods if res["methods"][m]["kind"] == "supervised"]
    fro = [m for m in methods if res["methods"][m]["kind"] == "frozen"]
    main = res["settings"]["main_method"]
    fro.sort(key=lambda m: (m.split("/")[0] == main, m))
    return sup + fro


def _label(res: Mapping, m: str) -> str:
    info = res["methods"][m]
    if info["kind"] == "supervised":
        return f"{m} (supervised, {info.get('parameters', 0) / 1e3:.0f}K params)"
    ro = sum(info.get("readout_parameters", {}).values())
    return f"{m} (frozen {info.get('decoder')}, head {ro / 1e3:.0f}K)"


# ---------------------------------------------------------------------------------------- sections
def label_efficiency_table(res: Mapping, split: str) -> str:
    """Seed Table "Low-label recognition": bAcc % per task x budget."""
    budgets = _budget_keys(res)
    tasks = (("phase", "Phase (6-way)"), ("contact", "Contact"), ("wrist", "Wrist motion (4-way)"))
    header = ["Method"] + [f"{t[1]} {_pct(b)}" for t in tasks for b in budgets]
    rows = []
    for m in _method_order(res):
        le = _get(res, "label_efficiency", m, split) or {}
        rows.append([_label(res, m)] + [_ms(_get(le, b, f"{t}.bacc")) for t, _ in tasks for b in budgets])
    return _table(header, rows)


def _drop(res: Mapping, m: str, split: str, name: str, vis: str, key: str) -> float:
    """bAcc drop (pp) of intervention ``name`` vs paired, mean over seeds."""
    base = _mean(_get(res, "interventions", m, split, "paired", vis, "metrics", key))
    val = _mean(_get(res, "interventions", m, split, name, vis, "metrics", key))
    return 100 * (base - val)


def _fmt(x: float, digits: int = 2) -> str:
    return NA if not math.isfinite(x) else f"{x:+.{digits}f}"


def sync_ablation_table(res: Mapping, split: str) -> str:
    """Seed Table "Ablation of the synchronization objective" + temporal-shift drop."""
    pair = res["settings"]["sync_ablation"]
    budgets = _budget_keys(res)
    use = [b for b in budgets if b in ("0.05", "0.25")] or budgets
    isplit = res["settings"]["interventions"]["split"]
    rows = []
    for role, label in (("without", "w/o L_sync"), ("with", "w/ L_sync")):
        m = pair[role]
        meth = m if m in res.get("methods", {}) else f"{m}/bilateral"
        le = _get(res, "label_efficiency", meth, split) or {}
        cells = [_ms(_get(le, b, f"{t}.bacc")) for t in ("phase", "wrist") for b in use]
        cells += [_fmt(_drop(res, m, isplit, "temporal_shift", "full", f"{t}.bacc")) for t in ("phase", "wrist")]
        rows.append([f"{label} ({m})"] + cells)
    header = ["Method"] + [f"{t} bAcc {_pct(b)}" for t in ("Phase", "Wrist") for b in use] + [
        "Phase drop under temporal shift (pp)", "Wrist drop under temporal shift (pp)"]
    return _table(header, rows)


def layout_ablation_table(res: Mapping) -> str:
    """Region-permutation drops with / without L_layout."""
    pair = res["settings"]["layout_ablation"]
    split = res["settings"]["interventions"]["split"]
    rows = []
    for role, label in (("without", "w/o L_layout"), ("with", "w/ L_layout")):
        m = pair[role]
        rows.append([f"{label} ({m})"] + [_fmt(_drop(res, m, split, "region_permutation", "full", f"{t}.bacc"))
                                          for t in ("phase", "wrist", "contact")])
    return _table(["Method", "Phase drop (pp)", "Wrist drop (pp)", "Contact drop (pp)"], rows)


def intervention_table(res: Mapping, m: str) -> tuple[str, dict[str, dict[str, float]]]:
    """Seed Fig. "source-context sensitivity": bAcc (and drop vs paired) per intervention x visibility."""
    split = res["settings"]["interventions"]["split"]
    grid = _get(res, "interventions", m, split) or {}
    vis = [v for v in ("full", "region", "hand") if any(v in grid[n] for n in grid)]
    header = ["Source context"] + [f"{t} bAcc ({v})" for v in vis for t in ("Phase", "Wrist")] + ["donor found"]
    rows, drops = [], {}
    for name in grid:
        cells = []
        for v in vis:
            for t in ("phase", "wrist"):
                stat = _get(grid, name, v, "metrics", f"{t}.bacc")
                d = _drop(res, m, split, name, v, f"{t}.bacc")
                cells.append(_ms(stat) + ("" if name == "paired" or not math.isfinite(d) else f" ({-d:+.1f})"))
                drops.setdefault(f"{name}", {})[f"{t} {v}"] = d
        found = np.mean([grid[name][v]["donor_found"] for v in vis if v in grid[name]])
        cells.append(f"{100 * found:.0f}%")
        rows.append([name] + cells)
    return _table(header, rows), drops


def transition_table(res: Mapping) -> str:
    """Seed Table "future contact-transition prediction on the held-out task"."""
    main = res["settings"]["main_method"]
    split = res["settings"]["transitions"]["split"]
    grid = _get(res, "transitions", main, split) or {}
    rows = []
    for h in res.get("horizons_ms", []):
        k = f"transition.{h}ms"
        rate = _get(grid, "paired", "full", "metrics", f"{k}.prevalence")
        rows.append([f"{h} ms", _ms(rate)] + [_ms(_get(grid, n, "full", "metrics", f"{k}.bacc"))
                                               for n in ("paired", "zero_source", "no_cross_attention")]
                    + [_ms(_get(grid, "paired", "full", "metrics", f"{k}.auprc"))])
    return _table(["Horizon", "Rate (%)", "bAcc paired", "bAcc zero source", "bAcc no cross-attn", "AUPRC paired"],
                  rows)


def force_table(res: Mapping) -> str:
    """Seed Table "frozen-feature force regression" (MAE / RMSE in N)."""
    split = res["settings"]["force"]["split"]
    rows = []
    for m, per in (res.get("force") or {}).items():
        g = _get(per, split, "paired") or {}
        cells = []
        for v in ("full", "region", "hand"):
            for k in ("mae", "rmse"):
                cells.append(_ms(_get(g, v, "metrics", f"force.{k}"), scale=1.0, digits=3))
        rows.append([m] + cells)
    return _table(["Method", "MAE full", "RMSE full", "MAE masked region", "RMSE masked region", "MAE masked hand",
                   "RMSE masked hand"], rows)


def dependence_table(res: Mapping) -> str:
    """Dependence maps vs ground truth: Spearman rho and split-half reproducibility."""
    rows = []
    for m, maps in (res.get("dependence") or {}).items():
        for d in maps:
            sh = d["split_half"]
            ok = sh.get("mean") is not None and math.isfinite(sh["mean"])
            rep = (f"{sh['mean']:.2f} [{sh['p2.5']:.2f}, {sh['p97.5']:.2f}] ({sh['mode']}, {sh['repeats']}x)"
                   if ok else NA)
            rows.append([m, d["task"], d["active"], d["direction"], "yes" if d["coupled"] else "no",
                         _num(d["rho"]), _num(d["rho_centered"]), rep, str(d["windows"]), str(d["sessions"])])
    return _table(["Method", "Task", "Active hand", "Direction", "Coupled", "rho vs abs(truth)",
                   "rho vs centered abs(truth)",
                   "Split-half rho mean [2.5, 97.5 pct]", "Windows", "Sessions"], rows)


def _num(x: Any, digits: int = 2) -> str:
    return NA if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


# ---------------------------------------------------------------------------------------- findings
def findings(res: Mapping, split: str) -> list[str]:
    """The questions the evaluation must answer, answered from the numbers."""
    out = []
    main = res["settings"]["main_method"]
    refs = [r for r in res["settings"]["reference_methods"] if r in res.get("methods", {})]
    budgets = _budget_keys(res)
    low = budgets[0] if budgets else None
    le = res.get("label_efficiency", {})
    main_m = main if main in le else f"{main}/bilateral"
    if low and refs and main_m in le:
        for task, seed_gain in (("wrist", 7.1), ("phase", 14.1)):
            ours = _mean(_get(le, main_m, split, low, f"{task}.bacc"))
            best_ref = max((_mean(_get(le, r, split, low, f"{task}.bacc")) for r in refs), default=float("nan"))
            gain = 100 * (ours / best_ref - 1) if best_ref > 0 else float("nan")
            verdict = "yes" if gain > 0 else "no"
            out.append(f"**{task} at {_pct(low)} labels**: {main_m} {100 * ours:.2f} % vs best within-hand "
                       f"reference {100 * best_ref:.2f} % -> relative gain {_fmt(gain, 1)} % ({verdict}; the seed "
                       f"reports +{seed_gain} %).")
        for sup in [m for m in res["methods"] if res["methods"][m]["kind"] == "supervised"]:
            ours = _mean(_get(le, main_m, split, low, "phase.bacc"))
            theirs = _mean(_get(le, sup, split, low, "phase.bacc"))
            out.append(f"**vs {sup} at {_pct(low)}** (phase bAcc): {100 * ours:.2f} % vs {100 * theirs:.2f} % "
                       f"({'better' if ours > theirs else 'not better'}).")
    isplit = res["settings"]["interventions"]["split"]
    pair = res["settings"]["sync_ablation"]
    w = [_drop(res, pair["with"], isplit, "temporal_shift", "full", f"{t}.bacc") for t in ("phase", "wrist")]
    wo = [_drop(res, pair["without"], isplit, "temporal_shift", "full", f"{t}.bacc") for t in ("phase", "wrist")]
    if all(math.isfinite(x) for x in w + wo):
        removes = (wo[0] < w[0]) and (wo[1] < w[1])
        out.append(f"**Does removing L_sync remove temporal-shift sensitivity?** drop with L_sync phase "
                   f"{w[0]:+.2f} / wrist {w[1]:+.2f} pp, without {wo[0]:+.2f} / {wo[1]:+.2f} pp -> "
                   f"{'yes, smaller without L_sync' if removes else 'no, not smaller without L_sync'}.")
    perm = [_drop(res, main, isplit, "region_permutation", v, "wrist.bacc") for v in ("full", "region", "hand")]
    cs = [_drop(res, main, isplit, "cross_session_matched_phase", v, "wrist.bacc") for v in ("full", "region", "hand")]
    pairs = [(p, c) for p, c in zip(perm, cs, strict=True) if math.isfinite(p) and math.isfinite(c)]
    if pairs:
        more = sum(p > c for p, c in pairs)
        out.append(f"**Does region permutation hurt more than matched-phase cross-session substitution?** wrist drops "
                   f"(full/region/hand) permutation {', '.join(_fmt(p) for p, _ in pairs)} pp vs substitution "
                   f"{', '.join(_fmt(c) for _, c in pairs)} pp -> {'yes' if more == len(pairs) else 'not always'} "
                   f"({more}/{len(pairs)} visibilities).")
    dep = (res.get("dependence") or {}).get(main, [])
    if dep:
        coupled = [d["rho"] for d in dep if d["coupled"] and d["rho"] is not None and math.isfinite(d["rho"])]
        rep_c = [d["split_half"]["mean"] for d in dep if d["coupled"] and d["split_half"].get("mean") is not None]
        rep_u = [d["split_half"]["mean"] for d in dep if not d["coupled"] and d["split_half"].get("mean") is not None]
        if coupled:
            out.append(f"**Do the dependence maps recover the ground-truth coupling?** mean Spearman rho over "
                       f"{len(coupled)} coupled (task, role, direction) maps = {np.mean(coupled):.2f} "
                       f"(range {min(coupled):.2f} .. {max(coupled):.2f}); split-half reproducibility coupled "
                       f"{_num(float(np.mean(rep_c)) if rep_c else math.nan)} vs uncoupled "
                       f"{_num(float(np.mean(rep_u)) if rep_u else math.nan)}.")
    return out


# ---------------------------------------------------------------------------------------- plots
def _plots(res: Mapping, out: Path, split: str) -> list[tuple[str, str]]:
    made: list[tuple[str, str]] = []
    le = res.get("label_efficiency", {})
    if le:
        curves = {}
        for task in ("phase", "contact", "wrist"):
            curves[task] = {m: [(float(b), _mean(s.get(f"{task}.bacc")), (s.get(f"{task}.bacc") or {}).get("std") or 0)
                                for b, s in (le[m].get(split) or {}).items()] for m in _method_order(res) if m in le}
        p = plots.plot_label_efficiency(curves, out / "label_efficiency.png")
        made.append(("Label efficiency (test bAcc vs budget, mean ± std over head seeds)", p.name))
    main = res["settings"]["main_method"]
    main_m = main if main in le else f"{main}/bilateral"
    conf = _get(res, "confusion", main_m, split) or {}
    for key, classes in (("phase", PHASE_CLASSES), ("wrist", WRIST_CLASSES)):
        if key in conf:
            p = plots.plot_confusion(conf[key], classes, out / f"confusion_{key}.png",
                                     f"{main_m} {key} ({split}, largest budget, all head seeds)")
            made.append((f"Confusion matrix: {key}", p.name))
    isplit = res["settings"]["interventions"]["split"]
    if _get(res, "interventions", main, isplit):
        _, drops = intervention_table(res, main)
        cols = sorted({c for d in drops.values() for c in d}, key=lambda c: (c.split()[1], c.split()[0]))
        p = plots.plot_intervention_drops(drops, cols, out / "intervention_drops.png",
                                          f"{main}: bAcc drop vs correct pairing (pp)")
        made.append(("Intervention drops", p.name))
    names = list(res.get("region_names") or [])
    for m, maps in (res.get("dependence") or {}).items():
        by_group: dict[str, dict[str, tuple]] = {}
        titles: dict[str, dict[str, str]] = {}
        for d in maps:
            by_group.setdefault(d["group"], {})[d["direction"]] = (np.asarray(d["adjusted"]), np.asarray(d["truth"]))
            titles.setdefault(d["group"], {})[d["direction"]] = f"rho={_num(d['rho'])}"
        for g, mp in by_group.items():
            k = len(next(iter(mp.values()))[0])
            fname = f"dependence_{m}_{g.replace('|', '_')}.png"
            p = plots.plot_dependence_maps(mp, names if len(names) == k else [str(i) for i in range(k)],
                                           out / fname, titles[g])
            made.append((f"Dependence maps {m} {g}", p.name))
    for m, info in res.get("methods", {}).items():
        if info["kind"] != "frozen" or "/" in m and not m.endswith("bilateral"):
            continue
        run_dir = Path(info["backbone"]).parent
        recs = read_jsonl(run_dir / "metrics.jsonl") if (run_dir / "metrics.jsonl").is_file() else []
        if recs:
            p = plots.plot_loss_curve(recs, out / f"loss_{m.split('/')[0]}.png", title=f"pretraining {m}")
            made.append((f"Pretraining loss: {m.split('/')[0]}", p.name))
    return made


# ---------------------------------------------------------------------------------------- document
def render_markdown(res: Mapping, figures: Sequence[tuple[str, str]] = ()) -> str:
    """The report text (pure function of the evaluation record and the figure list)."""
    split = "test" if "test" in res.get("eval_splits", {}) else next(iter(res.get("eval_splits", {"test": 0})))
    main = res["settings"]["main_method"]
    parts = [
        "# BiView-Touch evaluation report",
        "",
        "Every number below is read from `evaluation.json` of this run (no value is typed in). "
        f"Cells: mean ± std over head seeds {res.get('head_seeds')}; bAcc / AUPRC in %, force in N. "
        f"Cache: `{res['cache']['path']}` ({res['cache']['num_windows']} windows, eval windows per split "
        f"{res.get('eval_splits')}).",
        "",
        "## Findings",
        "",
        *[f"- {f}" for f in findings(res, split)],
        "",
        f"## Label efficiency ({split} split, balanced accuracy %)",
        "",
        label_efficiency_table(res, split),
    ]
    for other in res.get("eval_splits", {}):
        if other != split:
            parts += ["", f"### Label efficiency ({other} split)", "", label_efficiency_table(res, other)]
    parts += ["", f"## Synchronization-loss ablation ({split})", "", sync_ablation_table(res, split),
              "", "## Layout-loss ablation (region-permutation drop, full visibility)", "", layout_ablation_table(res)]
    if _get(res, "interventions", main):
        table, _ = intervention_table(res, main)
        parts += ["", f"## Source-context interventions ({main}, {res['settings']['interventions']['split']} split, "
                      f"heads of the {_pct(str(res['settings']['interventions']['budget']))} budget; "
                      "bAcc % and change vs paired in pp)", "", table]
    parts += ["", f"## Future contact transitions ({res['settings']['transitions']['split']}, {main})", "",
              transition_table(res), "", "## Force regression under target masking (N)", "", force_table(res),
              "", "## Region dependence maps vs ground-truth coupling", "", dependence_table(res)]
    if figures:
        parts += ["", "## Figures", ""]
        for title, name in figures:
            parts += [f"### {title}", "", f"![{title}]({name})", ""]
    parts += ["", "## Notes", "", *[f"- {n}" for n in res.get("notes", [])],
              f"- Stage times (s): {res.get('timing_s')}", ""]
    return "\n".join(parts)


def write_report(res: Mapping | str | os.PathLike, out_dir: str | os.PathLike) -> Path:
    """Write ``REPORT.md`` and its PNGs to ``out_dir``; ``res`` is the record or an evaluation.json path."""
    if not isinstance(res, Mapping):
        res = json.loads(Path(res).read_text())
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    split = "test" if "test" in res.get("eval_splits", {}) else next(iter(res.get("eval_splits", {"test": 0})))
    figures = _plots(res, out, split)
    path = out / REPORT_FILE
    path.write_text(render_markdown(res, figures))
    return path
