"""Evaluation of a probe run (``biview-touch evaluate``): scores, source-context interventions, dependence.

Input: a probe directory (``biview-touch probe`` output; it names the cache, the backbones, the
trained heads and their predictions). Stages (each can be skipped, ``run_evaluate(skip=...)``):

* ``label_efficiency``: balanced accuracy / accuracy / macro-F1 (phase, contact, wrist), AUPRC +
  prevalence + bAcc per transition horizon, MAE / RMSE of force, per method x eval split x label
  budget, visibility and task group, mean with a 95 % CI over draws x head seeds; confusion matrices.
* ``interventions``: the source-context interventions (``train/interventions.py``) x target
  visibility (full / region / hand) with the heads of one budget trained at that visibility (every
  draw x head seed; CIs clustered by draw); the L_sync /
  L_layout ablation partners get the temporal-shift / region-permutation conditions.
* ``transitions``: future contact transitions on the held-out task under paired / zero-source /
  no-cross-attention context.
* ``force``: force regression with a masked target region / masked target hand.
* ``dependence``: per-region dependence maps vs the corpus's ground-truth coupling (Spearman rho,
  split-half reproducibility).

The probe-only ``hidden_load`` task (``data/hidden_load.py``) is scored as ``hidden_load.r2`` (R²
relative to the scored samples' own variance) and ``hidden_load.mae`` (raw reading units) wherever a
run fitted it (masked visibilities only), overall and per coupled / uncoupled task group, with the
labels recomputed from the cache's raw windows and the probe's masks (``probe.HiddenLoadTargets``);
the interventions score it too (labels under the interventions' own masks). A probe run without
the ``full`` visibility or without some tasks is evaluated as far as it goes: a stage (or a
visibility of a stage) whose heads or tasks were not probed is skipped with a note.

Writes ``OUT/evaluation.json`` and ``OUT/claims.json``; ``report_dir`` also renders the markdown report.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.model.losses import ObjectiveConfig
from biview_touch_ros.model.teacher import EMATeacher
from biview_touch_ros.serving.checkpoint import build_model, load_checkpoint
from biview_touch_ros.train.cachedata import CacheView, open_cache
from biview_touch_ros.train.claims import build_claims
from biview_touch_ros.train.dependence import dependence_map
from biview_touch_ros.train.evaluate_settings import RUN_METRICS, EvaluateSettings
from biview_touch_ros.train.interventions import intervened_outputs, plan_intervention, visibility_mask
from biview_touch_ros.train.metrics import mean_ci
from biview_touch_ros.train.probe import (
    PROBE_FILE,
    HiddenLoadTargets,
    SampleSet,
    eval_index,
    hidden_load_labels,
    load_head,
)
from biview_touch_ros.train.runlog import provenance, read_jsonl, write_json
from biview_touch_ros.train.scoring import aggregate_ci, confusions, score, score_target_hands

__all__ = ["CLAIMS_FILE", "EVAL_FILE", "STAGES", "EvaluateError", "EvaluateSettings", "RUN_METRICS", "run_evaluate"]

EVAL_FILE = "evaluation.json"
STAGES = ("label_efficiency", "interventions", "transitions", "force", "dependence", "calibration")
CLAIMS_FILE = "claims.json"


class EvaluateError(RuntimeError):
    """Evaluation cannot run (missing probe run, bad settings, ...)."""


# ---------------------------------------------------------------------------------------- loading
def load_backbone(path: str | Path, layout: HandLayout) -> tuple[nn.Module, EMATeacher, str]:
    """Backbone from a checkpoint plus its EMA teacher.

    The teacher comes from ``train_state.pt`` in the checkpoint's run directory when present;
    otherwise a teacher is built from the student encoder itself (noted in the returned string).
    """
    ckpt = load_checkpoint(path)
    model = build_model(ckpt, layout).eval()
    for p in model.parameters():
        p.requires_grad_(False)
    obj = ckpt.provenance.get("objective")
    objective = ObjectiveConfig.from_dict(obj) if isinstance(obj, dict) else ObjectiveConfig.load()
    state = Path(path).with_name("train_state.pt")
    # the run's schedule length (recorded since runs may be stated in epochs), else the configured steps
    steps = int(ckpt.provenance.get("total_steps") or (ckpt.provenance.get("train_config") or {}).get("steps") or 1)
    teacher = EMATeacher(model.encoder, model.cfg.d_e, model.cfg.d_d, objective.momentum_start,
                         objective.momentum_end, total_steps=max(1, steps), projection_seed=objective.projection_seed)
    note = "student encoder (no train_state.pt next to the checkpoint)"
    if state.is_file():
        st = torch.load(state, map_location="cpu", weights_only=True)
        teacher.load_state_dict(st["teacher"])
        note = f"EMA teacher from {state} (step {st.get('step')})"
    return model, teacher.eval(), note


def _method_heads(probe_dir: Path, record: Mapping, method: str, budget: float, view: CacheView,
                  model: nn.Module, visibility: str = "full", draw: int | None = 0
                  ) -> tuple[list[nn.Module], list[int]]:
    """The trained heads of ``method`` at (visibility, draw, budget) in (draw, seed) order, and their draws.

    ``draw=None`` takes the heads of every budget draw (head seeds nested in draws).
    """
    runs = [r for r in record["runs"] if r["method"] == method and abs(r["budget"] - budget) < 1e-9
            and r.get("visibility", "full") == visibility and (draw is None or r.get("draw", 0) == draw)]
    if not runs:
        raise EvaluateError(f"probe run has no heads for method {method!r} at budget {budget:g}, visibility"
                            f" {visibility!r}, draw {'any' if draw is None else draw} (budgets probed: "
                            f"{sorted({r['budget'] for r in record['runs']})}, visibilities: "
                            f"{sorted({r.get('visibility', 'full') for r in record['runs']})})")
    runs = sorted(runs, key=lambda r: (r.get("draw", 0), r["seed"]))
    return ([load_head(probe_dir, r, model.num_patches, model.num_regions, view.num_taxels) for r in runs],
            [int(r.get("draw", 0)) for r in runs])


def _prediction_labels(view: CacheView, z: Mapping[str, np.ndarray], hidden: HiddenLoadTargets | None = None,
                       visibility: str = "full") -> tuple[dict, dict, np.ndarray]:
    """(predictions, target-hand labels, window index) of one saved prediction file.

    With ``hidden`` (a probe run that fitted ``hidden_load``) and a masked ``visibility`` the labels
    also carry ``hidden_load`` (n, 2).
    """
    preds = {k: z[k] for k in z if k not in ("index", "target")}
    index = z["index"]
    labels = view.target_labels(index, z.get("target"))
    if hidden is not None and "hidden_load" in preds:
        hl = hidden.labels(index, z.get("target"), visibility)
        if hl is not None:
            labels["hidden_load"] = hl
    return preds, labels, index


def _rows(d: Mapping[str, np.ndarray], rows: np.ndarray) -> dict[str, np.ndarray]:
    return {k: v[rows] for k, v in d.items()}


def label_efficiency(probe_dir: Path, record: Mapping, view: CacheView,
                     layout: HandLayout | None = None) -> dict[str, Any]:
    """Scores of every probe run's saved predictions, with 95 % CIs over draws x head seeds.

    Returns:
        ``{"label_efficiency": method -> split -> budget -> metrics (full visibility),
        "by_visibility": method -> split -> visibility -> budget -> metrics,
        "by_task": method -> split -> visibility -> budget -> group -> metrics (group = a task name,
        ``coupled`` or ``uncoupled``), "run_values": method -> split -> visibility -> budget -> list of
        {"draw", "seed", group -> {metric: value}} (for paired comparisons), "confusion", "fit"}``;
        each metrics entry is ``{"mean", "std", "min", "max", "n", "ci_low", "ci_high", "ci_method"}``.
    """
    largest = max(record["settings"]["budgets"])
    task_of = np.asarray(view.task_names, dtype=object)[view.task_code]
    hidden = HiddenLoadTargets(view, layout or HandLayout.default(), record)
    groups: dict[tuple, list[tuple[int, dict]]] = {}
    run_values: dict = {}
    conf: dict = {}
    fit: dict = {}
    for run in record["runs"]:
        vis, b = run.get("visibility", "full"), run["budget"]
        f = fit.setdefault(run["method"], {}).setdefault(vis, {}).setdefault(f"{b:g}", [])
        f.append({k: run.get(k) for k in ("draw", "seed", "steps", "best_step", "stopped", "lr", "train_windows")})
        for split, rel in run["predictions"].items():
            with np.load(probe_dir / rel) as z:
                preds, labels, index = _prediction_labels(view, dict(z), hidden, vis)
            per_run = _score_groups(view, task_of[index], run, split, preds, labels, groups)
            run_values.setdefault(run["method"], {}).setdefault(split, {}).setdefault(vis, {}).setdefault(
                f"{b:g}", []).append(per_run)
            if abs(b - largest) < 1e-9 and vis == "full":
                c = confusions(preds, labels)
                slot = conf.setdefault(run["method"], {}).setdefault(split, {})
                for k, v in c.items():
                    slot[k] = (np.asarray(slot[k]) + np.asarray(v)).tolist() if k in slot else v
    fit_summary = {m: {v: {b: _fit_summary(rs) for b, rs in per_b.items()} for v, per_b in per_v.items()}
                   for m, per_v in fit.items()}
    return {**_aggregate_groups(groups), "run_values": run_values, "confusion": conf, "fit": fit_summary}


def _score_groups(view: CacheView, tasks_here: np.ndarray, run: Mapping, split: str, preds: dict, labels: dict,
                  groups: dict[tuple, list[tuple[int, dict]]]) -> dict[str, Any]:
    """Score one prediction file overall and per task group (appended to ``groups``); returns its run values.

    ``tasks_here``: the task name of each scored sample's window.
    """
    horizons = view.horizons_ms
    vis, draw, b = run.get("visibility", "full"), int(run.get("draw", 0)), run["budget"]
    rec = score(preds, labels, horizons)
    groups.setdefault((run["method"], split, vis, b, "all"), []).append((draw, rec))
    per_run: dict[str, Any] = {"draw": draw, "seed": run["seed"],
                               "all": {k: rec[k] for k in RUN_METRICS if k in rec}}
    coupled = view.task_coupled
    subsets = {t: tasks_here == t for t in np.unique(tasks_here)}
    subsets["coupled"] = np.array([coupled.get(t, False) for t in tasks_here], dtype=bool)
    subsets["uncoupled"] = ~subsets["coupled"]
    for g, rows in subsets.items():
        if not rows.any():
            continue
        r = score(_rows(preds, rows), _rows(labels, rows), horizons)
        r = {k: r[k] for k in RUN_METRICS if k in r}
        groups.setdefault((run["method"], split, vis, b, str(g)), []).append((draw, r))
        per_run[str(g)] = r
    return per_run


def _aggregate_groups(groups: Mapping[tuple, list[tuple[int, dict]]]) -> dict[str, dict]:
    """``{"label_efficiency", "by_visibility", "by_task"}``: the CI of every (method, split, vis, budget, group)."""
    full: dict = {}
    by_vis: dict = {}
    by_task: dict = {}
    for (method, split, vis, b, g), recs in groups.items():
        agg = aggregate_ci([r for _, r in recs], [d for d, _ in recs])
        if g == "all":
            by_vis.setdefault(method, {}).setdefault(split, {}).setdefault(vis, {})[f"{b:g}"] = agg
            if vis == "full":
                full.setdefault(method, {}).setdefault(split, {})[f"{b:g}"] = agg
        else:
            by_task.setdefault(method, {}).setdefault(split, {}).setdefault(vis, {}).setdefault(
                f"{b:g}", {})[g] = agg
    return {"label_efficiency": full, "by_visibility": by_vis, "by_task": by_task}


def calibration_stage(probe_dir: Path, record: Mapping, view: CacheView, methods: Sequence[str], budget: float,
                      split: str) -> dict[str, Any]:
    """Calibration of probed heads from saved predictions: fit on validation sessions, score on ``split``.

    For every run of a method at full visibility and ``budget``, one temperature per classification
    task is fitted on that run's validation-session predictions (``probe`` saves them as
    ``*_val.npz``; pooled over hands and horizons) and applied to its ``split`` predictions.

    Returns:
        method -> task -> {"temperature", "ece_before", "ece_after", "nll_before", "nll_after",
        "ece_change": ``mean_ci`` over the runs clustered by draw, "runs": count}.
    """
    from biview_touch_ros.model.heads import CALIBRATED_TASKS, TASK_KINDS
    from biview_touch_ros.train.calibration import (
        expected_calibration_error,
        fit_temperature,
        logits_from_probabilities,
        nll,
        rescale_probabilities,
    )

    keys = ("temperature", "ece_before", "ece_after", "nll_before", "nll_after", "ece_change")
    out: dict[str, Any] = {}
    for method in methods:
        runs = [r for r in record["runs"] if r["method"] == method and r.get("visibility", "full") == "full"
                and abs(r["budget"] - budget) < 1e-9 and r.get("val_predictions") and split in r["predictions"]]
        vals: dict[str, dict[str, list[float]]] = {}
        draws: dict[str, list[int]] = {}
        for r in runs:
            with np.load(probe_dir / r["val_predictions"]) as z:
                pv, yv, _ = _prediction_labels(view, dict(z))
            with np.load(probe_dir / r["predictions"][split]) as z:
                pt, yt, _ = _prediction_labels(view, dict(z))
            for task in (t for t in CALIBRATED_TASKS if t in pv and t in pt and (yt[t] >= 0).any()):
                kind = TASK_KINDS[task]
                T = fit_temperature(logits_from_probabilities(pv[task], kind), yv[task], kind, task=task)
                after = rescale_probabilities(pt[task], kind, T)
                row = {"temperature": T,
                       "ece_before": expected_calibration_error(pt[task], yt[task], kind, task=task),
                       "ece_after": expected_calibration_error(after, yt[task], kind, task=task),
                       "nll_before": nll(pt[task], yt[task], kind, task=task),
                       "nll_after": nll(after, yt[task], kind, task=task)}
                row["ece_change"] = row["ece_after"] - row["ece_before"]
                slot = vals.setdefault(task, {k: [] for k in keys})
                for k in keys:
                    slot[k].append(row[k])
                draws.setdefault(task, []).append(int(r.get("draw", 0)))
        out[method] = {t: {k: mean_ci(v[k], draws[t]) for k in keys} | {"runs": len(draws[t])}
                       for t, v in vals.items()}
    return out


def _fit_summary(runs: Sequence[Mapping]) -> dict[str, Any]:
    steps = [int(r["steps"]) for r in runs if r.get("steps") is not None]
    best = [int(r["best_step"]) for r in runs if r.get("best_step") is not None]
    return {"runs": len(runs), "steps_mean": float(np.mean(steps)) if steps else None,
            "steps_max": max(steps) if steps else None, "best_step_mean": float(np.mean(best)) if best else None,
            "stopped": {k: sum(1 for r in runs if r.get("stopped") == k) for k in
                        sorted({str(r.get("stopped")) for r in runs})},
            "lr": sorted({r["lr"] for r in runs if r.get("lr") is not None}),
            "train_windows": sorted({int(r["train_windows"]) for r in runs if r.get("train_windows") is not None})}


def run_conditions(model: nn.Module, heads, view: CacheView, layout: HandLayout,
                   index: np.ndarray, pool: np.ndarray, names: Sequence[str], visibilities: Sequence[str],
                   iv: Any, batch_size: int, dtype: torch.dtype) -> dict:
    """{intervention: {visibility: {"metrics", "values", "donor_found", "shift_frames", "same_task", "heads"}}}.

    ``heads``: a list of heads used at every visibility, or a callable visibility -> (heads, note,
    draws) (the heads trained under that visibility, every budget draw x head seed). ``metrics`` is
    aggregated over the heads with a 95 % CI clustered by draw; ``values`` keeps each head's
    :data:`RUN_METRICS` (and ``draws`` their draw) for paired comparisons. ``iv``: the
    ``interventions`` section of :class:`EvaluateSettings` (its ``seed``, ``same_task``, ``shift_frames``).
    """
    horizons = view.horizons_ms
    out: dict = {}
    for vis in visibilities:
        hs, note, draws = heads(vis) if callable(heads) else (heads, "fixed heads", [0] * len(heads))
        mask = visibility_mask(vis, layout, index.size, model.num_patches, iv.seed + 17)
        labels = view.labels(index)
        if mask is not None and any("hidden_load" in getattr(h, "task_names", ()) for h in hs):
            # hidden_load of hand h under this condition's mask (the same mask for either target hand)
            m_np = mask.numpy()
            labels["hidden_load"] = np.stack([hidden_load_labels(
                view, SampleSet(vis, index, np.full(index.size, h, np.int8), m_np), layout,
                view.window // model.num_patches)[:, h] for h in (0, 1)], axis=1)
        for name in names:
            per_head: list[dict[int, dict]] = [{} for _ in hs]
            found, shift, same = [], [], []
            for hand in (0, 1):
                plan = plan_intervention(view, index, hand, name, pool, iv.seed, model.num_regions,
                                         same_task=iv.same_task, shift_frames=iv.shift_frames)
                outs = intervened_outputs(model, hs, view, plan, mask, batch_size, dtype)
                for slot, o in zip(per_head, outs, strict=True):
                    slot[hand] = o
                found.append(plan.donor_found.mean())
                shift.append(plan.shift_frames.mean())
                same.append(plan.same_task.mean())
            recs = [score_target_hands(ph, labels, horizons) for ph in per_head]
            out.setdefault(name, {})[vis] = {"metrics": aggregate_ci(recs, draws), "donor_found": float(np.mean(found)),
                                             "values": {k: [r.get(k, float("nan")) for r in recs] for k in RUN_METRICS},
                                             "draws": list(draws),
                                             "shift_frames": float(np.mean(shift)), "same_task": float(np.mean(same)),
                                             "windows": int(index.size), "heads": note}
    return out


def _subset(view: CacheView, split: str, cap: int) -> tuple[np.ndarray, np.ndarray]:
    pool = view.split_indices(split)
    return eval_index(view, split, cap), pool


def pretraining_summaries(backbones: Mapping[str, str]) -> dict[str, dict[str, Any]]:
    """What each pretrained backbone's run did, from its run directory (``run.json``, ``metrics.jsonl``).

    Per backbone: epochs seen, steps, the teacher's remaining init weight, windows/s, and the last
    logged sync / layout gaps, target spread and online probe (with its random-init control).
    Backbones without a run directory (controls, foreign checkpoints) are left out.
    """
    out: dict[str, dict[str, Any]] = {}
    for name, path in backbones.items():
        run_dir = Path(path).parent
        if not (run_dir / "run.json").is_file():
            continue
        run = json.loads((run_dir / "run.json").read_text())
        recs = read_jsonl(run_dir / "metrics.jsonl") if (run_dir / "metrics.jsonl").is_file() else []
        steps = [r for r in recs if "loss" in r]
        tail = steps[-max(1, len(steps) // 10):] if steps else []

        def avg(key: str, rows=tail) -> float | None:
            vals = [r[key] for r in rows if r.get(key) is not None]
            return float(np.mean(vals)) if vals else None

        seg = run.get("last_segment", {})
        out[name] = {"variant": run.get("variant"), "epochs_seen": run.get("epochs_seen"),
                     "steps": seg.get("end_step"), "total_steps": (run.get("schedule") or {}).get("total_steps"),
                     "teacher_init_fraction": run.get("teacher_init_fraction"),
                     "windows_per_s": seg.get("windows_per_s"), "dtype": seg.get("dtype"),
                     "stop_reason": seg.get("stop_reason"),
                     "last_10pct": {k: avg(k) for k in ("loss", "comp", "gap_sync", "gap_layout", "zt_std_ratio",
                                                        "zhat_std_ratio")},
                     "first_10pct": {k: avg(k, steps[:max(1, len(steps) // 10)]) for k in
                                     ("loss", "comp", "gap_sync", "gap_layout", "zt_std_ratio")} if steps else {},
                     "online_probe": run.get("online_probe", [])}
    return out


class _Evaluation:
    """State shared by the stages of one :func:`run_evaluate` call: the probe record, cache, results, backbones."""

    def __init__(self, probe_dir: Path, record: Mapping, view: CacheView, layout: HandLayout,
                 settings: EvaluateSettings, log) -> None:
        self.probe_dir, self.record, self.view, self.layout, self.settings, self.log = (
            probe_dir, record, view, layout, settings, log)
        self.methods = record["methods"]
        self.by_name = {name.split("/")[0]: m["backbone"] for name, m in self.methods.items()
                        if m["kind"] == "frozen"}
        self.results: dict[str, Any] = {
            "settings": settings.to_dict(), "probe_dir": str(probe_dir), "cache": view.identity(),
            "methods": self.methods, "budgets": record["settings"]["budgets"],
            "head_seeds": record["settings"]["head_seeds"], "eval_splits": record["eval_splits"],
            "horizons_ms": list(view.horizons_ms), "region_names": list(layout.region_names),
            "timing_s": {}, "notes": []}
        self.loaded: dict[str, tuple] = {}
        self.probed_vis = set(record["settings"].get("visibilities", ["full"]))
        self.probed_tasks = set(record["settings"].get("tasks", ()))

    def note(self, text: str) -> None:
        self.results["notes"].append(text)

    def backbone(self, name: str) -> tuple:
        """(model, teacher, note) of backbone ``name``, loaded once (its teacher noted on first use)."""
        if name not in self.loaded:
            self.loaded[name] = load_backbone(self.by_name[name], self.layout)
            self.note(f"{name}: teacher = {self.loaded[name][2]}")
        return self.loaded[name]

    def readout_name(self, name: str) -> str:
        cands = [m for m in self.methods if m.split("/")[0] == name]
        return f"{name}/bilateral" if f"{name}/bilateral" in cands else cands[0]

    def usable(self, stage: str, vis: Sequence[str]) -> list[str]:
        """The visibilities of ``vis`` that have heads (their own, or full-visibility stand-ins); notes the rest."""
        ok = [v for v in vis if v in self.probed_vis or "full" in self.probed_vis]
        if len(ok) < len(vis):
            self.note(f"{stage}: visibilities {[v for v in vis if v not in ok]} skipped: the probe run"
                      f" has no heads there (probed: {sorted(self.probed_vis)}) and no full-visibility heads")
        return ok

    def has_tasks(self, stage: str, needed: Sequence[str]) -> bool:
        if self.probed_tasks & set(needed):
            return True
        self.note(f"{stage}: skipped, the probe run fitted none of {list(needed)} (tasks:"
                  f" {sorted(self.probed_tasks)})")
        return False

    def heads_at(self, method: str, model: nn.Module):
        """visibility -> (heads trained under it, note, draws): every draw x seed of the interventions budget.

        Full-visibility heads stand in where a visibility was not probed (said in the note).
        """
        budget = self.settings.interventions.budget

        def get(vis: str):
            v = vis if vis in self.probed_vis else "full"
            hs, draws = _method_heads(self.probe_dir, self.record, method, budget, self.view, model, visibility=v,
                                      draw=None)
            note = (f"heads trained at {v} visibility ({len(hs)} = draws x seeds, budget {budget:g})")
            return hs, note, draws
        return get

    def conditions(self, method: str, model: nn.Module, index: np.ndarray, pool: np.ndarray,
                   names: Sequence[str], vis: Sequence[str]) -> dict:
        """:func:`run_conditions` of ``method``'s heads with the settings' forward options."""
        s = self.settings
        return run_conditions(model, self.heads_at(method, model), self.view, self.layout, index, pool, names, vis,
                              s.interventions, s.batch_size, s.dtype)


def _stage_label_efficiency(ev: _Evaluation, t0: float) -> None:
    res = ev.results
    le = label_efficiency(ev.probe_dir, ev.record, ev.view, ev.layout)
    res["label_efficiency"], res["confusion"] = le.pop("label_efficiency"), le.pop("confusion")
    res["label_efficiency_by_visibility"] = le["by_visibility"]
    res["label_efficiency_by_task"] = le["by_task"]
    res["run_values"] = le["run_values"]
    res["probe_fit"] = le["fit"]
    res["task_coupled"] = ev.view.task_coupled
    res["timing_s"]["label_efficiency"] = round(time.perf_counter() - t0, 1)
    ev.log(f"evaluate: label efficiency of {len(res['label_efficiency_by_visibility'])} methods"
           f" ({len(res['label_efficiency'])} at full visibility)")


def _intervention_plan(ev: _Evaluation) -> dict[str, tuple[list[str], list[str]]]:
    """backbone -> (interventions, visibilities): the grid, plus the ablation partners' shift / permutation."""
    iv, by_name = ev.settings.interventions, ev.by_name
    plan: dict[str, tuple[list[str], list[str]]] = {m: (list(iv.names), list(iv.visibilities))
                                                   for m in iv.methods if m in by_name}
    for pair, extra in ((ev.settings.sync_ablation, "temporal_shift"),
                        (ev.settings.layout_ablation, "region_permutation")):
        for m in (pair.with_, pair.without):
            if m in by_name and m not in plan:
                plan[m] = (["paired", extra], ["full"])
            elif m in by_name and extra not in plan[m][0]:
                plan[m][0].append(extra)
    return plan


