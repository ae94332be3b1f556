"""Readout heads over the frozen, UNPOOLED bimanual decoder tokens (seed §Experiments, readout protocol).

Input: ``r_lr`` = R^{L<-R} and ``r_rl`` = R^{R<-L}, each (B, P, K, d_d), stacked to
X = [R^{L<-R}; R^{R<-L}] of shape (B, 2, P, K, d_d); hand index 0 = left, 1 = right everywhere
below. No temporal or regional pooling: every one of the N = 2*P*K tokens keeps its own weights.

Design (factorized head, one per task, each sized to ``cfg.heads.param_budget`` parameters):

    per token:  LayerNorm(d_d) -> Linear(d_d -> h) -> GELU           shared over the N tokens
    flatten:    (B, N*h)        -> Linear(N*h -> m) -> GELU -> Linear(m -> out)

A plain linear map of the flattened tokens would need N*d_d*out parameters (paper: 33,792 inputs
per class) and its size would depend on the number of classes; the per-token bottleneck h keeps
every token's identity (position-specific weights in the flatten layer) at a fraction of that.
The token width is h = max(1, round(d_d / TOKEN_DIM_DIVISOR)) (paper d_d=128 -> 8, small 48 -> 3,
tiny 16 -> 1) and the hidden width m is solved from the budget:

    params(m) = 2 d_d + (d_d h + h) + (N h m + m) + (m out + out)
    m = round((budget - 2 d_d - d_d h - h - out) / (N h + 1 + out))

(:meth:`ReadoutHeads.param_counts` reports the actual counts; paper: ~193K per task.)

Tasks and outputs (logits unless stated):
    ``phase``      (B, 2, 6)  per hand, classes :data:`PHASE_CLASSES`
    ``contact``    (B, 2)     per hand, binary
    ``transition`` (B, 2, H)  per hand per horizon (``cfg.heads.horizons_ms``), binary "the phase
                               changes within the horizon"
    ``wrist``      (B, 4)     bimanual wrist motion, classes :data:`WRIST_CLASSES`
    ``force``      (B, 2)     per hand, regression in newtons (N) of the window's force target
                               (defined by ``data.labels``); the head outputs
                               ``force_mean + force_std * raw`` with two non-trained buffers a probe
                               can set (:meth:`ReadoutHeads.set_force_normalization`) to fit on
                               standardized targets while still predicting newtons.

Calibration (temperature scaling): every classification task (``phase``, ``contact``,
``transition``, ``wrist``; see :data:`CALIBRATED_TASKS`) has one scalar, non-trained buffer
``temperature_<task>`` (default 1.0) and :meth:`ReadoutHeads.forward` returns ``logits / T``, so
training (T = 1) is unchanged and every consumer of ``forward`` (Predictor, node, evaluation) gets
the calibrated outputs. The temperatures are fitted on a validation split by
:func:`biview_touch_ros.train.calibration.calibrate` and set with
:meth:`ReadoutHeads.set_temperatures`. A state dict written before temperatures existed (no
``temperature_*`` keys) still loads strictly, with T = 1 (uncalibrated), see
:meth:`ReadoutHeads.optional_state_keys`; every other key stays strict.
Pure torch, no ROS.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from biview_touch_ros.core.vocab import PHASE_CLASSES, WRIST_CLASSES

if TYPE_CHECKING:
    from biview_touch_ros.model.config import ModelConfig

__all__ = [
    "ALL_TASKS",
    "CALIBRATED_TASKS",
    "HANDS",
    "PHASE_CLASSES",
    "TASK_KINDS",
    "TOKEN_DIM_DIVISOR",
    "WRIST_CLASSES",
    "FactorizedHead",
    "ReadoutHeads",
    "factorized_head_params",
    "probabilities",
    "solve_hidden_width",
    "temperature_key",
    "token_dim_for",
]

HANDS: tuple[str, ...] = ("left", "right")
ALL_TASKS: tuple[str, ...] = ("phase", "contact", "transition", "wrist", "force")
# how each task's outputs turn into probabilities in :func:`probabilities`
TASK_KINDS: dict[str, str] = {
    "phase": "softmax",
    "contact": "sigmoid",
    "transition": "sigmoid",
    "wrist": "softmax",
    "force": "regression",
}
# classification tasks: one temperature each (forward returns logits / T)
CALIBRATED_TASKS: tuple[str, ...] = tuple(t for t in ALL_TASKS if TASK_KINDS[t] in ("softmax", "sigmoid"))
# per-token bottleneck width h = max(1, round(d_d / TOKEN_DIM_DIVISOR)): 8 dims per token at the
# paper's d_d = 128, which leaves a hidden width of ~90 inside a 193K budget
TOKEN_DIM_DIVISOR = 16


def token_dim_for(d_d: int) -> int:
    """Per-token bottleneck width h for decoder width ``d_d``."""
    return max(1, round(d_d / TOKEN_DIM_DIVISOR))


def temperature_key(task: str) -> str:
    """Name of ``task``'s temperature buffer (and state-dict key, without a prefix): ``temperature_<task>``."""
    return f"temperature_{task}"


