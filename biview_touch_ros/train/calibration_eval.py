"""Calibration of probed heads, measured from saved predictions: fit on validation, score on test.

For every probe run of a method at full visibility and the chosen budget, one temperature per
classification task (phase, contact, transition, wrist) is fitted on that run's *validation
session* predictions (the labelled sessions carved from its budget; ``probe`` saves them as
``*_val.npz``) and applied to its evaluation-split predictions. Saved probabilities are turned back
into logits exactly up to a per-sample constant (``log p`` for softmax, ``logit(p)`` for sigmoid),
which is all temperature scaling needs. Reported per task: expected calibration error (ECE) and
NLL before (T = 1) and after, mean with a 95 % CI over draws x head seeds.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from biview_touch_ros.model.heads import TASK_KINDS
from biview_touch_ros.train.cachedata import CacheView
from biview_touch_ros.train.calibration import expected_calibration_error, fit_temperature, nll
from biview_touch_ros.train.metrics import mean_ci

__all__ = ["calibration_stage", "scale_probabilities"]

_EPS = 1e-7


def _logits(p: np.ndarray, kind: str) -> np.ndarray:
    q = np.clip(p.astype(np.float64), _EPS, 1 - _EPS)
    return np.log(q) if kind == "softmax" else np.log(q) - np.log1p(-q)


def scale_probabilities(p: np.ndarray, kind: str, temperature: float) -> np.ndarray:
    """Probabilities ``p`` re-scaled by temperature ``T`` (softmax over the last axis or sigmoid)."""
    z = _logits(p, kind) / float(temperature)
    if kind == "softmax":
        z = z - z.max(axis=-1, keepdims=True)
        e = np.exp(z)
        return e / e.sum(axis=-1, keepdims=True)
    return 1.0 / (1.0 + np.exp(-z))


def _flat(task: str, p: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-hand / per-horizon outputs pooled into (n, Q) or (n,) with labels (n,)."""
    if TASK_KINDS[task] == "softmax":
        return p.reshape(-1, p.shape[-1]), y.reshape(-1)
    return p.reshape(-1), y.reshape(-1)


def calibration_stage(probe_dir: Path, record: Mapping, view: CacheView, methods: list[str], budget: float,
                      split: str, label_fn) -> dict[str, Any]:
    """``method -> task -> {"temperature", "ece_before", "ece_after", "nll_before", "nll_after", "runs"}``.

    ``label_fn(view, npz)`` -> (predictions, labels, index) of one prediction file (evaluate's
    target-hand label rule). Each statistic is ``mean_ci`` over the runs, clustered by draw; runs
    without validation predictions are skipped (noted in ``runs``).
    """
    out: dict[str, Any] = {}
    for method in methods:
        runs = [r for r in record["runs"] if r["method"] == method and r.get("visibility", "full") == "full"
                and abs(r["budget"] - budget) < 1e-9 and r.get("val_predictions") and split in r["predictions"]]
        per_task: dict[str, dict[str, list]] = {}
        draws: dict[str, list[int]] = {}
        for r in runs:
            with np.load(probe_dir / r["val_predictions"]) as z:
                pv, yv, _ = label_fn(view, dict(z))
            with np.load(probe_dir / r["predictions"][split]) as z:
                pt, yt, _ = label_fn(view, dict(z))
            for task in ("phase", "contact", "transition", "wrist"):
                if task not in pv or task not in pt:
                    continue
                kind = TASK_KINDS[task]
                a, ya = _flat(task, pv[task], yv[task])
                b, yb = _flat(task, pt[task], yt[task])
                if not (yb >= 0).any():
                    continue
                T = fit_temperature(_logits(a, kind), ya, kind, task=task)
                after = scale_probabilities(b, kind, T)
                slot = per_task.setdefault(task, {k: [] for k in ("temperature", "ece_before", "ece_after",
                                                                  "nll_before", "nll_after")})
                slot["temperature"].append(T)
                slot["ece_before"].append(expected_calibration_error(b, yb, kind, task=task))
                slot["ece_after"].append(expected_calibration_error(after, yb, kind, task=task))
                slot["nll_before"].append(nll(b, yb, kind, task=task))
                slot["nll_after"].append(nll(after, yb, kind, task=task))
                draws.setdefault(task, []).append(int(r.get("draw", 0)))
        out[method] = {t: {k: mean_ci(v, draws[t]) for k, v in vals.items()} | {"runs": len(draws[t])}
                       for t, vals in per_task.items()}
        if per_task:
            for t, vals in per_task.items():
                diff = np.asarray(vals["ece_after"]) - np.asarray(vals["ece_before"])
                out[method][t]["ece_change"] = mean_ci(diff.tolist(), draws[t])
    return out
