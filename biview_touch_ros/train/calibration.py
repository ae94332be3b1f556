"""Temperature scaling of the classification readouts and calibration metrics (numpy / torch, no ROS).

The inference node publishes probabilities that controllers threshold, so they should mean what
they say. Temperature scaling (Guo et al., 2017) divides a head's logits by one scalar T > 0 per
task, fitted on a validation split by minimizing the mean negative log-likelihood; it changes no
argmax / ranking (accuracy, balanced accuracy, AUPRC are unchanged), only the confidence.
:class:`~biview_touch_ros.model.heads.ReadoutHeads` stores T per classification task in
``temperature_<task>`` buffers and applies it in ``forward``, so an exported checkpoint carries it.

Conventions (labels < 0, e.g. -1 = missing, are dropped everywhere):

* ``kind="softmax"``: scores (..., Q) over Q classes, labels (...) integer class ids.
* ``kind="sigmoid"``: scores (...) of the positive class, labels (...) in {0, 1}.
  Leading axes are flattened, so per-hand tasks pool both hands and ``transition`` pools all
  horizons (one temperature per task).
* **NLL**: mean over labelled samples, in nats. From logits it is computed exactly
  (log-softmax / softplus in float64); from probabilities they are clipped to [1e-12, 1 - 1e-12].
* **ECE** (:func:`expected_calibration_error`): ``bins`` equal-width bins over [0, 1] (the last bin
  includes 1.0), ECE = sum_b (n_b / n) |acc_b - conf_b|. ``softmax``: top-label calibration:
  conf = the largest class probability, acc = whether that class is the label. ``sigmoid``: the
  predicted probability of the positive class vs the empirical frequency of positives in its bin.
* **Brier** (:func:`brier`): softmax: mean over samples of sum_q (p_q - [y = q])^2; sigmoid:
  mean (p - y)^2.
* Every metric is NaN when no sample is labelled; :func:`fit_temperature` then returns 1.0 (no
  change), and :func:`calibrate` reports ``n = 0``, ``fitted = False``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from biview_touch_ros.model.heads import TASK_KINDS

__all__ = [
    "T_BOUNDS",
    "brier",
    "calibrate",
    "calibration_metrics",
    "logits_from_probabilities",
    "rescale_probabilities",
    "expected_calibration_error",
    "fit_temperature",
    "nll",
    "raw_logits",
]

Source = Callable[[np.ndarray], tuple[Tensor, Tensor]]
KINDS = ("softmax", "sigmoid")
# the range fit_temperature searches (a T at either end means the fit hit the bound)
T_BOUNDS: tuple[float, float] = (0.05, 20.0)
_EPS = 1e-12
_INVPHI = (math.sqrt(5.0) - 1.0) / 2.0


# ---------------------------------------------------------------------------------------- inputs
def _what(task: str) -> str:
    return f" ({task})" if task else ""


def _prepare(scores: np.ndarray | Tensor, labels: np.ndarray | Tensor, kind: str, fn: str,
             task: str = "") -> tuple[np.ndarray, np.ndarray]:
    """Validate and flatten; return float64 scores (m, Q) or (m,) and int64 labels (m,) of labelled samples."""
    if kind not in KINDS:
        raise ValueError(f"{fn}{_what(task)}: unknown kind {kind!r}; expected one of {', '.join(KINDS)}")
    s = scores.detach().cpu().double().numpy() if isinstance(scores, Tensor) else np.asarray(scores, np.float64)
    y = labels.detach().cpu().numpy() if isinstance(labels, Tensor) else np.asarray(labels)
    if kind == "softmax":
        if s.ndim < 2 or tuple(s.shape[:-1]) != tuple(y.shape) or s.shape[-1] < 2:
            raise ValueError(
                f"{fn}{_what(task)}: softmax scores have shape {tuple(s.shape)} and labels {tuple(y.shape)};"
                " expected scores (n, Q) with Q >= 2 classes and labels (n,) (any equal leading axes)"
            )
        s = s.reshape(-1, s.shape[-1])
    else:
        if tuple(s.shape) != tuple(y.shape):
            raise ValueError(
                f"{fn}{_what(task)}: sigmoid scores have shape {tuple(s.shape)} and labels {tuple(y.shape)};"
                " expected equal shapes, e.g. scores (n,) and labels (n,)"
            )
        s = s.reshape(-1)
    y = y.reshape(-1)
    if y.size and not np.all(np.isfinite(y.astype(np.float64))):
        raise ValueError(f"{fn}{_what(task)}: labels contain NaN/inf; use -1 for a missing label")
    if y.size and not np.all(np.mod(y, 1) == 0):
        odd = y[np.mod(y, 1) != 0][:3]
        raise ValueError(f"{fn}{_what(task)}: labels must be integers (-1 = missing), got e.g. {odd}")
    y = y.astype(np.int64)
    keep = y >= 0
    s, y = s[keep], y[keep]
    high = s.shape[-1] if kind == "softmax" else 2
    bad = y >= high
    if bad.any():
        want = f"class ids in [0, {high})" if kind == "softmax" else "0/1"
        raise ValueError(f"{fn}{_what(task)}: labels {np.unique(y[bad])[:5].tolist()} are not {want} (-1 = missing)")
    if not np.isfinite(s).all():
        raise ValueError(f"{fn}{_what(task)}: scores contain NaN/inf")
    return s, y


def _nll_logits(z: np.ndarray, y: np.ndarray, kind: str) -> float:
    if kind == "softmax":
        zmax = z.max(axis=1, keepdims=True)
        lse = zmax[:, 0] + np.log(np.exp(z - zmax).sum(axis=1))
        return float(np.mean(lse - z[np.arange(z.shape[0]), y]))
    # -log sigmoid(z) for y = 1, -log(1 - sigmoid(z)) for y = 0: softplus(z) - y z
    return float(np.mean(np.logaddexp(0.0, z) - y * z))


def _probs_from_logits(z: np.ndarray, kind: str) -> np.ndarray:
    if kind == "softmax":
        e = np.exp(z - z.max(axis=1, keepdims=True))
        return e / e.sum(axis=1, keepdims=True)
    return 0.5 * (1.0 + np.tanh(0.5 * z))  # stable sigmoid


def logits_from_probabilities(probs: np.ndarray, kind: str, eps: float = 1e-7) -> np.ndarray:
    """Logits of saved probabilities, exact up to a per-sample constant (all temperature scaling needs).

    softmax: ``log p`` over the last axis; sigmoid: ``logit(p)``; ``p`` is clipped to [eps, 1 - eps].
    """
    if kind not in KINDS:
        raise ValueError(f"logits_from_probabilities: unknown kind {kind!r}; expected one of {', '.join(KINDS)}")
    q = np.clip(np.asarray(probs, np.float64), eps, 1.0 - eps)
    return np.log(q) if kind == "softmax" else np.log(q) - np.log1p(-q)


def rescale_probabilities(probs: np.ndarray, kind: str, temperature: float) -> np.ndarray:
    """Saved probabilities ``probs`` (any leading axes) as the head would give them at temperature T."""
    p = np.asarray(probs)
    z = logits_from_probabilities(p, kind) / float(temperature)
    if kind == "softmax":
        return _probs_from_logits(z.reshape(-1, p.shape[-1]), kind).reshape(p.shape)
    return _probs_from_logits(z, kind)


# ---------------------------------------------------------------------------------------- metrics
def nll(scores: np.ndarray | Tensor, labels: np.ndarray | Tensor, kind: str, from_logits: bool = False,
        task: str = "") -> float:
    """Mean negative log-likelihood (nats) of the labelled samples; NaN if none.

    Args:
        scores: probabilities (``from_logits=False``; clipped to [1e-12, 1 - 1e-12]) or logits.
            softmax: (n, Q); sigmoid: (n,) of the positive class.
        labels: (n,) class ids / 0-1 labels, < 0 = missing.
        kind: ``"softmax"`` or ``"sigmoid"``.
        from_logits: ``scores`` are logits (exact, numerically stable).
        task: name used in error messages.
    """
    s, y = _prepare(scores, labels, kind, "nll", task)
    if y.size == 0:
        return float("nan")
    if from_logits:
        return _nll_logits(s, y, kind)
    p = np.clip(s, _EPS, 1.0 - _EPS)
    if kind == "softmax":
        return float(-np.mean(np.log(p[np.arange(p.shape[0]), y])))
    return float(-np.mean(y * np.log(p) + (1 - y) * np.log1p(-p)))


def _check_probs(p: np.ndarray, fn: str, task: str) -> None:
    if p.size and (p.min() < -1e-6 or p.max() > 1 + 1e-6):
        raise ValueError(f"{fn}{_what(task)}: probabilities must lie in [0, 1], got range "
                         f"[{p.min():.4g}, {p.max():.4g}] (pass probabilities, not logits)")


def expected_calibration_error(probs: np.ndarray | Tensor, labels: np.ndarray | Tensor, kind: str, bins: int = 15,
                               task: str = "") -> float:
    """Expected calibration error with ``bins`` equal-width bins over [0, 1]; NaN if nothing is labelled.

    ``softmax`` (probs (n, Q), labels (n,)): top-label ECE, confidence = max_q p_q vs accuracy of
    the argmax. ``sigmoid`` (probs (n,), labels (n,) 0/1): predicted positive probability vs the
    empirical frequency of positives. ECE = sum_b (n_b / n) |acc_b - conf_b| over non-empty bins.
    """
    if int(bins) < 1:
        raise ValueError(f"expected_calibration_error{_what(task)}: bins must be >= 1, got {bins}")
    p, y = _prepare(probs, labels, kind, "expected_calibration_error", task)
    _check_probs(p, "expected_calibration_error", task)
    if y.size == 0:
        return float("nan")
    p = np.clip(p, 0.0, 1.0)
    if kind == "softmax":
        conf = p.max(axis=1)
        hit = (p.argmax(axis=1) == y).astype(np.float64)
    else:
        conf, hit = p, y.astype(np.float64)
    b = np.minimum((conf * bins).astype(np.int64), int(bins) - 1)
    conf_sum = np.bincount(b, weights=conf, minlength=bins)
    hit_sum = np.bincount(b, weights=hit, minlength=bins)
    return float(np.abs(hit_sum - conf_sum).sum() / y.size)  # = sum_b n_b/n |acc_b - conf_b|


def brier(probs: np.ndarray | Tensor, labels: np.ndarray | Tensor, kind: str, task: str = "") -> float:
    """Brier score (softmax: mean sum_q (p_q - [y = q])^2; sigmoid: mean (p - y)^2); NaN if nothing is labelled."""
    p, y = _prepare(probs, labels, kind, "brier", task)
    _check_probs(p, "brier", task)
    if y.size == 0:
        return float("nan")
    if kind == "softmax":
        onehot = np.zeros_like(p)
        onehot[np.arange(p.shape[0]), y] = 1.0
        return float(np.mean(((p - onehot) ** 2).sum(axis=1)))
    return float(np.mean((p - y) ** 2))


# ---------------------------------------------------------------------------------------- fitting
def _golden_min(f: Callable[[float], float], a: float, b: float, tol: float) -> float:
    """Minimizer of a unimodal ``f`` on [a, b] by golden-section search (deterministic)."""
    c, d = b - _INVPHI * (b - a), a + _INVPHI * (b - a)
    fc, fd = f(c), f(d)
    while b - a > tol:
        if fc <= fd:
            b, d, fd = d, c, fc
            c = b - _INVPHI * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + _INVPHI * (b - a)
            fd = f(d)
    return 0.5 * (a + b)


def fit_temperature(logits: np.ndarray | Tensor, labels: np.ndarray | Tensor, kind: str,
                    bounds: tuple[float, float] = T_BOUNDS, tol: float = 1e-6, task: str = "") -> float:
    """Temperature T minimizing the mean NLL of ``logits / T`` on the labelled samples.

    The NLL of ``logits / T`` is convex in 1 / T, hence unimodal in log T; a golden-section
    search over log T in ``bounds`` (to ``tol`` in log T) finds the minimizer deterministically; the
    two bounds themselves are candidates too, so a T at a bound means the optimum lies at or beyond it
    (e.g. a separable validation set drives T to the lower bound).

    Args:
        logits: softmax: (n, Q); sigmoid: (n,) (equal leading axes are pooled).
        labels: (n,) class ids / 0-1, < 0 ignored.
        kind: ``"softmax"`` or ``"sigmoid"``.
        bounds: (T_min, T_max), 0 < T_min < T_max.
        tol: tolerance on log T.
        task: name used in error messages.

    Returns:
        T as a float; exactly 1.0 when no sample is labelled (nothing to fit).
    """
    lo, hi = float(bounds[0]), float(bounds[1])
    if not (0 < lo < hi and math.isfinite(hi)):
        raise ValueError(f"fit_temperature{_what(task)}: bounds must satisfy 0 < T_min < T_max < inf, got {bounds}")
    z, y = _prepare(logits, labels, kind, "fit_temperature", task)
    if y.size == 0:
        return 1.0

    def loss(log_t: float) -> float:
        return _nll_logits(z / math.exp(log_t), y, kind)

    a, b = math.log(lo), math.log(hi)
    cands = [_golden_min(loss, a, b, tol), a, b]
    i = int(np.argmin([loss(c) for c in cands]))  # first minimum: the interior solution wins ties
    return float(min(max(math.exp(cands[0]), lo), hi)) if i == 0 else (lo if i == 1 else hi)


# ---------------------------------------------------------------------------------------- modules
def _classification_tasks(module: nn.Module) -> tuple[str, ...]:
    names = tuple(getattr(module, "task_names", ()))
    return tuple(t for t in names if TASK_KINDS.get(t) in KINDS)


@torch.no_grad()
def raw_logits(module: nn.Module, source: Source, n: int, batch_size: int = 256,
               device: torch.device | str = "cpu") -> dict[str, np.ndarray]:
    """Uncalibrated logits (temperatures temporarily 1) of every classification task for rows 0..n-1.

    Works for any readout with ``task_names`` and ``forward(a, b) -> outputs``; a module without
    ``temperatures()`` / ``set_temperatures()`` is taken to output raw logits already. The module's
    temperatures are restored afterwards (also on error).

    Returns:
        task -> float32 logits: ``phase`` (n, 2, 6), ``contact`` (n, 2), ``transition`` (n, 2, H),
        ``wrist`` (n, 4) for the module's classification tasks.
    """
    if batch_size <= 0:
        raise ValueError(f"raw_logits: batch_size must be positive, got {batch_size}")
    tasks = _classification_tasks(module)
    dev = torch.device(device)
    module.to(dev).eval()
    has_t = hasattr(module, "temperatures") and hasattr(module, "set_temperatures")
    saved = module.temperatures() if has_t else {}
    parts: dict[str, list[np.ndarray]] = {t: [] for t in tasks}
    try:
        if has_t:
            module.set_temperatures({t: 1.0 for t in saved})
        for i in range(0, int(n), batch_size):
            rows = np.arange(i, min(int(n), i + batch_size))
            a, b = source(rows)
            out = module(a.to(dev), b.to(dev))
            for t in tasks:
                parts[t].append(out[t].float().cpu().numpy())
    finally:
        if has_t:
            module.set_temperatures(saved)
    if int(n) <= 0:  # no rows: empty arrays of the right per-sample shape where the module says it
        shape = getattr(module, "output_shape", lambda _t: ())
        return {t: np.zeros((0, *shape(t)), np.float32) for t in tasks}
    return {t: np.concatenate(v) for t, v in parts.items()}


def _task_labels(labels: Mapping[str, np.ndarray], task: str, scores: np.ndarray, kind: str, fn: str) -> np.ndarray:
    if task not in labels:
        raise ValueError(f"{fn}: no labels for task {task!r} (have {', '.join(sorted(labels)) or 'none'})")
    y = np.asarray(labels[task])
    want = scores.shape[:-1] if kind == "softmax" else scores.shape
    if tuple(y.shape) != tuple(want):
        raise ValueError(f"{fn}: task {task!r}: labels have shape {tuple(y.shape)} but the outputs "
                         f"{tuple(scores.shape)} need labels of shape {tuple(want)}")
    return y


def calibrate(module: nn.Module, source: Source, labels: Mapping[str, np.ndarray], n: int,
              batch_size: int = 256, device: torch.device | str = "cpu", bins: int = 15,
              tasks: Sequence[str] | None = None, bounds: tuple[float, float] = T_BOUNDS) -> dict[str, dict]:
    """Fit one temperature per classification task on rows 0..n-1 and set them on ``module``.

    Args:
        module: a :class:`~biview_touch_ros.model.heads.ReadoutHeads` (anything with ``task_names``,
            ``temperatures()`` and ``set_temperatures()``).
        source: rows -> the module's two inputs (validation rows, row-aligned with ``labels``).
        labels: validation labels (-1 = missing): ``phase`` (n, 2), ``contact`` (n, 2),
            ``transition`` (n, 2, H), ``wrist`` (n,).
        n: number of rows.
        tasks: the classification tasks to calibrate (default: all of the module's); others keep
            their temperature.

    Returns:
        task -> ``{"temperature", "nll_before", "nll_after", "ece_before", "ece_after", "n",
        "fitted", "at_bound"}``: before = T 1 (raw logits), after = the fitted T, on these rows;
        ``n`` labelled entries (both hands / all horizons pooled); ``fitted`` False (and T = 1,
        metrics NaN) when nothing is labelled; ``at_bound`` True when T hit a search bound.
    """
    if not (hasattr(module, "temperatures") and hasattr(module, "set_temperatures")):
        raise ValueError(f"calibrate: {type(module).__name__} has no temperatures to set (expected ReadoutHeads)")
    own = _classification_tasks(module)
    chosen = own if tasks is None else tuple(tasks)
    bad = [t for t in chosen if t not in own]
    if bad:
        raise ValueError(f"calibrate: task(s) {bad} are not classification tasks of this module ({', '.join(own)})")
    logits = raw_logits(module, source, n, batch_size=batch_size, device=device)
    result: dict[str, dict] = {}
    fitted: dict[str, float] = {}
    for t in chosen:
        kind = TASK_KINDS[t]
        z = logits[t]
        y = _task_labels(labels, t, z, kind, "calibrate")
        zf, yf = _prepare(z, y, kind, "calibrate", t)
        if yf.size == 0:
            result[t] = {"temperature": 1.0, "nll_before": float("nan"), "nll_after": float("nan"),
                         "ece_before": float("nan"), "ece_after": float("nan"), "n": 0, "fitted": False,
                         "at_bound": False}
            fitted[t] = 1.0
            continue
        # the value the module stores (a float32 buffer), so the report matches the exported T exactly
        temp = float(np.float32(fit_temperature(zf, yf, kind, bounds=bounds, task=t)))
        before, after = _probs_from_logits(zf, kind), _probs_from_logits(zf / temp, kind)
        result[t] = {
            "temperature": temp,
            "nll_before": _nll_logits(zf, yf, kind),
            "nll_after": _nll_logits(zf / temp, yf, kind),
            "ece_before": expected_calibration_error(before, yf, kind, bins=bins, task=t),
            "ece_after": expected_calibration_error(after, yf, kind, bins=bins, task=t),
            "n": int(yf.size),
            "fitted": True,
            "at_bound": any(math.isclose(temp, float(x), rel_tol=1e-6) for x in bounds),
        }
        fitted[t] = temp
    module.set_temperatures(fitted)
    return result


def calibration_metrics(probs: Mapping[str, np.ndarray], labels: Mapping[str, np.ndarray],
                        bins: int = 15) -> dict[str, dict]:
    """Per classification task ``{"ece", "nll", "brier", "n"}`` from probability outputs.

    Args:
        probs: task -> probabilities as :func:`~biview_touch_ros.train.fit.predict_module` returns
            them (``force`` and other non-classification outputs are skipped).
        labels: task -> labels (-1 = missing), row-aligned; a task without labels is skipped.
        bins: ECE bins.

    Both hands (and all horizons of ``transition``) are pooled; metrics are NaN and ``n`` 0 when
    nothing is labelled. Compare temperatures 1 (before) against the fitted ones (after) on test.
    """
    out: dict[str, dict] = {}
    for t, p in probs.items():
        kind = TASK_KINDS.get(t)
        if kind not in KINDS or t not in labels:
            continue
        p = np.asarray(p)
        y = _task_labels(labels, t, p, kind, "calibration_metrics")
        pf, yf = _prepare(p, y, kind, "calibration_metrics", t)
        out[t] = {
            "ece": expected_calibration_error(pf, yf, kind, bins=bins, task=t),
            "nll": nll(pf, yf, kind, task=t),
            "brier": brier(pf, yf, kind, task=t),
            "n": int(yf.size),
        }
    return out