def factorized_head_params(d_d: int, token_dim: int, num_tokens: int, hidden: int, out_dim: int) -> int:
    """Exact parameter count of a :class:`FactorizedHead` (see the module docstring)."""
    return 2 * d_d + (d_d * token_dim + token_dim) + (num_tokens * token_dim * hidden + hidden) + (
        hidden * out_dim + out_dim
    )


def solve_hidden_width(budget: int, d_d: int, token_dim: int, num_tokens: int, out_dim: int, task: str = "") -> int:
    """Hidden width m whose :func:`factorized_head_params` is closest to ``budget``.

    Raises:
        ValueError: the budget cannot even fit m = 1.
    """
    fixed = 2 * d_d + d_d * token_dim + token_dim + out_dim
    per_unit = num_tokens * token_dim + 1 + out_dim
    m = round((budget - fixed) / per_unit)
    if m < 1:
        minimum = factorized_head_params(d_d, token_dim, num_tokens, 1, out_dim)
        raise ValueError(
            f"readout head{f' {task!r}' if task else ''}: param_budget={budget} is too small for"
            f" {num_tokens} tokens of width d_d={d_d} (token dim {token_dim}, {out_dim} outputs);"
            f" the smallest head has {minimum} parameters"
        )
    return int(m)


class FactorizedHead(nn.Module):
    """Per-token projection + flatten MLP: (B, N, d_d) -> (B, out_dim).

    Args:
        d_d: token width.
        num_tokens: N tokens per sample (2 * P * K).
        token_dim: h, per-token bottleneck width.
        hidden: m, hidden width of the flatten MLP.
        out_dim: number of outputs.
    """

    def __init__(self, d_d: int, num_tokens: int, token_dim: int, hidden: int, out_dim: int) -> None:
        super().__init__()
        self.num_tokens = int(num_tokens)
        self.d_d = int(d_d)
        self.norm = nn.LayerNorm(d_d)
        self.token_proj = nn.Linear(d_d, token_dim)
        self.hidden = nn.Linear(num_tokens * token_dim, hidden)
        self.out = nn.Linear(hidden, out_dim)
        self.act = nn.GELU()

    def forward(self, tokens: Tensor) -> Tensor:
        """(B, N, d_d) -> (B, out_dim)."""
        h = self.act(self.token_proj(self.norm(tokens)))  # (B, N, h)
        return self.out(self.act(self.hidden(h.flatten(1))))


@torch.no_grad()
def fill_force_normalization(module: nn.Module, mean: float, std: float) -> None:
    """Set ``module.force_mean`` / ``module.force_std`` buffers (force output = mean + std * raw, newtons).

    Shared by every readout that regresses force (ReadoutHeads, the per-hand readout, raw baselines).
    """
    if not (math.isfinite(mean) and math.isfinite(std)) or std <= 0:
        raise ValueError(f"force normalization needs a finite mean and a finite std > 0, got {mean}, {std}")
    module.force_mean.fill_(float(mean))
    module.force_std.fill_(float(std))


