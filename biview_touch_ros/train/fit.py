"""Supervised fitting shared by frozen readout heads and raw-input baselines.

A *source* maps a batch of row numbers to the module's inputs: for frozen heads the cached
features ``(r_lr, r_rl)``; for baselines the normalized raw windows ``(left_n, right_n)``. Labels
come stacked per hand as in :class:`~biview_touch_ros.train.cachedata.CacheView`.

Multi-task loss (missing labels, -1, are skipped everywhere):

* ``phase``: cross-entropy over the 6 classes per hand; ``wrist``: cross-entropy over the 4 classes;
  with ``class_weighting: balanced`` each class is weighted n / (Q_present * n_c) on the training
  subset (capped), the usual remedy for imbalanced classes when the metric is balanced accuracy.
* ``contact`` and ``transition``: binary cross-entropy with logits, balanced positive weight
  n_neg / n_pos (capped) per hand-pooled target / per horizon.
* ``force`` and the probe-only ``hidden_load`` (``train/readouts.py`` ``REGRESSION_TASKS``): mean
  squared error of the standardized prediction (the head predicts target units as ``mean + std * raw``;
  mean / std are the training subset's target statistics, set on the module before training). A
  regression label is missing where it is -1 or NaN (``hidden_load`` of the non-target hand).

Every term is a mean over its labelled entries; the total is the weighted sum over tasks with at
least one labelled entry in the batch.

Early stopping: with a validation set (sessions carved from the *labelled* budget, never from an
evaluation split), the validation loss (the same multi-task loss, class weights of the training
subset) is computed every ``eval_every`` steps; training stops after ``patience`` evaluations
without improvement (relative ``min_delta``) or at ``max_steps``, and the module is restored to
its best evaluation. :func:`fit_with_lr_choice` fits once per learning rate of a grid and keeps
the one with the lowest best validation loss.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from biview_touch_ros.core.vocab import PHASE_CLASSES, WRIST_CLASSES
from biview_touch_ros.train.readouts import (
    REGRESSION_TASKS,
    probe_probabilities,
    regression_valid,
    set_regression_normalization,
)

__all__ = ["FitSettings", "TaskLoss", "fit_module", "fit_with_lr_choice", "predict_module"]

Source = Callable[[np.ndarray], tuple[Tensor, Tensor]]


@dataclass(frozen=True)
class FitSettings:
    """Optimization settings of one supervised fit (from ``config/probe.yaml``)."""

    max_steps: int
    batch_size: int
    lr: float
    weight_decay: float
    class_weighting: str
    class_weight_cap: float
    loss_weights: Mapping[str, float]
    eval_every: int = 25
    patience: int = 4
    min_delta: float = 1e-3

    def with_lr(self, lr: float) -> FitSettings:
        """A copy with another learning rate."""
        return replace(self, lr=float(lr))


def _class_weights(y: np.ndarray, num_classes: int, cap: float) -> Tensor:
    y = y[y >= 0].astype(np.int64)
    counts = np.bincount(y, minlength=num_classes).astype(np.float64)
    present = counts > 0
    w = np.ones(num_classes)
    if present.any():
        w[present] = y.size / (present.sum() * counts[present])
    return torch.tensor(np.minimum(w, cap), dtype=torch.float32)


def _pos_weight(y: np.ndarray, cap: float) -> float:
    y = y[y >= 0]
    pos = float((y == 1).sum())
    neg = float((y == 0).sum())
    if pos == 0 or neg == 0:
        return 1.0
    return float(min(neg / pos, cap))


class TaskLoss:
    """Multi-task loss with class weights and force standardization fitted on a training subset.

    Args:
        labels: training-subset labels (``phase`` (n, 2), ``contact`` (n, 2), ``transition``
            (n, 2, H), ``wrist`` (n,), ``force`` (n, 2), and ``hidden_load`` (n, 2) when trained).
        tasks: the tasks to train.
        settings: fit settings (weighting, cap, per-task loss weights).
    """

    def __init__(self, labels: Mapping[str, np.ndarray], tasks: Sequence[str], settings: FitSettings) -> None:
        self.tasks = tuple(tasks)
        self.weights = {t: float(settings.loss_weights.get(t, 1.0)) for t in self.tasks}
        balanced = settings.class_weighting == "balanced"
        cap = settings.class_weight_cap
        self.phase_w = _class_weights(labels["phase"], len(PHASE_CLASSES), cap) if balanced else None
        self.wrist_w = _class_weights(labels["wrist"], len(WRIST_CLASSES), cap) if balanced else None
        self.contact_pw = _pos_weight(labels["contact"], cap) if balanced else 1.0
        H = labels["transition"].shape[-1]
        self.transition_pw = (torch.tensor([_pos_weight(labels["transition"][..., j], cap) for j in range(H)])
                              if balanced else torch.ones(H))
        #: regression task -> (mean, std) of its labelled training targets (the standardization)
        self.regression_stats: dict[str, tuple[float, float]] = {}
        for t in REGRESSION_TASKS:
            if t != "force" and t not in self.tasks:
                continue
            if t not in labels:
                if t in self.tasks:
                    raise ValueError(f"TaskLoss: task {t!r} is trained but the labels have no {t!r} entry")
                continue
            y = np.asarray(labels[t])  # its own dtype: force statistics exactly as before
            f = y[regression_valid(y)]
            self.regression_stats[t] = (float(f.mean()) if f.size else 0.0,
                                        float(f.std()) if f.size > 1 and f.std() > 0 else 1.0)
        self.force_mean, self.force_std = self.regression_stats.get("force", (0.0, 1.0))

    def __call__(self, out: Mapping[str, Tensor], lab: Mapping[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        """(total loss, per-task values) for one batch."""
        terms: dict[str, Tensor] = {}
        if "phase" in self.tasks:
            y = lab["phase"].reshape(-1)
            if (y >= 0).any():
                w = None if self.phase_w is None else self.phase_w.to(out["phase"].device)
                terms["phase"] = F.cross_entropy(out["phase"].reshape(-1, len(PHASE_CLASSES)).float(), y,
                                                 weight=w, ignore_index=-1)
        if "wrist" in self.tasks:
            y = lab["wrist"]
            if (y >= 0).any():
                w = None if self.wrist_w is None else self.wrist_w.to(out["wrist"].device)
                terms["wrist"] = F.cross_entropy(out["wrist"].float(), y, weight=w, ignore_index=-1)
        if "contact" in self.tasks:
            terms.update(_masked_bce("contact", out["contact"], lab["contact"],
                                     torch.tensor(self.contact_pw)))
        if "transition" in self.tasks:
            terms.update(_masked_bce("transition", out["transition"], lab["transition"],
                                     self.transition_pw.to(out["transition"].device)))
        for t in REGRESSION_TASKS:
            if t in self.tasks:
                y = lab[t].float()
                ok = regression_valid(y)
                if ok.any():
                    y = torch.where(ok, y, torch.zeros_like(y))
                    terms[t] = (((out[t].float() - y) / self.regression_stats[t][1])[ok] ** 2).mean()
        if not terms:
            zero = next(iter(out.values())).sum() * 0.0
            return zero, {}
        total = sum(self.weights[k] * v for k, v in terms.items())
        return total, {k: float(v.detach()) for k, v in terms.items()}


def _masked_bce(name: str, logits: Tensor, y: Tensor, pos_weight: Tensor) -> dict[str, Tensor]:
    ok = y >= 0
    if not ok.any():
        return {}
    loss = F.binary_cross_entropy_with_logits(logits.float(), y.clamp(min=0).float(), reduction="none",
                                              pos_weight=pos_weight.to(logits.device))
    return {name: loss[ok].mean()}


def _label_batch(labels: Mapping[str, np.ndarray], rows: np.ndarray, device: torch.device) -> dict[str, Tensor]:
    return {k: torch.from_numpy(np.ascontiguousarray(v[rows])).to(device) for k, v in labels.items()}


@torch.no_grad()
def validation_loss(module: nn.Module, source: Source, labels: Mapping[str, np.ndarray], loss_fn: TaskLoss,
                    batch_size: int = 256, device: torch.device | str = "cpu") -> float:
    """Mean multi-task loss of ``module`` over every row of ``labels`` (batch-size-weighted)."""
    dev = torch.device(device)
    n = int(labels["wrist"].shape[0])
    total, count = 0.0, 0
    module.eval()
    for i in range(0, n, batch_size):
        rows = np.arange(i, min(n, i + batch_size))
        a, b = source(rows)
        loss, terms = loss_fn(module(a.to(dev), b.to(dev)), _label_batch(labels, rows, dev))
        if terms:
            total += float(loss) * rows.size
            count += rows.size
    return total / count if count else float("nan")


def fit_module(module: nn.Module, source: Source, labels: Mapping[str, np.ndarray], tasks: Sequence[str],
               settings: FitSettings, seed: int, device: torch.device | str = "cpu",
               val: tuple[Source, Mapping[str, np.ndarray]] | None = None) -> dict:
    """Train ``module`` on all rows of ``labels`` with AdamW, early-stopped on ``val``.

    Args:
        module: a readout (``forward(a, b) -> outputs``) with ``set_force_normalization``.
        source: rows (b,) -> the module's two inputs.
        labels: training labels, row-aligned with ``source``.
        tasks: tasks to train.
        settings: optimization settings (``max_steps``, ``eval_every``, ``patience``, ...).
        seed: batch-order seed (the module's initialisation has its own seed).
        val: (source, labels) of the validation rows; None trains exactly ``max_steps`` steps.

    Returns:
        ``{"seconds", "final_loss", "final_terms", "rows", "steps", "best_step", "best_val_loss",
        "stopped", "val_curve"}``; ``stopped`` is ``"patience"``, ``"max_steps"`` or ``"no_val"``.
    """
    dev = torch.device(device)
    n = int(labels["wrist"].shape[0])
    if n == 0:
        raise ValueError("fit_module: the training subset is empty (no labelled windows in the budget sessions)")
    loss_fn = TaskLoss(labels, tasks, settings)
    if hasattr(module, "set_force_normalization"):
        module.set_force_normalization(loss_fn.force_mean, loss_fn.force_std)
    for t, (mean, std) in loss_fn.regression_stats.items():
        if t != "force" and t in loss_fn.tasks:
            set_regression_normalization(module, t, mean, std)
    module.to(dev).train()
    opt = torch.optim.AdamW([p for p in module.parameters() if p.requires_grad], lr=settings.lr,
                            weight_decay=settings.weight_decay)
    rng = np.random.default_rng(seed)
    order = rng.permutation(n)
    pos = 0
    t0 = time.perf_counter()
    last, terms = float("nan"), {}
    use_val = val is not None and int(val[1]["wrist"].shape[0]) > 0
    best, best_step, best_state, bad = float("inf"), 0, None, 0
    curve: list[tuple[int, float]] = []
    stopped = "max_steps" if use_val else "no_val"
    step = 0
    for step in range(1, settings.max_steps + 1):
        if pos + settings.batch_size > n:
            order, pos = rng.permutation(n), 0
        rows = np.sort(order[pos:pos + settings.batch_size])
        pos += settings.batch_size
        a, b = source(rows)
        out = module(a.to(dev), b.to(dev))
        loss, terms = loss_fn(out, _label_batch(labels, rows, dev))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        last = float(loss.detach())
        if use_val and (step % settings.eval_every == 0 or step == settings.max_steps):
            v = validation_loss(module, val[0], val[1], loss_fn, device=dev)
            module.train()
            curve.append((step, round(v, 6)))
            if np.isfinite(v) and v < best - settings.min_delta * abs(best if np.isfinite(best) else v):
                best, best_step, bad = v, step, 0
                best_state = {k: t.detach().clone() for k, t in module.state_dict().items()}
            else:
                bad += 1
                if bad >= settings.patience:
                    stopped = "patience"
                    break
    if best_state is not None:
        module.load_state_dict(best_state)
    module.eval()
    return {"seconds": time.perf_counter() - t0, "final_loss": last, "final_terms": terms, "rows": n,
            "steps": step, "best_step": best_step if use_val else step,
            "best_val_loss": best if use_val and np.isfinite(best) else None, "stopped": stopped,
            "val_curve": curve}


def fit_with_lr_choice(build: Callable[[], nn.Module], source: Source, labels: Mapping[str, np.ndarray],
                       tasks: Sequence[str], settings: FitSettings, lr_grid: Sequence[float], seed: int,
                       val: tuple[Source, Mapping[str, np.ndarray]] | None,
                       device: torch.device | str = "cpu") -> tuple[nn.Module, dict]:
    """Fit a fresh ``build()`` per learning rate of ``lr_grid``; keep the lowest best validation loss.

    Without validation rows the first learning rate of the grid is used (nothing to choose on).

    Returns:
        (the chosen fitted module, its :func:`fit_module` info plus ``lr`` and ``lr_candidates``
        {lr: best validation loss}).
    """
    grid = [float(x) for x in lr_grid] or [settings.lr]
    has_val = val is not None and int(val[1]["wrist"].shape[0]) > 0
    if not has_val:
        grid = grid[:1]
    fits, cands = [], {}
    for lr in grid:
        mod = build()
        info = fit_module(mod, source, labels, tasks, settings.with_lr(lr), seed, device, val)
        cands[f"{lr:g}"] = info["best_val_loss"]
        fits.append((info["best_val_loss"] if info["best_val_loss"] is not None else math.inf, len(fits), mod,
                     {**info, "lr": lr}))
    _, _, best_mod, best_info = min(fits, key=lambda f: f[:2])  # lowest loss; ties: the earlier lr
    best_info["lr_candidates"] = cands
    return best_mod, best_info


@torch.no_grad()
def predict_module(module: nn.Module, source: Source, n: int, batch_size: int = 256,
                   device: torch.device | str = "cpu") -> dict[str, np.ndarray]:
    """Probabilities (and force in newtons) for rows 0..n-1 of ``source``.

    Returns:
        task -> (n, ...) float32: ``phase`` (n, 2, 6), ``contact`` (n, 2), ``transition`` (n, 2, H),
        ``wrist`` (n, 4), ``force`` (n, 2), ``hidden_load`` (n, 2) for the module's tasks.
    """
    dev = torch.device(device)
    module.to(dev).eval()
    parts: dict[str, list[np.ndarray]] = {}
    for i in range(0, n, batch_size):
        rows = np.arange(i, min(n, i + batch_size))
        a, b = source(rows)
        probs = probe_probabilities(module(a.to(dev), b.to(dev)))
        for k, v in probs.items():
            parts.setdefault(k, []).append(v.float().cpu().numpy())
    return {k: np.concatenate(v) for k, v in parts.items()}