def _stage_interventions(ev: _Evaluation) -> None:
    t = time.perf_counter()
    iv = ev.settings.interventions
    index, pool = _subset(ev.view, iv.split, iv.max_windows)
    plan = _intervention_plan(ev)
    ev.results["interventions"] = {}
    if not ev.has_tasks("interventions", ("phase", "contact", "wrist", "transition", "force", "hidden_load")):
        plan = {}
    for m, (names, vis) in plan.items():
        vis = ev.usable(f"interventions on {m}", vis)
        if not vis:
            continue
        model, _, _ = ev.backbone(m)
        ev.results["interventions"][m] = {iv.split: ev.conditions(ev.readout_name(m), model, index, pool, names,
                                                                  vis)}
        ev.log(f"evaluate: interventions on {m}: {len(names)} x {len(vis)} conditions, {index.size} windows")
    ev.results["timing_s"]["interventions"] = round(time.perf_counter() - t, 1)


def _stage_transitions(ev: _Evaluation) -> None:
    main = ev.settings.main_method
    if main not in ev.by_name:
        return
    t = time.perf_counter()
    tr = ev.settings.transitions
    index, pool = _subset(ev.view, tr.split, ev.settings.interventions.max_windows)
    if not ev.has_tasks("transitions", ("transition",)) or not ev.usable("transitions", ["full"]):
        pass
    elif index.size:
        model, _, _ = ev.backbone(main)
        ev.results["transitions"] = {main: {tr.split: ev.conditions(ev.readout_name(main), model, index, pool,
                                                                    list(tr.names), ["full"])}}
    else:
        ev.note(f"transitions: split {tr.split!r} has no windows")
    ev.results["timing_s"]["transitions"] = round(time.perf_counter() - t, 1)


