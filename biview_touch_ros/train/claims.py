"""``claims.json``: the method's claims as numbers with 95 % CIs against a control, computed, never typed.

Each claim is ``{"id", "question", "method", "reference", "metric", "value", "ci_low", "ci_high",
"holds", "n", "ci_method", "detail"}``. ``value`` is a paired difference (method - reference) over
runs that share their labelled sessions and head seed (same draw, same seed), or a statistic of
its own (a Spearman rho, an ECE change); ``holds`` follows from the interval only:

* ``"greater"`` claims hold when ``ci_low > 0``;
* ``"less"`` claims hold when ``ci_high < 0``;
* ``"no_gain"`` claims (no gain where there is no coupling) hold when ``ci_high < margin`` (the gain
  is bounded above by a practically irrelevant margin, ``claims.no_gain_margin`` in
  ``config/evaluate.yaml``).

The hidden-load claims (``cross_completes_hidden_load_on_coupled``, ``pretrained_completes_hidden_load``,
``no_hidden_load_gain_on_uncoupled``) use the probe-only ``hidden_load`` task (the load of the target
hand's hidden regions, ``data/hidden_load.py``, which on coupled tasks only the other hand can supply)
at the claims' split / visibility / budget; their values are R² differences (R² units, not pp) and
the no-gain margin is ``claims.hidden_load_no_gain_margin``. ``hidden_load_needs_synchronized_source`` is
the mechanism test on the same target: the main backbone's hidden-load R² with the synchronized source
minus its R² when the source is replaced (each of ``claims.hidden_load_source_interventions``: the
other hand shifted in time, a phase-matched window of another session, ...), per head of the
interventions budget, paired by (draw, seed). Its control is the same frozen features and heads fed a
source that carries the task's statistics but not this moment of this session.

A claim whose inputs are missing (method not probed, stage skipped) is reported with
``holds: null`` and the reason in ``detail``; it is never dropped.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from biview_touch_ros.train.metrics import mean_ci

if TYPE_CHECKING:
    from biview_touch_ros.train.evaluate_settings import EvaluateSettings

__all__ = ["CLAIM_IDS", "build_claims"]

CLAIM_IDS = ("pretrained_beats_random_init", "cross_beats_within_on_coupled", "no_gain_on_uncoupled",
             "l_sync_gives_shift_sensitivity", "permutation_hurts_more_than_substitution",
             "dependence_maps_recover_coupling", "calibration_ece", "cross_completes_hidden_load_on_coupled",
             "pretrained_completes_hidden_load", "no_hidden_load_gain_on_uncoupled",
             "hidden_load_needs_synchronized_source")


def _claim(cid: str, question: str, method: str, reference: str, metric: str, stat: Mapping | None, rule: str,
           margin: float = 0.0, detail: str = "") -> dict[str, Any]:
    value = lo = hi = float("nan")
    n, how = 0, "none"
    if stat is not None:
        value, lo, hi, n, how = stat["mean"], stat["ci_low"], stat["ci_high"], stat["n"], stat["method"]
        value, lo, hi = (float("nan") if x is None else float(x) for x in (value, lo, hi))  # e.g. no runs at all
    holds: bool | None
    if stat is None or not all(math.isfinite(x) for x in (value, lo, hi)):
        holds = None
        detail = detail or "not computable from this run (missing inputs or a single run: no interval)"
    elif rule == "greater":
        holds = bool(lo > 0)
    elif rule == "less":
        holds = bool(hi < 0)
    elif rule == "no_gain":
        holds = bool(hi < margin)
    else:
        raise ValueError(f"unknown claim rule {rule!r}")
    return {"id": cid, "question": question, "method": method, "reference": reference, "metric": metric,
            "value": value, "ci_low": lo, "ci_high": hi, "holds": holds, "rule": rule, "margin": margin,
            "n": n, "ci_method": how, "detail": detail}


def _pick(res: Mapping, name: str) -> str | None:
    """The method row of backbone ``name`` (``name`` or ``name/bilateral``)."""
    methods = res.get("methods", {})
    for cand in (name, f"{name}/bilateral"):
        if cand in methods:
            return cand
    return None


def paired_difference(res: Mapping, method: str, reference: str, split: str, visibility: str, budget: str,
                      metric: str, group: str = "all", scale: float = 100.0) -> dict | None:
    """``mean_ci`` of (method - reference) over runs paired by (draw, seed), clustered by draw."""
    rv = res.get("run_values", {})
    a = rv.get(method, {}).get(split, {}).get(visibility, {}).get(budget)
    b = rv.get(reference, {}).get(split, {}).get(visibility, {}).get(budget)
    if not a or not b:
        return None
    ref = {(r["draw"], r["seed"]): r for r in b}
    diffs, draws = [], []
    for r in a:
        other = ref.get((r["draw"], r["seed"]))
        if other is None:
            continue
        x, y = r.get(group, {}).get(metric), other.get(group, {}).get(metric)
        if x is None or y is None or not (math.isfinite(x) and math.isfinite(y)):
            continue
        diffs.append(scale * (x - y))
        draws.append(r["draw"])
    return mean_ci(diffs, draws) if diffs else None


def _intervention_drop(res: Mapping, m: str, split: str, name: str, vis: str, metric: str, scale: float = 100.0
                       ) -> tuple[list[float], list[int]] | None:
    """Per head (draws x seeds, in (draw, seed) order): ``scale`` x (metric(paired) - metric(name)) (pp for a
    balanced accuracy at the default scale), and the heads' draws."""
    cond = res.get("interventions", {}).get(m, {}).get(split, {})
    p, x = cond.get("paired", {}).get(vis), cond.get(name, {}).get(vis)
    if not p or not x or metric not in p.get("values", {}) or metric not in x.get("values", {}):
        return None
    drops = [scale * (a - b) for a, b in zip(p["values"][metric], x["values"][metric], strict=True)]
    return drops, list(p.get("draws", [0] * len(drops)))


