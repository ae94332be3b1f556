"""Readout protocols over frozen decoder tokens (seed Table "Frozen-feature downstream readout protocols").

* ``bilateral``: :class:`~biview_touch_ros.model.heads.ReadoutHeads` over the unpooled concatenation
  [R^L; R^R] (BiView-Touch, dense fusion, and the within-hand baseline's "bilateral concat").
* ``per_hand``: :class:`PerHandReadout`, separate heads H_L and H_R that each see only their own
  hand's tokens (the within-hand baseline's "per-hand head"). Per-hand tasks (phase, contact,
  transition, force) of hand h come from H_h alone; the bimanual wrist-motion label, which no single
  hand's head can see whole, is predicted by late fusion: the mean of H_L's and H_R's wrist logits.
  Each hand's head gets half of ``cfg.heads.param_budget`` per task, so the total readout capacity
  per task matches the bilateral head's.

Both return the same output dict (``phase`` (B, 2, 6), ``contact`` (B, 2), ``transition`` (B, 2, H),
``wrist`` (B, 4), ``force`` (B, 2) in newtons), so the probe trains and scores them identically.

Probe-only tasks (:data:`PROBE_ONLY_TASKS`): ``hidden_load`` (B, 2), per hand, the mean raw reading
of the target hand's hidden taxel-time cells (``data/hidden_load.py``). It exists only for the
probe and the evaluation: the shipped heads (``model/heads.py``, ``ALL_TASKS``), the exported
checkpoint, the Predictor and the node never see it. A ``bilateral`` readout with a probe-only task
is a :class:`BilateralProbeReadout` (a plain ``ReadoutHeads`` for the shipped tasks plus one
factorized head per probe-only task, same budget and token input); without one it is exactly the
``ReadoutHeads`` it always was. Regression tasks (:data:`REGRESSION_TASKS`) are fitted on
standardized targets: the output is ``<task>_mean + <task>_std * raw`` with two non-trained buffers
per task (``force_mean`` / ``force_std`` as before), set by :func:`set_regression_normalization`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from biview_touch_ros.model.config import ModelConfig
from biview_touch_ros.model.heads import (
    ALL_TASKS,
    PHASE_CLASSES,
    WRIST_CLASSES,
    FactorizedHead,
    ReadoutHeads,
    fill_force_normalization,
    solve_hidden_width,
    token_dim_for,
)

__all__ = ["PROBE_ONLY_TASKS", "PROBE_TASKS", "READOUTS", "REGRESSION_TASKS", "BilateralProbeReadout",
           "PerHandReadout", "make_readout", "probe_probabilities", "register_regression_buffers", "regression_valid",
           "set_regression_normalization", "shipped_tasks"]

READOUTS = ("bilateral", "per_hand")
#: tasks only the probe fits (never in the shipped / exported heads)
PROBE_ONLY_TASKS: tuple[str, ...] = ("hidden_load",)
#: every task a probe can fit: the shipped heads' tasks, then the probe-only ones
PROBE_TASKS: tuple[str, ...] = ALL_TASKS + PROBE_ONLY_TASKS
#: regression tasks (standardized fit, ``<task>_mean + <task>_std * raw`` outputs)
REGRESSION_TASKS: tuple[str, ...] = ("force", "hidden_load")


def shipped_tasks(tasks: Sequence[str]) -> tuple[str, ...]:
    """The tasks of ``tasks`` that the shipped heads know (``ALL_TASKS``), in order."""
    return tuple(t for t in tasks if t in ALL_TASKS)


def _check_tasks(tasks: Sequence[str], who: str) -> tuple[str, ...]:
    tasks = tuple(tasks)
    unknown = [t for t in tasks if t not in PROBE_TASKS]
    if unknown or not tasks or len(set(tasks)) != len(tasks):
        raise ValueError(f"{who}: tasks must be a non-empty distinct subset of {PROBE_TASKS}, got {list(tasks)}")
    return tasks


def regression_valid(y):
    """Labelled entries of a regression target (array or tensor): finite and not the -1 missing value."""
    if isinstance(y, Tensor):
        return torch.isfinite(y) & (y != -1)
    import numpy as np

    y = np.asarray(y, dtype=np.float64)
    return np.isfinite(y) & (y != -1)


def register_regression_buffers(module: nn.Module, tasks: Sequence[str]) -> None:
    """``<task>_mean`` (0) / ``<task>_std`` (1) buffers of the probe-only regression tasks in ``tasks``.

    (``force_mean`` / ``force_std`` are registered by every readout regardless of its tasks, as before.)
    """
    for t in tasks:
        if t in REGRESSION_TASKS and t != "force":
            module.register_buffer(f"{t}_mean", torch.zeros(()))
            module.register_buffer(f"{t}_std", torch.ones(()))


@torch.no_grad()
def set_regression_normalization(module: nn.Module, task: str, mean: float, std: float) -> None:
    """Regression output of ``task`` = ``mean + std * raw``: fit on (target - mean) / std.

    ``force`` goes through the module's ``set_force_normalization`` (the shipped path); a probe-only
    task fills the module's ``<task>_mean`` / ``<task>_std`` buffers.

    Raises:
        ValueError: not a regression task of the module, or a non-finite mean / std <= 0.
    """
    if task == "force":
        module.set_force_normalization(mean, std)
        return
    if task not in REGRESSION_TASKS or not hasattr(module, f"{task}_mean"):
        raise ValueError(f"set_regression_normalization: {task!r} is not a regression task of this readout")
    if not (math.isfinite(mean) and math.isfinite(std)) or std <= 0:
        raise ValueError(f"{task} normalization needs a finite mean and a finite std > 0, got {mean}, {std}")
    getattr(module, f"{task}_mean").fill_(float(mean))
    getattr(module, f"{task}_std").fill_(float(std))


def probe_probabilities(outputs: dict[str, Tensor]) -> dict[str, Tensor]:
    """``heads.probabilities`` for the shipped tasks; probe-only regression outputs pass through unchanged."""
    from biview_touch_ros.model.heads import probabilities

    probs = probabilities({t: y for t, y in outputs.items() if t not in PROBE_ONLY_TASKS})
    return {t: probs[t] if t in probs else outputs[t] for t in outputs}


def _rescale(module: nn.Module, task: str, y: Tensor) -> Tensor:
    """raw -> target units for a regression task (identity otherwise)."""
    if task in REGRESSION_TASKS:
        return getattr(module, f"{task}_mean") + getattr(module, f"{task}_std") * y
    return y


class PerHandReadout(nn.Module):
    """Two per-hand factorized heads per task over (B, P, K, d_d) tokens of one hand each.

    Args:
        cfg: model config (``d_d``, ``heads.param_budget``, ``heads.horizons_ms``).
        num_patches, num_regions: P, K.
        tasks: subset of ``ALL_TASKS``.
        seed: head initialisation seed (global RNG untouched), or None.
    """

    def __init__(self, cfg: ModelConfig, num_patches: int, num_regions: int, tasks: Sequence[str] = ALL_TASKS,
                 seed: int | None = None) -> None:
        super().__init__()
        tasks = _check_tasks(tasks, "PerHandReadout")
        self._tasks = tasks
        self.d_d, self.num_patches, self.num_regions = cfg.d_d, int(num_patches), int(num_regions)
        self.horizons_ms = tuple(int(h) for h in cfg.heads.horizons_ms)
        self.token_dim = token_dim_for(cfg.d_d)
        n_tok = self.num_patches * self.num_regions
        budget = max(1, cfg.heads.param_budget // 2)
        self._out = {"phase": len(PHASE_CLASSES), "contact": 1, "transition": len(self.horizons_ms),
                     "wrist": len(WRIST_CLASSES), "force": 1, "hidden_load": 1}
        with torch.random.fork_rng(devices=[], enabled=seed is not None):
            if seed is not None:
                torch.manual_seed(int(seed))
            self.heads = nn.ModuleDict({
                f"{t}_{hand}": FactorizedHead(
                    self.d_d, n_tok, self.token_dim,
                    solve_hidden_width(budget, self.d_d, self.token_dim, n_tok, self._out[t], t), self._out[t])
                for t in tasks for hand in ("left", "right")
            })
        self.register_buffer("force_mean", torch.zeros(()))
        self.register_buffer("force_std", torch.ones(()))
        register_regression_buffers(self, tasks)

    @property
    def task_names(self) -> tuple[str, ...]:
        """Tasks in output order."""
        return self._tasks

    def param_counts(self) -> dict[str, int]:
        """Trainable parameters per task (both hands' heads together)."""
        return {t: sum(p.numel() for h in ("left", "right") for p in self.heads[f"{t}_{h}"].parameters())
                for t in self._tasks}

    @torch.no_grad()
    def set_force_normalization(self, mean: float, std: float) -> None:
        """Force output = ``mean + std * raw`` (newtons)."""
        fill_force_normalization(self, mean, std)

    def forward(self, r_l: Tensor, r_r: Tensor) -> dict[str, Tensor]:
        """Per-hand readout: r_l, r_r (B, P, K, d_d) -> task outputs (see module docstring)."""
        toks = {"left": r_l.flatten(1, 2), "right": r_r.flatten(1, 2)}
        out: dict[str, Tensor] = {}
        for t in self._tasks:
            ys = [self.heads[f"{t}_{h}"](toks[h]) for h in ("left", "right")]
            if t == "wrist":
                out[t] = 0.5 * (ys[0] + ys[1])
            elif t in ("contact", *REGRESSION_TASKS):
                out[t] = _rescale(self, t, torch.cat(ys, dim=1))  # (B, 2)
            else:
                out[t] = torch.stack(ys, dim=1)  # (B, 2, n)
        return out


class BilateralProbeReadout(nn.Module):
    """The ``bilateral`` readout when probe-only tasks are asked for.

    ``shipped``: a :class:`ReadoutHeads` over the shipped tasks of ``tasks`` (None if there are none);
    ``probe``: one :class:`FactorizedHead` per probe-only task over the same N = 2 P K unpooled
    tokens, sized to the same ``cfg.heads.param_budget`` per task, with (2,) per-hand outputs.
    Outputs are merged in ``tasks`` order. ``seed`` initialises the shipped heads as ReadoutHeads
    would and the probe heads from ``seed + 1`` (global RNG untouched).
    """

    def __init__(self, cfg: ModelConfig, num_patches: int, num_regions: int, tasks: Sequence[str],
                 seed: int | None = None) -> None:
        super().__init__()
        self._tasks = _check_tasks(tasks, "BilateralProbeReadout")
        own = shipped_tasks(self._tasks)
        self.shipped = ReadoutHeads(cfg, num_patches, num_regions, tasks=own, seed=seed) if own else None
        self.num_patches, self.num_regions, self.d_d = int(num_patches), int(num_regions), int(cfg.d_d)
        self.token_dim = token_dim_for(cfg.d_d)
        n_tok = 2 * self.num_patches * self.num_regions
        extra = [t for t in self._tasks if t not in ALL_TASKS]
        with torch.random.fork_rng(devices=[], enabled=seed is not None):
            if seed is not None:
                torch.manual_seed(int(seed) + 1)
            self.probe = nn.ModuleDict({
                t: FactorizedHead(self.d_d, n_tok, self.token_dim,
                                  solve_hidden_width(cfg.heads.param_budget, self.d_d, self.token_dim, n_tok, 2, t), 2)
                for t in extra})
        register_regression_buffers(self, extra)

    @property
    def task_names(self) -> tuple[str, ...]:
        """Tasks in output order."""
        return self._tasks

    def param_counts(self) -> dict[str, int]:
        """Trainable parameters per task."""
        counts = self.shipped.param_counts() if self.shipped is not None else {}
        counts.update({t: sum(p.numel() for p in h.parameters()) for t, h in self.probe.items()})
        return {t: counts[t] for t in self._tasks}

    @torch.no_grad()
    def set_force_normalization(self, mean: float, std: float) -> None:
        """Force output = ``mean + std * raw`` (newtons), in the shipped heads (no-op without them)."""
        if self.shipped is not None:
            self.shipped.set_force_normalization(mean, std)

    def forward(self, r_lr: Tensor, r_rl: Tensor) -> dict[str, Tensor]:
        """(B, P, K, d_d) x 2 -> task outputs (``hidden_load`` (B, 2) in raw reading units)."""
        got = self.shipped(r_lr, r_rl) if self.shipped is not None else {}
        if self.probe:
            tokens = torch.stack((r_lr, r_rl), dim=1).flatten(1, 3)  # (B, 2*P*K, d_d)
            for t, head in self.probe.items():
                got[t] = _rescale(self, t, head(tokens))
        return {t: got[t] for t in self._tasks}


def make_readout(kind: str, cfg: ModelConfig, num_patches: int, num_regions: int,
                 tasks: Sequence[str] = ALL_TASKS, seed: int | None = None) -> nn.Module:
    """``bilateral`` -> ReadoutHeads (BilateralProbeReadout with probe-only tasks), ``per_hand`` -> PerHandReadout."""
    if kind == "bilateral":
        if any(t in PROBE_ONLY_TASKS for t in tasks):
            return BilateralProbeReadout(cfg, num_patches, num_regions, tasks, seed)
        return ReadoutHeads(cfg, num_patches, num_regions, tasks=tasks, seed=seed)
    if kind == "per_hand":
        return PerHandReadout(cfg, num_patches, num_regions, tasks=tasks, seed=seed)
    raise ValueError(f"unknown readout {kind!r}; choose from {', '.join(READOUTS)}")