def _stage_force(ev: _Evaluation) -> None:
    t = time.perf_counter()
    fo = ev.settings.force
    index, pool = _subset(ev.view, fo.split, ev.settings.interventions.max_windows)
    ev.results["force"] = {}
    fvis = ev.usable("force", ["full", *fo.visibilities]) if ev.has_tasks("force", ("force",)) else []
    for m in ev.methods if fvis else ():
        if ev.methods[m]["kind"] != "frozen":
            continue
        model, _, _ = ev.backbone(m.split("/")[0])
        ev.results["force"][m] = {fo.split: ev.conditions(m, model, index, pool, ["paired"], fvis)}
    ev.results["timing_s"]["force"] = round(time.perf_counter() - t, 1)


def _dependence_maps(ev: _Evaluation, model: nn.Module, teacher: EMATeacher, groups: Mapping) -> list[dict]:
    """Dependence maps of one backbone over the coupling groups of the wanted tasks."""
    de = ev.settings.dependence
    wanted = set(de.tasks)
    maps = []
    for key, g in sorted(groups.items()):
        if wanted and g["task"] not in wanted:
            continue
        idx = ev.view.cache.session_indices(g["sessions"])
        cap = de.windows_per_group
        if idx.size > cap:
            idx = idx[np.linspace(0, idx.size - 1, cap).round().astype(np.int64)]
        maps += [d.to_dict() | {"task": g["task"], "active": g["active"], "coupled": g["coupled"]}
                 for d in dependence_map(model, teacher, ev.view, ev.layout, key, idx, g, de.controls,
                                         de.repeats, de.seed, de.batch_size)]
    return maps