def _paired_drops(a: tuple[list[float], list[int]] | None, b: tuple[list[float], list[int]] | None) -> dict | None:
    """``mean_ci`` of a - b over heads paired by position ((draw, seed) order), clustered by draw."""
    if not a or not b or len(a[0]) != len(b[0]) or a[1] != b[1]:
        return None
    return mean_ci([x - y for x, y in zip(a[0], b[0], strict=True)], a[1])


def build_claims(res: Mapping, settings: EvaluateSettings) -> list[dict[str, Any]]:
    """Every claim of :data:`CLAIM_IDS` from an evaluation record (``evaluation.json``) and its settings."""
    cs = settings.claims
    main = _pick(res, settings.main_method) or settings.main_method
    ctrl = _pick(res, cs.random_init) or cs.random_init
    refs = [r for r in settings.reference_methods if r in res.get("methods", {})]
    claims = _label_efficiency_claims(res, settings, main, ctrl, refs)
    claims += _intervention_claims(res, settings)
    claims += _hidden_load_claims(res, settings, main, ctrl, refs)
    claims += _dependence_and_calibration_claims(res, settings, main)
    return claims


def _label_efficiency_claims(res: Mapping, settings: EvaluateSettings, main: str, ctrl: str,
                             refs: Sequence[str]) -> list[dict[str, Any]]:
    """Pretrained vs random init, cross vs within on coupled tasks, no gain on uncoupled tasks."""
    cs = settings.claims
    split, vis, budget = cs.split, cs.visibility, f"{cs.budget:g}"
    claims: list[dict[str, Any]] = []
    for metric in ("phase.bacc", "contact.bacc"):
        claims.append(_claim(
            "pretrained_beats_random_init",
            f"Do the pretrained frozen features beat a random-init frozen backbone of the same architecture "
            f"({metric.split('.')[0]}, {float(budget) * 100:g} % labels, {vis}-masked target)?",
            main, ctrl, f"{metric} difference (pp), {split}, {vis}, budget {budget}",
            paired_difference(res, main, ctrl, split, vis, budget, metric), "greater"))
    metric = cs.coupling_metric
    best_ref = _best_reference(res, refs, split, vis, budget, metric)
    claims.append(_claim(
        "cross_beats_within_on_coupled",
        f"On tasks with cross-hand coupling, do cross-hand features beat the best within-hand reference "
        f"({metric}, {float(budget) * 100:g} % labels, {vis}-masked target)?",
        main, best_ref, f"{metric} difference (pp) on coupled tasks, {split}, {vis}, budget {budget}",
        paired_difference(res, main, best_ref, split, vis, budget, metric, "coupled"), "greater"))
    claims.append(_claim(
        "no_gain_on_uncoupled",
        f"On tasks without coupling, is the gain over the within-hand reference below {cs.no_gain_margin:g} pp "
        f"(a cross-hand model must not invent a benefit where there is nothing to complete from)?",
        main, best_ref, f"{metric} difference (pp) on uncoupled tasks, {split}, {vis}, budget {budget}",
        paired_difference(res, main, best_ref, split, vis, budget, metric, "uncoupled"), "no_gain",
        margin=cs.no_gain_margin))
    return claims