class ReadoutHeads(nn.Module):
    """One :class:`FactorizedHead` per task over [R^{L<-R}; R^{R<-L}].

    Args:
        cfg: model config (uses ``d_d``, ``heads.param_budget``, ``heads.horizons_ms``).
        num_patches: P.
        num_regions: K.
        tasks: subset of :data:`ALL_TASKS`, in the order heads are built and outputs returned.
        seed: if given, initialise the heads from this seed without touching the global RNG
            (independent head seeds for repeated probes); otherwise use the global RNG.
    """

    def __init__(
        self,
        cfg: ModelConfig,
        num_patches: int,
        num_regions: int,
        tasks: Sequence[str] = ALL_TASKS,
        seed: int | None = None,
    ) -> None:
        super().__init__()
        tasks = tuple(tasks)
        if not tasks:
            raise ValueError(f"ReadoutHeads needs at least one task (choose from {', '.join(ALL_TASKS)})")
        unknown = [t for t in tasks if t not in ALL_TASKS]
        if unknown:
            raise ValueError(f"unknown readout task(s) {unknown}; known tasks: {', '.join(ALL_TASKS)}")
        if len(set(tasks)) != len(tasks):
            raise ValueError(f"readout tasks listed twice: {list(tasks)}")
        if num_patches < 1 or num_regions < 1:
            raise ValueError(f"num_patches and num_regions must be positive, got {num_patches}, {num_regions}")
        self.d_d = int(cfg.d_d)
        self.num_patches = int(num_patches)
        self.num_regions = int(num_regions)
        self.horizons_ms = tuple(int(h) for h in cfg.heads.horizons_ms)
        self.param_budget = int(cfg.heads.param_budget)
        self.token_dim = token_dim_for(self.d_d)
        self._tasks = tasks
        num_tokens = len(HANDS) * self.num_patches * self.num_regions
        self._out_shapes = {t: self._out_shape(t) for t in tasks}
        self.hidden_widths = {
            t: solve_hidden_width(
                self.param_budget, self.d_d, self.token_dim, num_tokens, math.prod(self._out_shapes[t]), t
            )
            for t in tasks
        }
        with torch.random.fork_rng(devices=[], enabled=seed is not None):
            if seed is not None:
                torch.manual_seed(int(seed))
            self.heads = nn.ModuleDict(
                {
                    t: FactorizedHead(
                        self.d_d, num_tokens, self.token_dim, self.hidden_widths[t], math.prod(self._out_shapes[t])
                    )
                    for t in tasks
                }
            )
        self.register_buffer("force_mean", torch.zeros(()))
        self.register_buffer("force_std", torch.ones(()))
        self._calibrated = tuple(t for t in tasks if t in CALIBRATED_TASKS)
        for t in self._calibrated:
            self.register_buffer(temperature_key(t), torch.ones(()))

    def _out_shape(self, task: str) -> tuple[int, ...]:
        hands = len(HANDS)
        return {
            "phase": (hands, len(PHASE_CLASSES)),
            "contact": (hands,),
            "transition": (hands, len(self.horizons_ms)),
            "wrist": (len(WRIST_CLASSES),),
            "force": (hands,),
        }[task]

    @property
    def task_names(self) -> tuple[str, ...]:
        """The tasks of these heads, in output order."""
        return self._tasks

    def output_shape(self, task: str) -> tuple[int, ...]:
        """Per-sample output shape of ``task`` (without the batch dimension)."""
        return self._out_shapes[task]

    def param_counts(self) -> dict[str, int]:
        """Actual trainable parameters per task head."""
        return {t: sum(p.numel() for p in self.heads[t].parameters()) for t in self._tasks}

    def spec(self) -> dict[str, Any]:
        """JSON-friendly description of the heads (for checkpoints and model cards)."""
        return {
            "tasks": list(self._tasks),
            "design": "factorized: per-token LayerNorm+Linear(d_d->h)+GELU, flatten, Linear(N*h->m)+GELU+Linear",
            "input": f"[R_LR; R_RL] unpooled (B, 2, {self.num_patches}, {self.num_regions}, {self.d_d})",
            "token_dim": self.token_dim,
            "hidden_widths": dict(self.hidden_widths),
            "param_budget": self.param_budget,
            "param_counts": self.param_counts(),
            "output_shapes": {t: list(s) for t, s in self._out_shapes.items()},
            "horizons_ms": list(self.horizons_ms),
            "phase_classes": list(PHASE_CLASSES),
            "wrist_classes": list(WRIST_CLASSES),
            "force_units": "N",
            "temperatures": self.temperatures(),
        }

    # ------------------------------------------------------------------ calibration
    @property
    def calibrated_tasks(self) -> tuple[str, ...]:
        """The classification tasks of these heads (each has a temperature), in output order."""
        return self._calibrated

    def temperatures(self) -> dict[str, float]:
        """task -> temperature T (outputs are ``logits / T``; 1.0 = uncalibrated)."""
        return {t: float(getattr(self, temperature_key(t))) for t in self._calibrated}

    @torch.no_grad()
    def set_temperatures(self, temperatures: Mapping[str, float]) -> None:
        """Set the temperature of some or all classification tasks (tasks not named keep theirs).

        Raises:
            ValueError: a task these heads do not have, a regression task, or a T that is not a
                finite number > 0 (nothing is changed then).
        """
        values: dict[str, float] = {}
        for task, value in temperatures.items():
            if task not in self._calibrated:
                why = ("a regression output has no temperature" if TASK_KINDS.get(task) == "regression"
                       else "not a task of these heads")
                raise ValueError(
                    f"set_temperatures: task {task!r}: {why}; tasks with a temperature: {', '.join(self._calibrated)}"
                )
            v = float(value)
            if not math.isfinite(v) or v <= 0:
                raise ValueError(
                    f"set_temperatures: task {task!r}: temperature must be a finite number > 0, got {value}"
                )
            values[task] = v
        for task, v in values.items():
            getattr(self, temperature_key(task)).fill_(v)

    def reset_temperatures(self) -> None:
        """All temperatures back to 1.0 (uncalibrated logits)."""
        self.set_temperatures({t: 1.0 for t in self._calibrated})

    def optional_state_keys(self) -> tuple[str, ...]:
        """State-dict keys that an older file may lack (filled with their defaults on load).

        Only the temperatures (default 1.0): checkpoints and head files written before calibration
        existed load as uncalibrated heads. :func:`biview_touch_ros.serving.checkpoint._load_strict`
        and :meth:`load_state_dict` (``strict=True``) still reject any other missing, unexpected or
        mis-shaped key.
        """
        return tuple(temperature_key(t) for t in self._calibrated)

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                              error_msgs) -> None:  # noqa: ANN001 - torch's signature
        absent = [t for t in self._calibrated if prefix + temperature_key(t) not in state_dict]
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                                      error_msgs)
        with torch.no_grad():
            for t in absent:  # a file from before calibration: uncalibrated, T = 1
                key = prefix + temperature_key(t)
                if key in missing_keys:
                    missing_keys.remove(key)
                getattr(self, temperature_key(t)).fill_(1.0)
        for t in self._calibrated:
            v = state_dict.get(prefix + temperature_key(t))
            if isinstance(v, Tensor) and v.numel() == 1 and not (bool(torch.isfinite(v).all()) and float(v) > 0):
                error_msgs.append(
                    f"{prefix}{temperature_key(t)}: temperature must be a finite number > 0, got {float(v)}"
                )

    @torch.no_grad()
    def set_force_normalization(self, mean: float, std: float) -> None:
        """Force output = ``mean + std * raw`` (newtons); fit the head on (target - mean) / std."""
        fill_force_normalization(self, mean, std)

    def forward(self, r_lr: Tensor, r_rl: Tensor) -> dict[str, Tensor]:
        """Readout of every task.

        Args:
            r_lr: (B, P, K, d_d) R^{L<-R}, the left hand completed from the right.
            r_rl: (B, P, K, d_d) R^{R<-L}.

        Returns:
            task -> logits (or newtons for ``force``) of shape (B, *:meth:`output_shape`); the
            logits of classification tasks are divided by their temperature (:meth:`temperatures`).
        """
        want = (self.num_patches, self.num_regions, self.d_d)
        for name, r in (("r_lr", r_lr), ("r_rl", r_rl)):
            if r.dim() != 4 or tuple(r.shape[1:]) != want:
                raise ValueError(f"ReadoutHeads: {name} must be (B, {', '.join(map(str, want))}), got {tuple(r.shape)}")
        if r_lr.shape[0] != r_rl.shape[0]:
            raise ValueError(f"ReadoutHeads: r_lr has batch {r_lr.shape[0]} but r_rl has {r_rl.shape[0]}")
        tokens = torch.stack((r_lr, r_rl), dim=1).flatten(1, 3)  # (B, 2*P*K, d_d)
        out: dict[str, Tensor] = {}
        for t in self._tasks:
            y = self.heads[t](tokens).view(tokens.shape[0], *self._out_shapes[t])
            if t == "force":
                y = self.force_mean + self.force_std * y
            elif t in self._calibrated:
                y = y / getattr(self, temperature_key(t))
            out[t] = y
        return out


def probabilities(outputs: dict[str, Tensor]) -> dict[str, Tensor]:
    """Turn :meth:`ReadoutHeads.forward` outputs into probabilities.

    Softmax over the last axis for ``phase`` and ``wrist``, sigmoid for ``contact`` and
    ``transition``; ``force`` is a regression value (newtons) and is passed through unchanged.
    """
    probs: dict[str, Tensor] = {}
    for task, y in outputs.items():
        kind = TASK_KINDS.get(task)
        if kind is None:
            raise ValueError(f"probabilities: unknown task output '{task}' (known: {', '.join(ALL_TASKS)})")
        if kind == "softmax":
            probs[task] = torch.softmax(y, dim=-1)
        elif kind == "sigmoid":
            probs[task] = torch.sigmoid(y)
        else:
            probs[task] = y
    return probs