def _stage_dependence(ev: _Evaluation) -> None:
    t = time.perf_counter()
    groups = ev.view.coupling_groups()
    ev.results["dependence"] = {}
    for m in ev.settings.dependence.methods:
        if m not in ev.by_name:
            continue
        model, teacher, _ = ev.backbone(m)
        if model.cfg.decoder == "within":
            ev.note(f"dependence: {m} has no cross-hand decoder; skipped")
            continue
        maps = _dependence_maps(ev, model, teacher, groups)
        ev.results["dependence"][m] = maps
        ev.log(f"evaluate: dependence maps of {m}: {len(maps)} (group, direction) maps")
    if not groups:
        ev.note("dependence: the cache's sessions carry no ground-truth coupling metadata")
    ev.results["timing_s"]["dependence"] = round(time.perf_counter() - t, 1)


def _stage_calibration(ev: _Evaluation) -> None:
    t = time.perf_counter()
    ca, methods = ev.settings.calibration, ev.methods
    wanted = [m for m in methods if methods[m]["kind"] == "frozen" and (not ca.methods
              or m.split("/")[0] in ca.methods)]
    ev.results["calibration"] = calibration_stage(ev.probe_dir, ev.record, ev.view, wanted, ca.budget, ca.split)
    if "full" not in ev.probed_vis:
        ev.note("calibration: no full-visibility heads in the probe run (calibration is fitted on"
                " those); nothing to calibrate")
    ev.results["timing_s"]["calibration"] = round(time.perf_counter() - t, 1)
    ev.log(f"evaluate: calibration of {len(wanted)} methods (fitted on validation sessions, scored on {ca.split})")