def _intervention_claims(res: Mapping, settings: EvaluateSettings) -> list[dict[str, Any]]:
    """L_sync shift sensitivity (ablation pair) and permutation vs substitution (per visibility)."""
    metric, main_name = settings.claims.coupling_metric, settings.main_method
    isplit = settings.interventions.split
    pair = settings.sync_ablation
    w = _intervention_drop(res, pair.with_, isplit, "temporal_shift", "full", metric)
    wo = _intervention_drop(res, pair.without, isplit, "temporal_shift", "full", metric)
    stat = _paired_drops(w, wo)
    claims = [_claim(
        "l_sync_gives_shift_sensitivity",
        "Does L_sync make the features sensitive to temporal misalignment of the source (a larger drop under a "
        "temporal shift with L_sync than without)?",
        pair.with_, pair.without, f"({metric} drop under temporal_shift) with - without (pp), {isplit}, full",
        stat, "greater", detail="paired by (draw, head seed) of the interventions budget's heads")]
    for v in settings.interventions.visibilities:
        p = _intervention_drop(res, main_name, isplit, "region_permutation", v, metric)
        c = _intervention_drop(res, main_name, isplit, "cross_session_matched_phase", v, metric)
        stat = _paired_drops(p, c)
        claims.append(_claim(
            "permutation_hurts_more_than_substitution",
            f"Does permuting the source's regions hurt more than a matched-phase cross-session source ({v} "
            f"visibility)?", main_name, "cross_session_matched_phase",
            f"{metric} drop(region_permutation) - drop(cross_session_matched_phase) (pp), {isplit}, {v}", stat,
            "greater", detail="paired by (draw, head seed)"))
    return claims


def _dependence_and_calibration_claims(res: Mapping, settings: EvaluateSettings, main: str) -> list[dict[str, Any]]:
    """Dependence maps vs ground-truth coupling, and the ECE change of temperature scaling per task."""
    cs, main_name = settings.claims, settings.main_method
    dep = (res.get("dependence") or {}).get(main_name, [])
    rhos = [d["rho"] for d in dep if d.get("coupled") and d.get("rho") is not None and math.isfinite(d["rho"])]
    claims = [_claim(
        "dependence_maps_recover_coupling",
        "Do the region dependence maps recover the corpus's ground-truth coupling (Spearman rho > 0)?",
        main_name, "ground-truth coupling matrices", "Spearman rho over coupled (task, role, direction) maps",
        mean_ci(rhos) if rhos else None, "greater")]
    cal = (res.get("calibration") or {}).get(main, {})
    for task in cs.calibration_tasks:
        st = cal.get(task)
        detail = ""
        if st:
            detail = (f"ECE {st['ece_before']['mean']:.4f} -> {st['ece_after']['mean']:.4f}, temperature "
                      f"{st['temperature']['mean']:.2f} (fitted on validation sessions, scored on {cs.split})")
        claims.append(_claim(
            "calibration_ece",
            f"Does temperature scaling fitted on validation lower the test expected calibration error ({task})?",
            main, "uncalibrated (T = 1)", f"{task} ECE after - before", st.get("ece_change") if st else None,
            "less", detail=detail))
    return claims


