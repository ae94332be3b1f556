"""``biview-touch evaluate``: score a probe run, intervene on the source context, map dependence.

Input: a probe directory (``biview-touch probe`` output; it names the cache, the backbones, the
trained heads and their predictions). Stages (each can be skipped with ``--skip``):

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

Writes ``OUT/evaluation.json``; ``--report DIR`` also renders the markdown report with plots.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.schema import ConfigError, Field, Record, Settings
from biview_touch_ros.core.vocab import COMPUTE_DTYPES
from biview_touch_ros.model.losses import ObjectiveConfig
from biview_touch_ros.model.teacher import EMATeacher
from biview_touch_ros.serving.checkpoint import CheckpointError, build_model, load_checkpoint
from biview_touch_ros.train.cachedata import CacheView, open_cache
from biview_touch_ros.train.dependence import dependence_map
from biview_touch_ros.train.interventions import (
    INTERVENTIONS,
    VISIBILITIES,
    intervened_outputs,
    plan_intervention,
    visibility_mask,
)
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

EVAL_FILE = "evaluation.json"
STAGES = ("label_efficiency", "interventions", "transitions", "force", "dependence", "calibration")
CLAIMS_FILE = "claims.json"

class EvaluateError(RuntimeError):
    """Evaluation cannot run (missing probe run, bad settings, ...)."""


# ---------------------------------------------------------------------------------------- settings
#: metrics kept per run for the per-task tables and the paired claims
RUN_METRICS = ("phase.bacc", "contact.bacc", "wrist.bacc", "force.mae", "hidden_load.r2", "hidden_load.mae")


def _names(doc: str, choices: Sequence[str] | None = None) -> Field:
    """A list of names (any names, or entries of ``choices``); may be empty."""
    return Field("list", item=Field("str") if choices is None else Field("choice", choices=tuple(choices)), doc=doc)


def _budget(doc: str) -> Field:
    return Field("float", lo=0.0, lo_open=True, hi=1.0, doc=doc)


@dataclass(frozen=True, init=False)
class AblationPair(Record):
    """``{with: NAME, without: NAME}``: the backbone names of one ablation pair.

    ``with`` is a Python keyword, so the attribute is :attr:`with_` (the file key stays ``with``).
    """

    TABLE: ClassVar[dict[str, Field]] = {
        "with": Field("str", doc="backbone name trained with the loss term"),
        "without": Field("str", doc="backbone name trained without it"),
    }

    with_: str
    without: str

    def __init__(self, **keys: str) -> None:
        object.__setattr__(self, "with_", keys["with"])
        object.__setattr__(self, "without", keys["without"])

    def to_dict(self) -> dict[str, Any]:
        """``{"with": ..., "without": ...}`` (the file's keys)."""
        return {"with": self.with_, "without": self.without}


INTERVENTIONS_TABLE: dict[str, Field] = {
    "methods": _names("backbones that get the full grid (absent ones are skipped); the ablation partners always"
                      " get paired + temporal_shift / region_permutation at full visibility"),
    "split": Field("str", doc="eval split the interventions run on"),
    "budget": _budget("label budget of the fixed heads (every draw x head seed, per visibility)"),
    "max_windows": Field("int", lo=0, doc="evenly spaced subset of the split (0 = all)"),
    "visibilities": _names("target visibilities of the grid", VISIBILITIES),
    "names": _names("interventions of the grid (train/interventions.py)", INTERVENTIONS),
    "same_task": Field("bool", doc="cross-session donors come from the same task (falls back to any task)"),
    "shift_frames": Field("int", lo=0, doc="whole-source temporal shift (frames)"),
    "seed": Field("int", lo=0, doc="seed of the donors, permutations and visibility masks"),
}
TRANSITIONS_TABLE: dict[str, Field] = {
    "split": Field("str", doc="split of the future-transition stage (the held-out task)"),
    "names": _names("source-context conditions", INTERVENTIONS),
}
FORCE_TABLE: dict[str, Field] = {
    "split": Field("str", doc="split of the force stage"),
    "visibilities": _names("target masks besides full visibility", VISIBILITIES),
}
DEPENDENCE_TABLE: dict[str, Field] = {
    "methods": _names("backbones that get dependence maps"),
    "tasks": _names("tasks mapped ([] = every task)"),
    "windows_per_group": Field("int", lo=2, doc="windows per (task, active hand) group, evenly spaced"),
    "controls": Field("int", lo=0, doc="random-initialisation control models"),
    "repeats": Field("int", lo=0, doc="split-half repeats"),
    "batch_size": Field("int", lo=1, doc="windows per forward"),
    "seed": Field("int", lo=0, doc="seed of the controls and the split halves"),
}
CALIBRATION_TABLE: dict[str, Field] = {
    "split": Field("str", doc="split the calibrated heads are scored on (fitted on validation sessions)"),
    "budget": _budget("label budget of the calibrated heads"),
    "methods": _names("backbone names ([] = every frozen method)"),
}
CLAIMS_TABLE: dict[str, Field] = {
    "split": Field("str", doc="eval split of the claims"),
    "visibility": Field("choice", choices=VISIBILITIES, doc="target visibility of the label-efficiency claims"),
    "budget": _budget("label budget of the label-efficiency claims"),
    "random_init": Field("str", doc="method name of the random-init control row written by probe"),
    "coupling_metric": Field("choice", choices=RUN_METRICS, doc="metric of the coupled / uncoupled claims"),
    "no_gain_margin": Field("float", lo=0.0, doc="pp: 'no gain on uncoupled tasks' holds when the CI's upper end"
                                                 " is below this"),
    "calibration_tasks": _names("tasks of the calibration claims", ("phase", "contact", "transition", "wrist")),
    "hidden_load_metric": Field("choice", choices=("hidden_load.r2",), optional=True, default="hidden_load.r2",
                                doc="metric of the hidden-load claims (R², difference in R² units)"),
    "hidden_load_visibilities": Field("list", item=Field("choice", choices=VISIBILITIES[1:]), optional=True,
                                      default=("region",),
                                      doc="masked target visibilities the hidden-load claims are made at (one"
                                          " claim entry per visibility; hand = only the other hand shows the load)"),
    "hidden_load_no_gain_margin": Field("float", lo=0.0, optional=True, default=0.02,
                                        doc="R²: 'no hidden-load gain on uncoupled tasks' holds when the CI's upper"
                                            " end is below this"),
    "hidden_load_source_interventions": Field(
        "list", item=Field("choice", choices=INTERVENTIONS[1:]), optional=True,
        default=("temporal_shift", "cross_session_matched_phase"),
        doc="interventions of the hidden_load_needs_synchronized_source claim (one entry per intervention and"
            " hidden-load visibility): R² with the synchronized source minus R² with this source"),
}


@dataclass(frozen=True)
class EvaluateSettings(Settings):
    """``config/evaluate.yaml`` (see the file, and each field's ``doc``, for the meaning of every key).

    Sections are frozen records: ``settings.interventions.seed``, ``settings.sync_ablation.with_``.
    """

    TABLE: ClassVar[dict[str, Field]] = {
        "main_method": Field("str", doc="backbone name (from `probe --backbone NAME=...`) the report headlines"),
        "reference_methods": _names("frozen SSL baselines for the relative-gain claim"),
        "sync_ablation": Field("map", record=AblationPair, doc="backbone names of the L_sync ablation pair"),
        "layout_ablation": Field("map", record=AblationPair, doc="backbone names of the L_layout ablation pair"),
        "compute_dtype": Field("choice", choices=COMPUTE_DTYPES, doc="dtype of the intervention forwards"),
        "batch_size": Field("int", lo=1, doc="windows per forward"),
        "interventions": Field("map", spec=INTERVENTIONS_TABLE, doc="source-context interventions x visibility"),
        "transitions": Field("map", spec=TRANSITIONS_TABLE, doc="future contact transitions on the held-out task"),
        "force": Field("map", spec=FORCE_TABLE, doc="force regression under target masking"),
        "dependence": Field("map", spec=DEPENDENCE_TABLE, doc="per-region dependence maps vs ground-truth coupling"),
        "calibration": Field("map", spec=CALIBRATION_TABLE, doc="temperature per head, fitted on validation"),
        "claims": Field("map", spec=CLAIMS_TABLE, doc="claims.json (train/claims.py): holds is computed from the CI"),
    }
    WHAT: ClassVar[str] = "evaluate settings"

    main_method: str
    reference_methods: tuple[str, ...]
    sync_ablation: AblationPair
    layout_ablation: AblationPair
    compute_dtype: str
    batch_size: int
    interventions: Any
    transitions: Any
    force: Any
    dependence: Any
    calibration: Any
    claims: Any

    @classmethod
    def default_name(cls) -> str:
        """``config/evaluate.yaml``."""
        return "evaluate"

    @classmethod
    def from_dict(cls, doc: Any, source: str = "evaluate settings") -> EvaluateSettings:
        """Validate every key and sub-key against :attr:`TABLE`; raises :class:`ConfigError` naming ``source``."""
        return super().from_dict(doc, source)

    @property
    def dtype(self) -> torch.dtype:
        """Compute dtype of the intervention forwards."""
        return torch.bfloat16 if self.compute_dtype == "bfloat16" else torch.float32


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
    horizons = view.horizons_ms
    largest = max(record["settings"]["budgets"])
    task_of = np.asarray(view.task_names, dtype=object)[view.task_code]
    coupled = view.task_coupled
    hidden = HiddenLoadTargets(view, layout or HandLayout.default(), record)
    groups: dict[tuple, list[tuple[int, dict]]] = {}
    run_values: dict = {}
    conf: dict = {}
    fit: dict = {}
    for run in record["runs"]:
        vis, draw, b = run.get("visibility", "full"), int(run.get("draw", 0)), run["budget"]
        f = fit.setdefault(run["method"], {}).setdefault(vis, {}).setdefault(f"{b:g}", [])
        f.append({k: run.get(k) for k in ("draw", "seed", "steps", "best_step", "stopped", "lr", "train_windows")})
        for split, rel in run["predictions"].items():
            with np.load(probe_dir / rel) as z:
                preds, labels, index = _prediction_labels(view, dict(z), hidden, vis)
            rec = score(preds, labels, horizons)
            groups.setdefault((run["method"], split, vis, b, "all"), []).append((draw, rec))
            per_run: dict[str, Any] = {"draw": draw, "seed": run["seed"],
                                       "all": {k: rec[k] for k in RUN_METRICS if k in rec}}
            tasks_here = task_of[index]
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
            run_values.setdefault(run["method"], {}).setdefault(split, {}).setdefault(vis, {}).setdefault(
                f"{b:g}", []).append(per_run)
            if abs(b - largest) < 1e-9 and vis == "full":
                c = confusions(preds, labels)
                slot = conf.setdefault(run["method"], {}).setdefault(split, {})
                for k, v in c.items():
                    slot[k] = (np.asarray(slot[k]) + np.asarray(v)).tolist() if k in slot else v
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
    fit_summary = {m: {v: {b: _fit_summary(rs) for b, rs in per_b.items()} for v, per_b in per_v.items()}
                   for m, per_v in fit.items()}
    return {"label_efficiency": full, "by_visibility": by_vis, "by_task": by_task, "run_values": run_values,
            "confusion": conf, "fit": fit_summary}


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
    methods = record["methods"]
    by_name = {name.split("/")[0]: m["backbone"] for name, m in methods.items() if m["kind"] == "frozen"}
    results: dict[str, Any] = {"settings": settings.to_dict(), "probe_dir": str(probe_dir), "cache": view.identity(),
                               "methods": methods, "budgets": record["settings"]["budgets"],
                               "head_seeds": record["settings"]["head_seeds"], "eval_splits": record["eval_splits"],
                               "horizons_ms": list(view.horizons_ms), "region_names": list(layout.region_names),
                               "timing_s": {}, "notes": []}
    results["pretraining"] = pretraining_summaries(by_name)
    t0 = time.perf_counter()
    if "label_efficiency" not in skip:
        le = label_efficiency(probe_dir, record, view, layout)
        results["label_efficiency"], results["confusion"] = le.pop("label_efficiency"), le.pop("confusion")
        results["label_efficiency_by_visibility"] = le["by_visibility"]
        results["label_efficiency_by_task"] = le["by_task"]
        results["run_values"] = le["run_values"]
        results["probe_fit"] = le["fit"]
        results["task_coupled"] = view.task_coupled
        results["timing_s"]["label_efficiency"] = round(time.perf_counter() - t0, 1)
        log(f"evaluate: label efficiency of {len(results['label_efficiency_by_visibility'])} methods"
            f" ({len(results['label_efficiency'])} at full visibility)")
    loaded: dict[str, tuple] = {}

    def backbone(name: str):
        if name not in loaded:
            loaded[name] = load_backbone(by_name[name], layout)
            results["notes"].append(f"{name}: teacher = {loaded[name][2]}")
        return loaded[name]

    def readout_name(name: str) -> str:
        cands = [m for m in methods if m.split("/")[0] == name]
        return f"{name}/bilateral" if f"{name}/bilateral" in cands else cands[0]

    iv = settings.interventions
    dtype, bs = settings.dtype, settings.batch_size
    probed_vis = set(record["settings"].get("visibilities", ["full"]))
    probed_tasks = set(record["settings"].get("tasks", ()))

    def usable(stage: str, vis: Sequence[str]) -> list[str]:
        """The visibilities of ``vis`` that have heads (their own, or full-visibility stand-ins); notes the rest."""
        ok = [v for v in vis if v in probed_vis or "full" in probed_vis]
        if len(ok) < len(vis):
            results["notes"].append(f"{stage}: visibilities {[v for v in vis if v not in ok]} skipped: the probe run"
                                    f" has no heads there (probed: {sorted(probed_vis)}) and no full-visibility heads")
        return ok

    def has_tasks(stage: str, needed: Sequence[str]) -> bool:
        if probed_tasks & set(needed):
            return True
        results["notes"].append(f"{stage}: skipped, the probe run fitted none of {list(needed)} (tasks:"
                                f" {sorted(probed_tasks)})")
        return False

    def heads_at(method: str, model: nn.Module):
        """visibility -> (heads trained under it, note, draws): every draw x seed of the interventions budget.

        Full-visibility heads stand in where a visibility was not probed (said in the note).
        """
        def get(vis: str):
            v = vis if vis in probed_vis else "full"
            hs, draws = _method_heads(probe_dir, record, method, iv.budget, view, model, visibility=v,
                                      draw=None)
            note = (f"heads trained at {v} visibility ({len(hs)} = draws x seeds, budget {iv.budget:g})")
            return hs, note, draws
        return get
    if "interventions" not in skip:
        t = time.perf_counter()
        index, pool = _subset(view, iv.split, iv.max_windows)
        plan: dict[str, tuple[list[str], list[str]]] = {m: (list(iv.names), list(iv.visibilities))
                                                       for m in iv.methods if m in by_name}
        for pair, extra in ((settings.sync_ablation, "temporal_shift"),
                            (settings.layout_ablation, "region_permutation")):
            for m in (pair.with_, pair.without):
                if m in by_name and m not in plan:
                    plan[m] = (["paired", extra], ["full"])
                elif m in by_name and extra not in plan[m][0]:
                    plan[m][0].append(extra)
        results["interventions"] = {}
        if not has_tasks("interventions", ("phase", "contact", "wrist", "transition", "force", "hidden_load")):
            plan = {}
        for m, (names, vis) in plan.items():
            vis = usable(f"interventions on {m}", vis)
            if not vis:
                continue
            model, _, _ = backbone(m)
            results["interventions"][m] = {iv.split: run_conditions(
                model, heads_at(readout_name(m), model), view, layout, index, pool, names, vis, iv, bs, dtype)}
            log(f"evaluate: interventions on {m}: {len(names)} x {len(vis)} conditions, {index.size} windows")
        results["timing_s"]["interventions"] = round(time.perf_counter() - t, 1)
    main = settings.main_method
    if "transitions" not in skip and main in by_name:
        t = time.perf_counter()
        tr = settings.transitions
        index, pool = _subset(view, tr.split, iv.max_windows)
        if not has_tasks("transitions", ("transition",)) or not usable("transitions", ["full"]):
            pass
        elif index.size:
            model, _, _ = backbone(main)
            results["transitions"] = {main: {tr.split: run_conditions(
                model, heads_at(readout_name(main), model), view, layout, index, pool, list(tr.names),
                ["full"], iv, bs, dtype)}}
        else:
            results["notes"].append(f"transitions: split {tr.split!r} has no windows")
        results["timing_s"]["transitions"] = round(time.perf_counter() - t, 1)
    if "force" not in skip:
        t = time.perf_counter()
        fo = settings.force
        index, pool = _subset(view, fo.split, iv.max_windows)
        results["force"] = {}
        fvis = usable("force", ["full", *fo.visibilities]) if has_tasks("force", ("force",)) else []
        for m in methods if fvis else ():
            if methods[m]["kind"] != "frozen":
                continue
            model, _, _ = backbone(m.split("/")[0])
            results["force"][m] = {fo.split: run_conditions(model, heads_at(m, model), view, layout, index, pool,
                                                            ["paired"], fvis, iv, bs, dtype)}
        results["timing_s"]["force"] = round(time.perf_counter() - t, 1)
    if "dependence" not in skip:
        t = time.perf_counter()
        de = settings.dependence
        groups = view.coupling_groups()
        wanted = set(de.tasks)
        results["dependence"] = {}
        for m in de.methods:
            if m not in by_name:
                continue
            model, teacher, _ = backbone(m)
            if model.cfg.decoder == "within":
                results["notes"].append(f"dependence: {m} has no cross-hand decoder; skipped")
                continue
            maps = []
            for key, g in sorted(groups.items()):
                if wanted and g["task"] not in wanted:
                    continue
                idx = view.cache.session_indices(g["sessions"])
                cap = de.windows_per_group
                if idx.size > cap:
                    idx = idx[np.linspace(0, idx.size - 1, cap).round().astype(np.int64)]
                maps += [d.to_dict() | {"task": g["task"], "active": g["active"], "coupled": g["coupled"]}
                         for d in dependence_map(model, teacher, view, layout, key, idx, g, de.controls,
                                                 de.repeats, de.seed, de.batch_size)]
            results["dependence"][m] = maps
            log(f"evaluate: dependence maps of {m}: {len(maps)} (group, direction) maps")
        if not groups:
            results["notes"].append("dependence: the cache's sessions carry no ground-truth coupling metadata")
        results["timing_s"]["dependence"] = round(time.perf_counter() - t, 1)
    if "calibration" not in skip:
        t = time.perf_counter()
        ca = settings.calibration
        wanted = [m for m in methods if methods[m]["kind"] == "frozen" and (not ca.methods
                  or m.split("/")[0] in ca.methods)]
        results["calibration"] = calibration_stage(probe_dir, record, view, wanted, ca.budget, ca.split)
        if "full" not in probed_vis:
            results["notes"].append("calibration: no full-visibility heads in the probe run (calibration is fitted on"
                                    " those); nothing to calibrate")
        results["timing_s"]["calibration"] = round(time.perf_counter() - t, 1)
        log(f"evaluate: calibration of {len(wanted)} methods (fitted on validation sessions, scored on {ca.split})")
    results["provenance"] = provenance()
    from biview_touch_ros.train.claims import build_claims

    results["claims"] = build_claims(results, settings)
    write_json(out_dir / EVAL_FILE, results)
    write_json(out_dir / CLAIMS_FILE, {"claims": results["claims"], "evaluation": str(out_dir / EVAL_FILE),
                                       "rules": "holds is computed from the 95 % CI (train/claims.py), never typed"})
    if report_dir is not None:
        from biview_touch_ros.train.report import write_report

        write_report(json.loads((out_dir / EVAL_FILE).read_text()), report_dir)
    return results


# ---------------------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``biview-touch evaluate``."""
    parser.add_argument("probe", help="probe directory (from `biview-touch probe`)")
    parser.add_argument("--out", default=None, help="output directory (default: PROBE/eval)")
    parser.add_argument("--cache", default=None, help="window cache (default: the one the probe run used)")
    parser.add_argument("--config", default=None, help="evaluate settings YAML (default: config/evaluate.yaml)")
    parser.add_argument("--report", default=None, metavar="DIR", help="also write the markdown report + PNGs to DIR")
    parser.add_argument("--skip", nargs="*", default=[], choices=STAGES, help="stages to skip")
    parser.add_argument("--layout", default=None,
                        help="hand layout YAML the cache was built with (default: shipped config/hand_layout.yaml)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0 = default)")


def main(args: argparse.Namespace) -> int:
    """Entry point of ``biview-touch evaluate``."""
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        settings = EvaluateSettings.load(args.config)
        layout = HandLayout.from_file(args.layout) if args.layout else None
        res = run_evaluate(args.probe, args.out, settings, cache=args.cache, skip=args.skip, report_dir=args.report,
                           layout=layout)
    except (EvaluateError, ConfigError, CheckpointError, ValueError, FileNotFoundError) as exc:
        print(f"biview-touch evaluate: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path(args.probe) / "eval"
    print(f"evaluate: wrote {out / EVAL_FILE}" + (f" and the report in {args.report}" if args.report else "")
          + f" (stage seconds: {res['timing_s']})")
    return 0