def _write_outputs(results: dict, settings: EvaluateSettings, out_dir: Path, report_dir: str | Path | None) -> None:
    """Claims, ``evaluation.json``, ``claims.json`` and (with ``report_dir``) the markdown report."""
    results["provenance"] = provenance()
    results["claims"] = build_claims(results, settings)
    write_json(out_dir / EVAL_FILE, results)
    write_json(out_dir / CLAIMS_FILE, {"claims": results["claims"], "evaluation": str(out_dir / EVAL_FILE),
                                       "rules": "holds is computed from the 95 % CI (train/claims.py), never typed"})
    if report_dir is not None:
        from biview_touch_ros.train.report import write_report  # matplotlib: only when a report is asked for

        write_report(json.loads((out_dir / EVAL_FILE).read_text()), report_dir)


def run_evaluate(probe_dir: str | Path, out_dir: str | Path | None, settings: EvaluateSettings,
                 cache: str | Path | None = None, skip: Sequence[str] = (), report_dir: str | Path | None = None,
                 log=print, layout: HandLayout | None = None) -> dict:
    """All stages; returns (and writes) the evaluation record (``layout``: the cache's; default the shipped one)."""
    probe_dir = Path(probe_dir)
    rec_path = probe_dir / PROBE_FILE
    if not rec_path.is_file():
        raise EvaluateError(f"{probe_dir} is not a probe run: no {PROBE_FILE} (run `biview-touch probe` first)")
    record = json.loads(rec_path.read_text())
    out_dir = Path(out_dir) if out_dir else probe_dir / "eval"
    layout = layout or HandLayout.default()
    view = open_cache(cache or record["cache"]["path"], layout)
    ev = _Evaluation(probe_dir, record, view, layout, settings, log)
    ev.results["pretraining"] = pretraining_summaries(ev.by_name)
    t0 = time.perf_counter()
    if "label_efficiency" not in skip:
        _stage_label_efficiency(ev, t0)
    for stage, step in (("interventions", _stage_interventions), ("transitions", _stage_transitions),
                        ("force", _stage_force), ("dependence", _stage_dependence),
                        ("calibration", _stage_calibration)):
        if stage not in skip:
            step(ev)
    _write_outputs(ev.results, settings, out_dir, report_dir)
    return ev.results
