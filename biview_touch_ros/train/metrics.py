"""Evaluation metrics, implemented in numpy with explicit, documented conventions.

Labels use ``-1`` for "missing" (the window cache's convention); every function drops those
entries first. Shapes: N samples, Q classes.

Conventions (the same as scikit-learn's where one exists, so numbers are comparable):

* **balanced accuracy**: mean per-class recall over the classes *present in* ``y_true``; a class
  that never occurs in the ground truth has no recall and is left out (not counted as 0).
  Predictions of such a class still count as errors for the true class of that sample.
* **macro-F1**: mean F1 over the classes that occur in ``y_true`` or ``y_pred`` (a class predicted
  but never true gets F1 = 0, which lowers the mean); F1 = 0 where precision + recall = 0.
* **average precision (AUPRC)**: AP = sum_n (R_n - R_{n-1}) P_n over the *distinct* score thresholds,
  highest first; tied scores form one threshold (all tied samples enter together), so the result
  does not depend on the order of tied samples. No interpolation.
* **Spearman rho**: Pearson correlation of average ranks (ties get the mean of their ranks).
* **R²** (:func:`r2_score`): 1 - SSE / SST with SST the squared deviations from the mean *of the
  scored targets themselves* (the scored split or group's own variance, not the training mean's):
  0 = no better than predicting that set's mean, negative = worse. NaN with fewer than two labelled
  targets or zero variance.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache
from typing import Any

import numpy as np

__all__ = [
    "accuracy",
    "average_precision",
    "balanced_accuracy",
    "classification_report",
    "confusion_matrix",
    "macro_f1",
    "mae",
    "mean_spread",
    "r2_score",
    "rankdata",
    "rmse",
    "spearman",
]


def _pair(y_true: np.ndarray | Sequence, y_other: np.ndarray | Sequence, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Flatten, check equal length, drop entries whose label is -1 (missing)."""
    t = np.asarray(y_true).reshape(-1)
    o = np.asarray(y_other).reshape(-1)
    if t.shape != o.shape:
        raise ValueError(f"{name}: y_true has {t.size} entries but the second argument has {o.size}; expected equal")
    keep = t != -1
    return t[keep], o[keep]


def _int_labels(y: np.ndarray, name: str) -> np.ndarray:
    if y.size and not np.all(np.equal(np.mod(y, 1), 0)):
        raise ValueError(f"{name}: class labels must be integers, got values such as {y[np.mod(y, 1) != 0][:3]}")
    return y.astype(np.int64)


def confusion_matrix(y_true: np.ndarray, y_pred: np.ndarray, num_classes: int) -> np.ndarray:
    """(Q, Q) int64 counts, rows = true class, columns = predicted class; -1 labels dropped.

    Raises:
        ValueError: a label outside [0, num_classes).
    """
    t, p = _pair(y_true, y_pred, "confusion_matrix")
    t, p = _int_labels(t, "confusion_matrix y_true"), _int_labels(p, "confusion_matrix y_pred")
    for arr, what in ((t, "y_true"), (p, "y_pred")):
        bad = (arr < 0) | (arr >= num_classes)
        if bad.any():
            raise ValueError(
                f"confusion_matrix: {what} has label(s) {np.unique(arr[bad])[:5].tolist()} outside [0, {num_classes})"
            )
    cm = np.zeros((num_classes, num_classes), dtype=np.int64)
    np.add.at(cm, (t, p), 1)
    return cm


