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
"""

from __future__ import annotations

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

__all__ = ["READOUTS", "PerHandReadout", "make_readout"]

READOUTS = ("bilateral", "per_hand")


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
        tasks = tuple(tasks)
        unknown = [t for t in tasks if t not in ALL_TASKS]
        if unknown or not tasks:
            raise ValueError(f"PerHandReadout: tasks must be a non-empty subset of {ALL_TASKS}, got {list(tasks)}")
        self._tasks = tasks
        self.d_d, self.num_patches, self.num_regions = cfg.d_d, int(num_patches), int(num_regions)
        self.horizons_ms = tuple(int(h) for h in cfg.heads.horizons_ms)
        self.token_dim = token_dim_for(cfg.d_d)
        n_tok = self.num_patches * self.num_regions
        budget = max(1, cfg.heads.param_budget // 2)
        self._out = {"phase": len(PHASE_CLASSES), "contact": 1, "transition": len(self.horizons_ms),
                     "wrist": len(WRIST_CLASSES), "force": 1}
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
            elif t in ("contact", "force"):
                y = torch.cat(ys, dim=1)  # (B, 2)
                out[t] = self.force_mean + self.force_std * y if t == "force" else y
            else:
                out[t] = torch.stack(ys, dim=1)  # (B, 2, n)
        return out


def make_readout(kind: str, cfg: ModelConfig, num_patches: int, num_regions: int,
                 tasks: Sequence[str] = ALL_TASKS, seed: int | None = None) -> nn.Module:
    """``bilateral`` -> ReadoutHeads, ``per_hand`` -> PerHandReadout."""
    if kind == "bilateral":
        return ReadoutHeads(cfg, num_patches, num_regions, tasks=tasks, seed=seed)
    if kind == "per_hand":
        return PerHandReadout(cfg, num_patches, num_regions, tasks=tasks, seed=seed)
    raise ValueError(f"unknown readout {kind!r}; choose from {', '.join(READOUTS)}")
