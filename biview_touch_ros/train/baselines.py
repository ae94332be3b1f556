"""Supervised baselines trained end to end from raw (normalized) tactile windows.

Both take ``left_n, right_n`` (B, T, C) normalized windows and return the same output dict as the
readout heads (``phase`` (B, 2, 6), ``contact`` (B, 2), ``transition`` (B, 2, H), ``wrist`` (B, 4),
``force`` (B, 2) in newtons; the probe-only ``hidden_load`` (B, 2) in raw reading units, see
``train/readouts.py``), so the probe trains and scores them with the same code and on the same
label subsets.

* :class:`RawMLP` (the seed's "capacity-matched raw MLP"): one network per task, each sized to the
  readout heads' per-task budget (``cfg.heads.param_budget``). The raw window is reduced to the
  backbone's token grid without learning: the mean of each taxel over each temporal patch of
  ``patch_len`` frames, (B, 2, P, C). Then per task: a shared per-(hand, patch) Linear(C -> h) + GELU,
  flatten (2 P h), Linear(-> m) + GELU, Linear(-> outputs); m is solved from the budget.
* :class:`DualBranchCNN` (the seed's "raw dual-branch CNN", after Luo et al. 2024): one 1-D
  convolutional branch per hand over time with the C taxels as input channels (three conv layers,
  the last two with stride 2), mean + max pooling over time, concatenation of both hands, a fusion
  MLP and one linear output layer per task (shared trunk). Its width comes from ``config/probe.yaml``;
  it is several times larger than the heads, as in the seed (1.6 M vs 193 K).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from biview_touch_ros.core.vocab import PHASE_CLASSES, WRIST_CLASSES
from biview_touch_ros.model.config import ModelConfig
from biview_touch_ros.model.heads import ALL_TASKS, fill_force_normalization
from biview_touch_ros.train.readouts import REGRESSION_TASKS, _check_tasks, _rescale, register_regression_buffers

__all__ = ["BASELINES", "DualBranchCNN", "RawMLP", "build_baseline", "task_output_shapes"]

BASELINES = ("raw_mlp", "dual_cnn")


def task_output_shapes(horizons: int) -> dict[str, tuple[int, ...]]:
    """Per-sample output shape of every task (hand axis first for per-hand tasks)."""
    return {"phase": (2, len(PHASE_CLASSES)), "contact": (2,), "transition": (2, horizons),
            "wrist": (len(WRIST_CLASSES),), "force": (2,), "hidden_load": (2,)}


class _ForceScale(nn.Module):
    """Force outputs in newtons: ``mean + std * raw`` with two non-trained buffers (the same for the
    probe-only regression tasks of ``tasks``, ``train/readouts.py``)."""

    def __init__(self, tasks: Sequence[str] = ()) -> None:
        super().__init__()
        self.register_buffer("force_mean", torch.zeros(()))
        self.register_buffer("force_std", torch.ones(()))
        register_regression_buffers(self, tasks)

    @torch.no_grad()
    def set_force_normalization(self, mean: float, std: float) -> None:
        """Fit on (target - mean) / std while predicting newtons."""
        fill_force_normalization(self, mean, std)

    def scale(self, y: Tensor, task: str = "force") -> Tensor:
        """raw -> newtons (or the units of regression task ``task``)."""
        return _rescale(self, task, y)


def _check_pair(left_n: Tensor, right_n: Tensor, window: int, taxels: int, who: str) -> None:
    for name, x in (("left", left_n), ("right", right_n)):
        if x.dim() != 3 or tuple(x.shape[1:]) != (window, taxels):
            raise ValueError(f"{who}: {name} must be (B, T={window}, C={taxels}), got {tuple(x.shape)}")
    if left_n.shape[0] != right_n.shape[0]:
        raise ValueError(f"{who}: left has batch {left_n.shape[0]} but right has {right_n.shape[0]}")


class RawMLP(_ForceScale):
    """Capacity-matched raw-input MLP, one per task (see module docstring).

    Args:
        cfg: model config (window T, patch_len, heads budget and horizons).
        num_taxels: C.
        token_dim: h, per-(hand, patch) projection width.
        tasks: subset of ``ALL_TASKS``.
        seed: initialisation seed (global RNG untouched) or None.
    """

    def __init__(self, cfg: ModelConfig, num_taxels: int, token_dim: int, tasks: Sequence[str] = ALL_TASKS,
                 seed: int | None = None) -> None:
        tasks = _check_tasks(tasks, "RawMLP")
        super().__init__(tasks)
        self.window, self.patch_len, self.num_taxels = cfg.window, cfg.patch_len, int(num_taxels)
        self.num_patches = cfg.num_patches
        self._tasks = tasks
        self._shapes = task_output_shapes(len(cfg.heads.horizons_ms))
        budget, C, h = cfg.heads.param_budget, self.num_taxels, int(token_dim)
        if h < 1:
            raise ValueError(f"RawMLP: token_dim must be >= 1, got {token_dim}")
        n_in = 2 * self.num_patches * h
        self.hidden_widths: dict[str, int] = {}
        with torch.random.fork_rng(devices=[], enabled=seed is not None):
            if seed is not None:
                torch.manual_seed(int(seed))
            nets = {}
            for t in self._tasks:
                out = math.prod(self._shapes[t])
                m = round((budget - C * h - h - out) / (n_in + 1 + out))
                if m < 1:
                    raise ValueError(f"RawMLP: param_budget={budget} cannot fit task {t!r} with token_dim={h}"
                                     f" (the first layer alone has {C * h + h} parameters)")
                self.hidden_widths[t] = int(m)
                nets[t] = nn.ModuleDict({
                    "token": nn.Linear(C, h),
                    "hidden": nn.Linear(n_in, m),
                    "out": nn.Linear(m, out),
                })
            self.nets = nn.ModuleDict(nets)
        self.act = nn.GELU()

    @property
    def task_names(self) -> tuple[str, ...]:
        """Tasks in output order."""
        return self._tasks

    def param_counts(self) -> dict[str, int]:
        """Trainable parameters per task network."""
        return {t: sum(p.numel() for p in self.nets[t].parameters()) for t in self._tasks}

    def forward(self, left_n: Tensor, right_n: Tensor) -> dict[str, Tensor]:
        """left_n, right_n (B, T, C) normalized -> task outputs."""
        _check_pair(left_n, right_n, self.window, self.num_taxels, "RawMLP")
        B = left_n.shape[0]
        x = torch.stack([left_n, right_n], dim=1)  # (B, 2, T, C)
        x = x.view(B, 2, self.num_patches, self.patch_len, self.num_taxels).mean(dim=3)  # (B, 2, P, C)
        out: dict[str, Tensor] = {}
        for t in self._tasks:
            net = self.nets[t]
            h = self.act(net["token"](x)).flatten(1)
            y = net["out"](self.act(net["hidden"](h))).view(B, *self._shapes[t])
            out[t] = self.scale(y, t) if t in REGRESSION_TASKS else y
        return out


class _Branch(nn.Module):
    """(B, T, C) -> (B, 2 * c2): three Conv1d layers over time, mean + max pooling."""

    def __init__(self, taxels: int, c1: int, c2: int, kernel: int) -> None:
        super().__init__()
        pad = kernel // 2
        self.net = nn.Sequential(
            nn.Conv1d(taxels, c1, kernel, padding=pad), nn.GELU(),
            nn.Conv1d(c1, c2, kernel, stride=2, padding=pad), nn.GELU(),
            nn.Conv1d(c2, c2, kernel, stride=2, padding=pad), nn.GELU(),
        )

    def forward(self, x: Tensor) -> Tensor:
        """(B, T, C) -> (B, 2 c2)."""
        h = self.net(x.transpose(1, 2))  # (B, c2, T')
        return torch.cat([h.mean(dim=2), h.amax(dim=2)], dim=1)


class DualBranchCNN(_ForceScale):
    """Dual-branch temporal CNN over raw windows (see module docstring).

    Args:
        cfg: model config (window, horizons).
        num_taxels: C.
        channels: (c1, c2) conv widths.
        kernel: temporal kernel size (odd).
        fusion_hidden: width of the fusion MLP.
        tasks, seed: as for :class:`RawMLP`.
    """

    def __init__(self, cfg: ModelConfig, num_taxels: int, channels: Sequence[int], kernel: int, fusion_hidden: int,
                 tasks: Sequence[str] = ALL_TASKS, seed: int | None = None) -> None:
        tasks = _check_tasks(tasks, "DualBranchCNN")
        super().__init__(tasks)
        if len(channels) != 2 or min(channels) < 1 or kernel < 1 or kernel % 2 == 0 or fusion_hidden < 1:
            raise ValueError(f"DualBranchCNN: need channels=[c1, c2] >= 1, an odd kernel and fusion_hidden >= 1; got "
                             f"channels={list(channels)}, kernel={kernel}, fusion_hidden={fusion_hidden}")
        self.window, self.num_taxels = cfg.window, int(num_taxels)
        self._tasks = tuple(tasks)
        self._shapes = task_output_shapes(len(cfg.heads.horizons_ms))
        c1, c2 = int(channels[0]), int(channels[1])
        with torch.random.fork_rng(devices=[], enabled=seed is not None):
            if seed is not None:
                torch.manual_seed(int(seed))
            self.left_branch = _Branch(self.num_taxels, c1, c2, kernel)
            self.right_branch = _Branch(self.num_taxels, c1, c2, kernel)
            self.fusion = nn.Sequential(nn.LayerNorm(4 * c2), nn.Linear(4 * c2, fusion_hidden), nn.GELU())
            self.outputs = nn.ModuleDict({t: nn.Linear(fusion_hidden, math.prod(self._shapes[t])) for t in self._tasks})

    @property
    def task_names(self) -> tuple[str, ...]:
        """Tasks in output order."""
        return self._tasks

    def param_counts(self) -> dict[str, int]:
        """Shared trunk under ``"trunk"`` plus each task's output layer."""
        trunk = sum(p.numel() for m in (self.left_branch, self.right_branch, self.fusion) for p in m.parameters())
        return {"trunk": trunk, **{t: sum(p.numel() for p in self.outputs[t].parameters()) for t in self._tasks}}

    def forward(self, left_n: Tensor, right_n: Tensor) -> dict[str, Tensor]:
        """left_n, right_n (B, T, C) normalized -> task outputs."""
        _check_pair(left_n, right_n, self.window, self.num_taxels, "DualBranchCNN")
        f = self.fusion(torch.cat([self.left_branch(left_n), self.right_branch(right_n)], dim=1))
        out: dict[str, Tensor] = {}
        for t in self._tasks:
            y = self.outputs[t](f).view(f.shape[0], *self._shapes[t])
            out[t] = self.scale(y, t) if t in REGRESSION_TASKS else y
        return out


def build_baseline(name: str, cfg: ModelConfig, num_taxels: int, settings: dict, tasks: Sequence[str] = ALL_TASKS,
                   seed: int | None = None) -> nn.Module:
    """``raw_mlp`` or ``dual_cnn`` from its ``config/probe.yaml`` settings block."""
    if name == "raw_mlp":
        return RawMLP(cfg, num_taxels, token_dim=int(settings["token_dim"]), tasks=tasks, seed=seed)
    if name == "dual_cnn":
        return DualBranchCNN(cfg, num_taxels, channels=settings["channels"], kernel=int(settings["kernel"]),
                             fusion_hidden=int(settings["fusion_hidden"]), tasks=tasks, seed=seed)
    raise ValueError(f"unknown baseline {name!r}; choose from {', '.join(BASELINES)}")
