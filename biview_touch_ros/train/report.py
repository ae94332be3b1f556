"""Markdown report (plus PNG plots) rendered from an ``evaluation.json``; every number comes from it.

Tables follow the seed's shapes: label efficiency (bAcc % at each budget for phase / contact /
wrist), the L_sync ablation (bAcc at 5 % / 25 % and the whole-source temporal-shift drop), the
L_layout ablation (region-permutation drop), the intervention grid (bAcc drop vs correct pairing
per target visibility), future transitions on the held-out task, force regression under target
masking, region dependence maps against the ground truth, and the probe-only hidden-region load
(``hidden_load``: R² / MAE per visibility x budget, overall and on coupled / uncoupled tasks). The
"findings" section is rendered from the record's claims (``claims.json``: value, 95 % CI, holds,
computed by ``train/claims.py``); label efficiency is shown per target visibility and per task /
coupled vs uncoupled tasks, with the probe's steps used and chosen learning rates, and calibration
before / after temperature scaling.

Label-efficiency cells show ``mean [95 % CI]`` over budget draws x head seeds (CI clustered by
draw, see ``metrics.mean_ci``); intervention cells ``mean ± std`` over head seeds; percent (bAcc,
AUPRC) or newtons (force); ``n/a`` where a method or condition was not run.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from biview_touch_ros.core.vocab import PHASE_CLASSES, WRIST_CLASSES
from biview_touch_ros.train import plots
from biview_touch_ros.train.runlog import read_jsonl

if TYPE_CHECKING:
    from biview_touch_ros.train.evaluate_settings import EvaluateSettings

__all__ = ["record_settings", "render_markdown", "write_report"]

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
    """``mean [ci_low, ci_high]`` cell when the record has a CI, else ``mean ± std``."""
    if not stat or stat.get("mean") is None or not math.isfinite(stat["mean"]):
        return NA
    m = stat["mean"] * scale
    lo, hi = stat.get("ci_low"), stat.get("ci_high")
    if lo is not None and hi is not None and math.isfinite(lo) and math.isfinite(hi):
        return f"{m:.{digits}f} [{lo * scale:.{digits}f}, {hi * scale:.{digits}f}]"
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


def record_settings(res: Mapping) -> EvaluateSettings:
    """The evaluate settings the record was made with (``res["settings"]``), validated into their frozen form."""
    from biview_touch_ros.train.evaluate_settings import EvaluateSettings

    return EvaluateSettings.from_dict(res["settings"], "evaluation record: settings")


def _method_order(res: Mapping) -> list[str]:
    methods = list(res.get("methods", {}))
    sup = [m for m in methods if res["methods"][m]["kind"] == "supervised"]
    fro = [m for m in methods if res["methods"][m]["kind"] == "frozen"]
    main = record_settings(res).main_method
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


def visibility_table(res: Mapping, split: str) -> str:
    """bAcc % per method x (task, visibility, budget) under full / region / hand target visibility."""
    budgets = _budget_keys(res)
    byv = res.get("label_efficiency_by_visibility", {})
    vis = [v for v in ("full", "region", "hand") if any(v in (_get(byv, m, split) or {}) for m in byv)]
    tasks = (("phase", "Phase"), ("contact", "Contact"), ("wrist", "Wrist"))
    header = ["Method"] + [f"{t[1]} {v} {_pct(b)}" for t in tasks for v in vis for b in budgets]
    rows = [[_label(res, m)] + [_ms(_get(byv, m, split, v, b, f"{t}.bacc")) for t, _ in tasks for v in vis
                                for b in budgets] for m in _method_order(res)]
    return _table(header, rows)


def task_table(res: Mapping, split: str, visibility: str, budget: str, metric: str = "phase.bacc") -> str:
    """``metric`` per method x (coupled, uncoupled, each task) at one visibility and budget."""
    bt = res.get("label_efficiency_by_task", {})
    coupled = res.get("task_coupled", {})
    groups = ["coupled", "uncoupled"] + sorted({g for m in bt for g in (_get(bt, m, split, visibility, budget) or {})
                                                if g not in ("coupled", "uncoupled")})
    header = ["Method"] + [g if g in ("coupled", "uncoupled") else f"{g} ({'c' if coupled.get(g) else 'u'})"
                           for g in groups]
    rows = [[_label(res, m)] + [_ms(_get(bt, m, split, visibility, budget, g, metric)) for g in groups]
            for m in _method_order(res)]
    return _table(header, rows)


def fit_table(res: Mapping) -> str:
    """Probe protocol as run: steps used / best step / stop reason / chosen lr per method x visibility x budget."""
    rows = []
    for m in _method_order(res):
        for v, per_b in (_get(res, "probe_fit", m) or {}).items():
            for b, f in per_b.items():
                rows.append([m, v, _pct(b), str(f["runs"]), _num(f["steps_mean"], 0), str(f["steps_max"]),
                             _num(f["best_step_mean"], 0), ", ".join(f"{k} {n}" for k, n in f["stopped"].items()),
                             ", ".join(f"{x:g}" for x in f["lr"]), ", ".join(map(str, f["train_windows"]))])
    return _table(["Method", "Visibility", "Budget", "Runs", "Steps (mean)", "Steps (max)", "Best step (mean)",
                   "Stopped", "lr chosen", "Fit samples per draw"], rows)


def calibration_table(res: Mapping) -> str:
    """ECE / NLL before and after temperature scaling (fitted on validation sessions), mean [95 % CI]."""
    rows = []
    for m, per in (res.get("calibration") or {}).items():
        for t, st in per.items():
            rows.append([m, t, _ms(st["temperature"], 1.0, 2), _ms(st["ece_before"], 1.0, 4),
                         _ms(st["ece_after"], 1.0, 4), _ms(st["nll_before"], 1.0, 3), _ms(st["nll_after"], 1.0, 3),
                         str(st["runs"])])
    return _table(["Method", "Head", "Temperature", "ECE before", "ECE after", "NLL before", "NLL after", "Runs"], rows)


def claims_section(res: Mapping) -> list[str]:
    """Findings rendered from the claims (value, 95 % CI, holds)."""
    from biview_touch_ros.train.claims import claims_table

    claims = res.get("claims") or []
    if not claims:
        return ["No claims in this record (run `biview-touch evaluate`)."]
    out = [_table(["Claim", "Method vs reference", "Metric", "Value [95 % CI]", "n", "Holds"], claims_table(claims)),
           ""]
    for c in claims:
        verdict = {True: "holds", False: "does not hold", None: "not computable"}[c["holds"]]
        lo, hi = c["ci_low"], c["ci_high"]  # NaN comes back from JSON as null
        ci = (f"[{lo:+.3f}, {hi:+.3f}]" if lo is not None and hi is not None and math.isfinite(lo) and math.isfinite(hi)
              else "no interval")
        out.append(f"- **{c['id']}**: {c['question']} {c['metric']}: {_fmt(c['value'], 3)} {ci} ({c['ci_method']}, "
                   f"rule {c['rule']}) -> {verdict}." + (f" {c['detail']}" if c.get("detail") else ""))
    return out


def _drop(res: Mapping, m: str, split: str, name: str, vis: str, key: str) -> float:
    """bAcc drop (pp) of intervention ``name`` vs paired, mean over seeds."""
    base = _mean(_get(res, "interventions", m, split, "paired", vis, "metrics", key))
    val = _mean(_get(res, "interventions", m, split, name, vis, "metrics", key))
    return 100 * (base - val)


def _fmt(x: float | None, digits: int = 2) -> str:
    return NA if x is None or not math.isfinite(x) else f"{x:+.{digits}f}"


def pretraining_table(res: Mapping) -> str:
    """One row per pretrained backbone: length, teacher init weight, speed, first vs last 10 % of the log,
    and the last online probe against its random-init control."""
    rows = []
    for m, p in res.get("pretraining", {}).items():
        first, last = p.get("first_10pct", {}), p.get("last_10pct", {})
        probe = (p.get("online_probe") or [{}])[-1]

        def fl(key: str, digits: int = 3, first=first, last=last) -> str:
            return f"{_num(first.get(key), digits)} → {_num(last.get(key), digits)}"

        init = p.get("teacher_init_fraction")
        rows.append([m, p.get("variant") or "", _num(p.get("epochs_seen"), 2),
                     f"{p.get('steps')}/{p.get('total_steps')}", NA if init is None else f"{init:.1e}",
                     f"{_num(p.get('windows_per_s'), 1)} ({p.get('dtype')})", fl("comp"), fl("gap_sync"),
                     fl("gap_layout"), fl("zt_std_ratio", 2),
                     f"{_num(probe.get('probe_phase'), 3)} / {_num(probe.get('probe_phase_random_init'), 3)}"])
    return _table(["backbone", "variant", "epochs", "steps", "teacher init weight", "windows/s", "L_comp first → last",
                   "sync gap", "layout gap", "target spread", "online phase bAcc / random init"], rows)


def sync_ablation_table(res: Mapping, split: str) -> str:
    """Seed Table "Ablation of the synchronization objective" + temporal-shift drop."""
    settings = record_settings(res)
    pair = settings.sync_ablation
    budgets = _budget_keys(res)
    use = [b for b in budgets if b in ("0.05", "0.25")] or budgets
    isplit = settings.interventions.split
    rows = []
    for m, label in ((pair.without, "w/o L_sync"), (pair.with_, "w/ L_sync")):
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
    settings = record_settings(res)
    pair = settings.layout_ablation
    split = settings.interventions.split
    rows = []
    for m, label in ((pair.without, "w/o L_layout"), (pair.with_, "w/ L_layout")):
        rows.append([f"{label} ({m})"] + [_fmt(_drop(res, m, split, "region_permutation", "full", f"{t}.bacc"))
                                          for t in ("phase", "wrist", "contact")])
    return _table(["Method", "Phase drop (pp)", "Wrist drop (pp)", "Contact drop (pp)"], rows)


def intervention_table(res: Mapping, m: str) -> tuple[str, dict[str, dict[str, float]]]:
    """Seed Fig. "source-context sensitivity": bAcc (and drop vs paired) per intervention x visibility."""
    split = record_settings(res).interventions.split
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
    settings = record_settings(res)
    main = settings.main_method
    split = settings.transitions.split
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
    split = record_settings(res).force.split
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


def _has_hidden_load(res: Mapping) -> bool:
    byv = res.get("label_efficiency_by_visibility", {})
    return any("hidden_load.r2" in stat for per_s in byv.values() for per_v in per_s.values()
               for per_b in per_v.values() for stat in per_b.values())


def hidden_load_table(res: Mapping, split: str) -> str:
    """Hidden-region load (probe-only task): R² [95 % CI] all / coupled / uncoupled tasks and MAE, per
    method x masked visibility x budget (R² relative to each scored set's own variance)."""
    byv = res.get("label_efficiency_by_visibility", {})
    bt = res.get("label_efficiency_by_task", {})
    rows = []
    for m in _method_order(res):
        for v in ("region", "hand"):
            for b in _budget_keys(res):
                stat = _get(byv, m, split, v, b, "hidden_load.r2")
                if not stat:
                    continue
                rows.append([_label(res, m), v, _pct(b), _ms(stat, 1.0, 3),
                             _ms(_get(bt, m, split, v, b, "coupled", "hidden_load.r2"), 1.0, 3),
                             _ms(_get(bt, m, split, v, b, "uncoupled", "hidden_load.r2"), 1.0, 3),
                             _ms(_get(byv, m, split, v, b, "hidden_load.mae"), 1.0, 4)])
    return _table(["Method", "Visibility", "Budget", "R² all tasks", "R² coupled", "R² uncoupled",
                   "MAE all (raw units)"], rows)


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


# ---------------------------------------------------------------------------------------- plots
def _half_width(stat: Mapping | None) -> float:
    """Half-width of the 95 % CI (symmetric t-interval), or the std where the record has no CI."""
    if not stat:
        return 0.0
    lo, hi, m = stat.get("ci_low"), stat.get("ci_high"), stat.get("mean")
    if lo is not None and hi is not None and m is not None and math.isfinite(lo) and math.isfinite(hi):
        return float(hi - m)
    return float(stat.get("std") or 0.0)



def _plots(res: Mapping, out: Path, split: str) -> list[tuple[str, str]]:
    made: list[tuple[str, str]] = []
    le = res.get("label_efficiency", {})
    if le:
        curves = {}
        for task in ("phase", "contact", "wrist"):
            curves[task] = {m: [(float(b), _mean(s.get(f"{task}.bacc")), _half_width(s.get(f"{task}.bacc")))
                                for b, s in (le[m].get(split) or {}).items()] for m in _method_order(res) if m in le}
        p = plots.plot_label_efficiency(curves, out / "label_efficiency.png")
        made.append(("Label efficiency (test bAcc vs budget, full visibility; mean and 95 % CI over draws x seeds)",
                     p.name))
    settings = record_settings(res)
    main = settings.main_method
    main_m = main if main in le else f"{main}/bilateral"
    conf = _get(res, "confusion", main_m, split) or {}
    for key, classes in (("phase", PHASE_CLASSES), ("wrist", WRIST_CLASSES)):
        if key in conf:
            p = plots.plot_confusion(conf[key], classes, out / f"confusion_{key}.png",
                                     f"{main_m} {key} ({split}, largest budget, all head seeds)")
            made.append((f"Confusion matrix: {key}", p.name))
    isplit = settings.interventions.split
    if _get(res, "interventions", main, isplit):
        _, drops = intervention_table(res, main)
        cols = sorted({c for d in drops.values() for c in d}, key=lambda c: (c.split()[1], c.split()[0]))
        p = plots.plot_intervention_drops(drops, cols, out / "intervention_drops.png",
                                          f"{main}: bAcc drop vs correct pairing (pp)")
        made.append(("Intervention drops", p.name))
    if _has_hidden_load(res):
        cs = settings.claims
        vis, b = cs.visibility, f"{cs.budget:g}"
        bt = res.get("label_efficiency_by_task", {})
        vals: dict[str, dict[str, tuple[float, float, float]]] = {}
        for g in ("coupled", "uncoupled"):
            for m in _method_order(res):
                st = _get(bt, m, split, vis, b, g, "hidden_load.r2")
                if st:
                    vals.setdefault(g, {})[m] = (_mean(st), st.get("ci_low") if st.get("ci_low") is not None
                                                 else float("nan"),
                                                 st.get("ci_high") if st.get("ci_high") is not None else float("nan"))
        if vals:
            p = plots.plot_grouped_bars(vals, out / "hidden_load_r2.png",
                                        f"hidden-region load R² ({split}, {vis}, {_pct(b)} labels)", "R²")
            made.append(("Hidden-region load R² (coupled vs uncoupled tasks; mean and 95 % CI over draws x seeds)",
                         p.name))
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
            p = plots.plot_convergence(recs, out / f"convergence_{m.split('/')[0]}.png",
                                       title=f"convergence {m.split('/')[0]}")
            made.append((f"Pretraining convergence: {m.split('/')[0]}", p.name))
    return made


# ---------------------------------------------------------------------------------------- document
def render_markdown(res: Mapping, figures: Sequence[tuple[str, str]] = ()) -> str:
    """The report text (pure function of the evaluation record and the figure list)."""
    split = "test" if "test" in res.get("eval_splits", {}) else next(iter(res.get("eval_splits", {"test": 0})))
    settings = record_settings(res)
    main = settings.main_method
    parts = [
        "# BiView-Touch evaluation report",
        "",
        "Every number below is read from `evaluation.json` of this run (no value is typed in). "
        f"Label-efficiency cells: mean [95 % CI] over {len(res.get('draws', [])) or 'the'} budget draws x head seeds "
        f"{res.get('head_seeds')} (t-interval over the draw means; see `train/metrics.py:mean_ci`); other cells "
        "mean ± std over head seeds; bAcc / AUPRC in %, force in N. "
        f"Cache: `{res['cache']['path']}` ({res['cache']['num_windows']} windows, eval windows per split "
        f"{res.get('eval_splits')}).",
        "",
        "## Findings (claims.json)",
        "",
        *claims_section(res),
        "",
        "## Pretraining runs (first vs last 10 % of each run's log; online probe at the last step)",
        "",
        pretraining_table(res) if res.get("pretraining") else "No pretraining run directories were found.",
        "",
        f"## Label efficiency ({split} split, full visibility, balanced accuracy %)",
        "",
        label_efficiency_table(res, split),
    ]
    if res.get("label_efficiency_by_visibility"):
        cvis, cb = settings.claims.visibility, f"{settings.claims.budget:g}"
        parts += ["", f"## Label efficiency by target visibility ({split}, bAcc %)", "", visibility_table(res, split),
                  "", f"## Phase bAcc by task ({split}, {cvis} visibility, {_pct(cb)} labels; c = coupled, "
                      "u = uncoupled)", "", task_table(res, split, cvis, cb),
                  "", f"## Phase bAcc by task ({split}, hand visibility, {_pct(cb)} labels)", "",
                  task_table(res, split, "hand", cb),
                  "", "## Probe fitting as run (early stopping on the budget's validation sessions)", "",
                  fit_table(res)]
    if _has_hidden_load(res):
        parts += ["", f"## Hidden-region load (probe-only task `hidden_load`, {split}; R² relative to each scored "
                      "set's own variance, mean [95 % CI] over draws x head seeds)", "",
                  "The target is the mean raw reading of the target hand's hidden taxel-time cells "
                  "(`data/hidden_load.py`); on coupled tasks the other hand carries information about it that the "
                  "target hand's visible regions lack.", "", hidden_load_table(res, split)]
    if any((res.get("calibration") or {}).values()):
        parts += ["", "## Calibration (temperature per head fitted on validation sessions; scored on "
                      f"{settings.calibration.split})", "", calibration_table(res)]
    for other in res.get("eval_splits", {}):
        if other != split:
            parts += ["", f"### Label efficiency ({other} split)", "", label_efficiency_table(res, other)]
    parts += ["", f"## Synchronization-loss ablation ({split})", "", sync_ablation_table(res, split),
              "", "## Layout-loss ablation (region-permutation drop, full visibility)", "", layout_ablation_table(res)]
    if _get(res, "interventions", main):
        table, _ = intervention_table(res, main)
        parts += ["", f"## Source-context interventions ({main}, {settings.interventions.split} split, "
                      f"heads of the {_pct(str(settings.interventions.budget))} budget; "
                      "bAcc % and change vs paired in pp)", "", table]
    parts += ["", f"## Future contact transitions ({settings.transitions.split}, {main})", "",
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
