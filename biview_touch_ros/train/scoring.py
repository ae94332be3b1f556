"""Readout outputs + labels -> flat metric records, and their aggregation over head seeds.

The one scorer of the package: the evaluation (``train/evaluate.py``) and the replay
(``biview-touch replay``, :func:`score_by_hand`) score with it, in one key vocabulary.

Per-hand tasks (phase, contact, transition, force) pool the two hands' windows into one set (2n
samples); wrist motion is one label per window. Decisions: phase / wrist = argmax of the class
probabilities; contact / transition = probability >= 0.5 (the heads were trained with balanced
class weights, so 0.5 is the balanced operating point). Keys of a record::

    phase.bacc  phase.acc  phase.macro_f1      (same for contact, wrist)
    contact.auprc
    transition.<h>ms.bacc  .auprc  .prevalence
    force.mae  force.rmse                       (newtons)
    hidden_load.r2  hidden_load.mae  hidden_load.rmse   (probe-only task, raw reading units;
                                                 R² relative to the scored samples' own variance)

and, from :func:`counts`, the labelled samples behind them: ``phase.n`` (same for contact, wrist,
force) and ``transition.<h>ms.n``. A metric without a labelled sample is NaN.

Shapes (n windows, H horizons): predictions ``phase`` (n, 2, 6), ``contact`` (n, 2), ``transition``
(n, 2, H), ``wrist`` (n, 4), ``force`` (n, 2) N; labels ``phase`` / ``contact`` (n, 2), ``transition``
(n, 2, H), ``wrist`` (n,), ``force`` (n, 2) N, -1 = missing (hand axis: 0 = left, 1 = right);
``hidden_load`` (n, 2) predictions and labels, NaN = missing (``data/hidden_load.py``).

Aggregated records map each key to :func:`~biview_touch_ros.train.metrics.mean_spread` over seeds.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from biview_touch_ros.core.vocab import PHASE_CLASSES, WRIST_CLASSES
from biview_touch_ros.train.metrics import (
    accuracy,
    average_precision,
    balanced_accuracy,
    confusion_matrix,
    macro_f1,
    mae,
    mean_ci,
    mean_spread,
    r2_score,
    rmse,
)

__all__ = ["HAND_GROUPS", "aggregate", "aggregate_ci", "confusions", "counts", "score", "score_by_hand",
           "score_target_hands"]

#: hand groups of :func:`score_by_hand`: both hands pooled, each hand alone
HAND_GROUPS: dict[str, tuple[int, ...]] = {"both": (0, 1), "left": (0,), "right": (1,)}


def _cls(prefix: str, y: np.ndarray, yhat: np.ndarray) -> dict[str, float]:
    return {f"{prefix}.bacc": balanced_accuracy(y, yhat), f"{prefix}.acc": accuracy(y, yhat),
            f"{prefix}.macro_f1": macro_f1(y, yhat)}


def score(preds: Mapping[str, np.ndarray], labels: Mapping[str, np.ndarray], horizons_ms: Sequence[int],
          hands: Sequence[int] = (0, 1)) -> dict[str, float]:
    """Metrics of one readout on n windows.

    Args:
        preds: readout probabilities (``phase`` (n, 2, 6), ``contact`` (n, 2), ``transition``
            (n, 2, H), ``wrist`` (n, 4), ``force`` (n, 2) N); absent tasks are skipped.
        labels: cache labels of the same windows (see ``CacheView.labels``).
        horizons_ms: transition horizons (key names).
        hands: which hands' per-hand outputs to score (pooled).
    """
    hs = list(hands)
    out: dict[str, float] = {}
    if "phase" in preds:
        out.update(_cls("phase", labels["phase"][:, hs].ravel(), preds["phase"][:, hs].argmax(-1).ravel()))
    if "contact" in preds:
        y, p = labels["contact"][:, hs].ravel(), preds["contact"][:, hs].ravel()
        out.update(_cls("contact", y, (p >= 0.5).astype(np.int64)))
        out["contact.auprc"] = average_precision(y, p)
    if "wrist" in preds:
        out.update(_cls("wrist", labels["wrist"], preds["wrist"].argmax(-1)))
    if "transition" in preds:
        for j, h in enumerate(horizons_ms):
            y = labels["transition"][:, hs, j].ravel()
            p = preds["transition"][:, hs, j].ravel()
            known = y[y >= 0]
            out[f"transition.{h}ms.bacc"] = balanced_accuracy(y, (p >= 0.5).astype(np.int64))
            out[f"transition.{h}ms.auprc"] = average_precision(y, p)
            out[f"transition.{h}ms.prevalence"] = float(known.mean()) if known.size else float("nan")
    if "force" in preds:
        y, p = labels["force"][:, hs].ravel(), preds["force"][:, hs].ravel()
        out["force.mae"], out["force.rmse"] = mae(y, p), rmse(y, p)
    if "hidden_load" in preds and "hidden_load" in labels:
        y, p = labels["hidden_load"][:, hs].ravel(), preds["hidden_load"][:, hs].ravel()
        out["hidden_load.r2"], out["hidden_load.mae"] = r2_score(y, p), mae(y, p)
        out["hidden_load.rmse"] = rmse(y, p)
    return out


def counts(labels: Mapping[str, np.ndarray], horizons_ms: Sequence[int], hands: Sequence[int] = (0, 1)
           ) -> dict[str, int]:
    """Labelled samples (label != -1) behind each key of :func:`score`, hands pooled the same way.

    Keys ``<task>.n`` for the tasks present in ``labels`` and ``transition.<h>ms.n`` per horizon.
    """
    hs = list(hands)
    out: dict[str, int] = {}
    for task in ("phase", "contact"):
        if task in labels:
            out[f"{task}.n"] = int((np.asarray(labels[task])[:, hs] >= 0).sum())
    if "wrist" in labels:
        out["wrist.n"] = int((np.asarray(labels["wrist"]) >= 0).sum())
    if "transition" in labels:
        tr = np.asarray(labels["transition"])
        for j, h in enumerate(horizons_ms):
            out[f"transition.{h}ms.n"] = int((tr[:, hs, j] >= 0).sum())
    for task in ("force", "hidden_load"):
        if task in labels:
            f = np.asarray(labels[task], dtype=np.float64)[:, hs]
            out[f"{task}.n"] = int(((f != -1) & np.isfinite(f)).sum())
    return out


def score_by_hand(preds: Mapping[str, np.ndarray], labels: Mapping[str, np.ndarray],
                  horizons_ms: Sequence[int]) -> dict[str, dict[str, float]]:
    """:func:`score` plus :func:`counts` per hand group (:data:`HAND_GROUPS`): ``{"both"|"left"|"right": record}``.

    ``both`` is the record :func:`score` gives with both hands pooled (the evaluation's); the wrist
    keys, one label per window, are the same in every group.
    """
    return {group: {**score(preds, labels, horizons_ms, hands), **counts(labels, horizons_ms, hands)}
            for group, hands in HAND_GROUPS.items()}


def _pool(per_hand: Mapping[int, Mapping[str, np.ndarray]], labels: Mapping[str, np.ndarray]
          ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Stack the target-hand runs so hand h's outputs are scored against hand h's labels only."""
    preds: dict[str, list[np.ndarray]] = {}
    labs: dict[str, list[np.ndarray]] = {}
    for h, p in per_hand.items():
        for k, v in p.items():
            if k == "wrist":
                preds.setdefault(k, []).append(v)
            else:  # keep only hand h, as a one-hand axis
                preds.setdefault(k, []).append(v[:, h:h + 1])
        for k, v in labels.items():
            labs.setdefault(k, []).append(v if k == "wrist" else v[:, h:h + 1])
    return ({k: np.concatenate(v) for k, v in preds.items()}, {k: np.concatenate(v) for k, v in labs.items()})


def score_target_hands(per_hand: Mapping[int, Mapping[str, np.ndarray]], labels: Mapping[str, np.ndarray],
                       horizons_ms: Sequence[int]) -> dict[str, float]:
    """Metrics when each hand h was the intervened target in its own run ``per_hand[h]``.

    Per-hand tasks use hand h's outputs of run h against hand h's labels (pooled over h); wrist
    motion pools both runs' predictions (each window counted once per target hand).
    """
    preds, labs = _pool(per_hand, labels)
    return score(preds, labs, horizons_ms, hands=(0,))


def confusions(preds: Mapping[str, np.ndarray], labels: Mapping[str, np.ndarray]) -> dict[str, list]:
    """Confusion matrices (rows = true) of phase (hands pooled) and wrist motion."""
    out = {}
    if "phase" in preds:
        out["phase"] = confusion_matrix(labels["phase"].ravel(), preds["phase"].argmax(-1).ravel(),
                                        len(PHASE_CLASSES)).tolist()
    if "wrist" in preds:
        out["wrist"] = confusion_matrix(labels["wrist"], preds["wrist"].argmax(-1), len(WRIST_CLASSES)).tolist()
    return out


def aggregate(records: Sequence[Mapping[str, float]]) -> dict[str, dict[str, float]]:
    """Per key, mean / std / min / max / n over the records (one per head seed)."""
    keys = sorted({k for r in records for k in r})
    return {k: mean_spread([r[k] for r in records if k in r]) for k in keys}


def aggregate_ci(records: Sequence[Mapping[str, float]], clusters: Sequence[int] | None = None,
                 level: float = 0.95) -> dict[str, dict[str, Any]]:
    """:func:`aggregate` plus a ``level`` CI per key (:func:`~biview_touch_ros.train.metrics.mean_ci`).

    ``clusters``: the budget draw of each record (head seeds nested in draws); the CI is then a
    t-interval over the draw means. Keys: mean, std, min, max, n, ci_low, ci_high, ci_method.
    """
    keys = sorted({k for r in records for k in r})
    cl = list(clusters) if clusters is not None else None
    out: dict[str, dict[str, Any]] = {}
    for k in keys:
        vals = [r.get(k, float("nan")) for r in records]
        stat: dict[str, Any] = dict(mean_spread([v for v in vals if np.isfinite(v)]))
        ci = mean_ci(vals, cl, level)
        stat.update(mean=ci["mean"] if np.isfinite(ci["mean"]) else stat["mean"], ci_low=ci["ci_low"],
                    ci_high=ci["ci_high"], ci_method=ci["method"])
        out[k] = stat
    return out