def _best_reference(res: Mapping, refs: Sequence[str], split: str, vis: str, budget: str, metric: str) -> str:
    """The strongest within-hand reference on coupled tasks by ``metric`` (higher is better)."""
    best_ref, best_mean = None, -math.inf
    for r in refs:
        st = res.get("label_efficiency_by_task", {}).get(r, {}).get(split, {}).get(vis, {}).get(budget, {})
        mu = st.get("coupled", {}).get(metric, {}).get("mean", float("nan"))
        if mu is not None and math.isfinite(mu) and mu > best_mean:
            best_ref, best_mean = r, mu
    return best_ref or (refs[0] if refs else "within")


def _hidden_load_claims(res: Mapping, settings: EvaluateSettings, main: str, ctrl: str,
                        refs: Sequence[str]) -> list[dict[str, Any]]:
    """The three hidden-load claims per ``claims.hidden_load_visibilities`` entry (R² differences,
    paired by (draw, seed), clustered by draw)."""
    cs = settings.claims
    split, budget = cs.split, f"{cs.budget:g}"
    metric = cs.hidden_load_metric
    out: list[dict[str, Any]] = []
    for vis in cs.hidden_load_visibilities:
        where = f"{split}, {vis}, budget {budget}"
        pct = f"{float(budget) * 100:g} % labels, {vis}-masked target"
        best_ref = _best_reference(res, refs, split, vis, budget, metric)
        out += [
            _claim("cross_completes_hidden_load_on_coupled",
                   f"On coupled tasks, do cross-hand features predict the load of the target hand's hidden regions "
                   f"better than the best within-hand reference ({metric}, {pct})?",
                   main, best_ref, f"{metric} difference (R²) on coupled tasks, {where}",
                   paired_difference(res, main, best_ref, split, vis, budget, metric, "coupled", scale=1.0),
                   "greater"),
            _claim("pretrained_completes_hidden_load",
                   f"Do the pretrained frozen features predict the hidden-region load better than a random-init "
                   f"frozen backbone of the same architecture ({metric}, all tasks, {pct})?",
                   main, ctrl, f"{metric} difference (R²), all tasks, {where}",
                   paired_difference(res, main, ctrl, split, vis, budget, metric, "all", scale=1.0), "greater"),
            _claim("no_hidden_load_gain_on_uncoupled",
                   f"On tasks without coupling, is the hidden-load gain over the within-hand reference below "
                   f"{cs.hidden_load_no_gain_margin:g} R² (nothing to complete from the other hand there; {pct})?",
                   main, best_ref, f"{metric} difference (R²) on uncoupled tasks, {where}",
                   paired_difference(res, main, best_ref, split, vis, budget, metric, "uncoupled", scale=1.0),
                   "no_gain", margin=cs.hidden_load_no_gain_margin),
        ]
        iv = settings.interventions
        for name in cs.hidden_load_source_interventions:
            drop = _intervention_drop(res, settings.main_method, iv.split, name, vis, metric, scale=1.0)
            out.append(_claim(
                "hidden_load_needs_synchronized_source",
                f"Does the hidden-load readout need this moment of the other hand: does its {metric} drop when the "
                f"synchronized source is replaced by {name} ({vis}-masked target)?",
                settings.main_method, name,
                f"{metric} with the synchronized source - with {name} (R²), {iv.split}, {vis}, heads of budget "
                f"{iv.budget:g}",
                mean_ci(*drop) if drop else None, "greater",
                detail="paired by (draw, head seed) of the interventions budget's heads, clustered by draw"))
    return out


def claims_table(claims: Sequence[Mapping[str, Any]]) -> list[list[str]]:
    """Rows (id, metric, value [CI], holds) for the report."""
    rows = []
    def finite(x: Any) -> bool:
        return x is not None and bool(np.isfinite(x))

    for c in claims:
        v = "n/a" if not finite(c["value"]) else f"{c['value']:+.3f}"
        ci = ("" if not (finite(c["ci_low"]) and finite(c["ci_high"]))
              else f" [{c['ci_low']:+.3f}, {c['ci_high']:+.3f}]")
        holds = {True: "**yes**", False: "no", None: "n/a"}[c["holds"]]
        rows.append([c["id"], f"{c['method']} vs {c['reference']}", c["metric"], v + ci, str(c["n"]), holds])
    return rows