def accuracy(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    """Fraction of correct predictions among labelled samples (NaN if none is labelled)."""
    t, p = _pair(y_true, y_pred, "accuracy")
    if t.size == 0:
        return float("nan")
    return float(np.mean(t == p))


def balanced_accuracy(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    """Mean recall over the classes present in ``y_true`` (NaN if no sample is labelled)."""
    t, p = _pair(y_true, y_pred, "balanced_accuracy")
    if t.size == 0:
        return float("nan")
    classes = np.unique(t)
    recalls = [float(np.mean(p[t == c] == c)) for c in classes]
    return float(np.mean(recalls))


def macro_f1(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    """Mean F1 over classes occurring in ``y_true`` or ``y_pred`` (NaN if no sample is labelled)."""
    t, p = _pair(y_true, y_pred, "macro_f1")
    if t.size == 0:
        return float("nan")
    f1s = []
    for c in np.union1d(np.unique(t), np.unique(p)):
        tp = float(np.sum((t == c) & (p == c)))
        fp = float(np.sum((t != c) & (p == c)))
        fn = float(np.sum((t == c) & (p != c)))
        denom = 2 * tp + fp + fn
        f1s.append(0.0 if denom == 0 else 2 * tp / denom)
    return float(np.mean(f1s))


def average_precision(y_true: np.ndarray, scores: np.ndarray) -> float:
    """AUPRC of binary labels {0, 1} (``-1`` dropped) against real-valued scores; ties grouped.

    Returns NaN when there is no positive sample (AP is undefined).
    """
    t, s = _pair(y_true, scores, "average_precision")
    if t.size and not np.isin(t, (0, 1)).all():
        raise ValueError(f"average_precision: labels must be 0/1 (or -1 = missing), got {np.unique(t)[:5].tolist()}")
    s = s.astype(np.float64)
    if not np.isfinite(s).all():
        raise ValueError("average_precision: scores contain NaN/inf")
    n_pos = int(t.sum())
    if n_pos == 0:
        return float("nan")
    order = np.argsort(-s, kind="mergesort")
    s_sorted, t_sorted = s[order], t[order].astype(np.float64)
    # last index of each group of tied scores = one threshold
    last = np.r_[np.nonzero(np.diff(s_sorted))[0], s_sorted.size - 1]
    tp = np.cumsum(t_sorted)[last]
    fp = (last + 1) - tp
    precision = tp / (tp + fp)
    recall = tp / n_pos
    recall_prev = np.r_[0.0, recall[:-1]]
    return float(np.sum((recall - recall_prev) * precision))


def mae(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    """Mean absolute error; targets equal to -1 or NaN are missing and dropped (NaN if none left)."""
    t, p = _regression_pair(y_true, y_pred, "mae")
    return float(np.mean(np.abs(t - p))) if t.size else float("nan")


def rmse(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    """Root mean squared error; targets equal to -1 or NaN are missing and dropped (NaN if none left)."""
    t, p = _regression_pair(y_true, y_pred, "rmse")
    return float(np.sqrt(np.mean((t - p) ** 2))) if t.size else float("nan")


def r2_score(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    """Coefficient of determination relative to the scored targets' own variance (see module docstring).

    Targets equal to -1 or NaN are missing and dropped.
    """
    t, p = _regression_pair(y_true, y_pred, "r2_score")
    if t.size < 2:
        return float("nan")
    sst = float(np.sum((t - t.mean()) ** 2))
    if sst <= 0:
        return float("nan")
    return float(1.0 - np.sum((t - p) ** 2) / sst)


def _regression_pair(y_true: np.ndarray, y_pred: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(y_true, dtype=np.float64).reshape(-1)
    p = np.asarray(y_pred, dtype=np.float64).reshape(-1)
    if t.shape != p.shape:
        raise ValueError(f"{name}: y_true has {t.size} entries but y_pred has {p.size}; expected equal")
    keep = np.isfinite(t) & (t != -1)
    return t[keep], p[keep]


def rankdata(x: np.ndarray) -> np.ndarray:
    """Average ranks (1-based) of a 1-D array; tied values share the mean of their ranks."""
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    order = np.argsort(a, kind="mergesort")
    ranks = np.empty(a.size, dtype=np.float64)
    sorted_a = a[order]
    starts = np.r_[0, np.nonzero(np.diff(sorted_a))[0] + 1]
    ends = np.r_[starts[1:], a.size]
    for s, e in zip(starts, ends, strict=True):
        ranks[order[s:e]] = 0.5 * (s + e - 1) + 1.0
    return ranks


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation of two equally sized arrays (NaN where either is constant)."""
    x, y = np.asarray(a, dtype=np.float64).reshape(-1), np.asarray(b, dtype=np.float64).reshape(-1)
    if x.shape != y.shape:
        raise ValueError(f"spearman: arrays have {x.size} and {y.size} entries; expected equal")
    keep = np.isfinite(x) & np.isfinite(y)
    rx, ry = rankdata(x[keep]), rankdata(y[keep])
    if rx.size < 2 or rx.std() == 0 or ry.std() == 0:
        return float("nan")
    return float(np.corrcoef(rx, ry)[0, 1])


def mean_spread(values: Sequence[float]) -> dict[str, float]:
    """``{"mean", "std", "min", "max", "n"}`` over head seeds; std is the sample std (ddof=1, 0 for n=1)."""
    v = np.asarray([x for x in values if np.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return {"mean": float("nan"), "std": float("nan"), "min": float("nan"), "max": float("nan"), "n": 0}
    std = float(v.std(ddof=1)) if v.size > 1 else 0.0
    return {"mean": float(v.mean()), "std": std, "min": float(v.min()), "max": float(v.max()), "n": int(v.size)}


def classification_report(y_true: np.ndarray, y_pred: np.ndarray, num_classes: int) -> dict:
    """``{"bacc", "acc", "macro_f1", "n", "confusion"}`` for one classification task."""
    t, p = _pair(y_true, y_pred, "classification_report")
    return {
        "bacc": balanced_accuracy(t, p),
        "acc": accuracy(t, p),
        "macro_f1": macro_f1(t, p),
        "n": int(t.size),
        "confusion": confusion_matrix(t, p, num_classes).tolist(),
    }


# ---------------------------------------------------------------------------------------- confidence intervals
def _t_cdf(x: float, df: float) -> float:
    """Student t CDF by Simpson integration of the density on [0, |x|] (df >= 1)."""
    import math

    if x == 0.0:
        return 0.5
    c = math.exp(math.lgamma((df + 1) / 2) - math.lgamma(df / 2)) / math.sqrt(df * math.pi)
    a = abs(x)
    n = 2000
    h = a / n
    s = 0.0
    for i in range(n + 1):
        t = i * h
        w = 1 if i in (0, n) else (4 if i % 2 else 2)
        s += w * c * (1 + t * t / df) ** (-(df + 1) / 2)
    area = s * h / 3
    return 0.5 + area if x > 0 else 0.5 - area


@lru_cache(maxsize=256)
def t_quantile(p: float, df: float) -> float:
    """Quantile of Student's t with ``df`` degrees of freedom (bisection on the CDF; p in (0, 1))."""
    if not 0.0 < p < 1.0 or df < 1:
        raise ValueError(f"t_quantile: need 0 < p < 1 and df >= 1, got p={p}, df={df}")
    if p < 0.5:
        return -t_quantile(1 - p, df)
    lo, hi = 0.0, 1.0
    while _t_cdf(hi, df) < p:
        hi *= 2
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _t_cdf(mid, df) < p else (lo, mid)
    return 0.5 * (lo + hi)


def mean_ci(values: Sequence[float], clusters: Sequence[Any] | None = None, level: float = 0.95) -> dict[str, Any]:
    """Mean and a ``level`` confidence interval over replicate runs, clustered when runs share a draw.

    Without ``clusters`` (or with fewer than two distinct clusters): a t-interval over the values,
    ``mean ± t(df = n - 1) · sd / sqrt(n)``. With clusters (the budget draw of each run, head seeds
    nested in draws): the values are first averaged per cluster and the interval is the t-interval
    over the G cluster means (df = G - 1), which does not pretend that seeds sharing one set of
    labelled sessions are independent. NaN values are dropped; a single value has no interval.

    Returns:
        ``{"mean", "ci_low", "ci_high", "n", "clusters", "method"}``.
    """
    import math

    vals = np.asarray(values, dtype=np.float64)
    keys = list(clusters) if clusters is not None else [None] * len(vals)
    if len(keys) != len(vals):
        raise ValueError(f"mean_ci: {len(vals)} values but {len(keys)} cluster labels")
    ok = np.isfinite(vals)
    vals = vals[ok]
    keys = [k for k, good in zip(keys, ok, strict=True) if good]
    out: dict[str, Any] = {"mean": float("nan"), "ci_low": float("nan"), "ci_high": float("nan"),
                           "n": int(vals.size), "clusters": 0, "method": "none"}
    if vals.size == 0:
        return out
    out["mean"] = float(vals.mean())
    groups: dict[Any, list[float]] = {}
    for k, v in zip(keys, vals, strict=True):
        groups.setdefault(k, []).append(float(v))
    if clusters is not None and len(groups) >= 2:
        units = np.asarray([np.mean(g) for g in groups.values()])
        out["mean"] = float(units.mean())
        out["method"] = f"t-interval over {len(units)} draw means (df={len(units) - 1})"
    else:
        units = vals
        out["method"] = f"t-interval over {units.size} runs (df={units.size - 1})"
    out["clusters"] = int(len(groups))
    if units.size < 2:
        out["method"] = "single run: no interval"
        return out
    half = t_quantile(0.5 + level / 2, units.size - 1) * float(units.std(ddof=1)) / math.sqrt(units.size)
    out["ci_low"], out["ci_high"] = out["mean"] - half, out["mean"] + half
    return out
