"""Counterfactual correspondence objective (seed §Method, eqs. 4-5) and collapse diagnostics.

Per branch c in {+, Delta, pi} (synchronized, temporally shifted, layout-permuted source) and
sample b, with Omega_b the primary masked region-time tokens:

    E^c_b = 1/|Omega_b| * sum_{i in Omega_b} (2 - 2 zhat^c_{b,i} . z^T_{b,i})       (eq. 4)

    L_comp   = 1/B sum_b E+_b
    L_sync   = 1/B sum_b [mu_sync   + E+_b - E^Delta_b]_+
    L_layout = 1/B sum_b [mu_layout + E+_b - E^pi_b]_+
    L        = L_comp + lambda_sync L_sync + lambda_layout L_layout                 (eq. 5)

with [x]_+ = max(0, x). E ranges over [0, 4] for unit vectors (0 = perfect, 2 = orthogonal).
The hyperparameters live in ``config/objective.yaml`` (:class:`ObjectiveConfig`). Pure torch.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import Tensor

from biview_touch_ros.core.schema import Field, Settings, fail
from biview_touch_ros.model.guards import value_checks_enabled

__all__ = ["ObjectiveConfig", "biview_objective", "branch_error", "collapse_stats"]


# ---------------------------------------------------------------------------- config
@dataclass(frozen=True)
class ObjectiveConfig(Settings):
    """Objective, masking and EMA hyperparameters (``config/objective.yaml``; meanings: :attr:`TABLE`).

    Cross-field rule: ``momentum_start <= momentum_end``.
    """

    TABLE: ClassVar = {
        "mu_sync": Field("float", lo=0.0, doc="temporal ranking margin (units of E = 2 - 2 cos, range [0, 4])"),
        "mu_layout": Field("float", lo=0.0, doc="layout ranking margin (units of E)"),
        "lambda_sync": Field("float", lo=0.0, doc="weight of L_sync"),
        "lambda_layout": Field("float", lo=0.0, doc="weight of L_layout"),
        "use_sync": Field("bool", doc="false ablates L_sync (the Delta branch is not needed)"),
        "use_layout": Field("bool", doc="false ablates L_layout (the pi branch is not needed)"),
        "p_distractor": Field("float", lo=0.0, hi=1.0,
                              doc="per-region distractor masking probability (whole window)"),
        "momentum_start": Field("float", lo=0.0, hi=1.0, doc="EMA teacher momentum at step 0 (cosine schedule)"),
        "momentum_end": Field("float", lo=0.0, hi=1.0, doc="EMA teacher momentum at the last optimizer step"),
        "projection_seed": Field("int", doc="seed of the frozen projection head A"),
        "collapse_std_ratio": Field("float", lo=0.0,
                                    doc='collapse warning threshold on collapse_stats()["batch_std_ratio"]'),
    }
    FILE: ClassVar[str] = "objective.yaml"
    WHAT: ClassVar[str] = "objective settings"

    mu_sync: float
    mu_layout: float
    lambda_sync: float
    lambda_layout: float
    use_sync: bool
    use_layout: bool
    p_distractor: float
    momentum_start: float
    momentum_end: float
    projection_seed: int
    collapse_std_ratio: float

    @classmethod
    def load(cls, path: str | os.PathLike | None = None) -> ObjectiveConfig:
        """Load ``path`` or, if ``None``, the shipped ``config/objective.yaml`` (a missing path: FileNotFoundError)."""
        return super().load(path)

    def validate(self, source: str) -> None:
        """``momentum_start <= momentum_end``; raises :class:`ConfigError`."""
        if self.momentum_start > self.momentum_end:
            raise fail(source, "momentum_start", f"{self.momentum_start} > momentum_end {self.momentum_end}"
                                                 " (expected momentum_start <= momentum_end)")

    def replace(self, source: str = "ObjectiveConfig.replace", **changes: Any) -> ObjectiveConfig:
        """A validated copy with some fields changed (e.g. ``use_sync=False`` for an ablation)."""
        return super().replace(source, **changes)

    def objective_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for :func:`biview_objective`."""
        return {
            "mu_sync": self.mu_sync,
            "mu_layout": self.mu_layout,
            "lambda_sync": self.lambda_sync,
            "lambda_layout": self.lambda_layout,
            "use_sync": self.use_sync,
            "use_layout": self.use_layout,
        }


# ---------------------------------------------------------------------------- losses
def branch_error(z_hat: Tensor, z_t: Tensor, primary: Tensor) -> Tensor:
    """Per-sample completion error E_b over the primary masked tokens (seed eq. 4).

    Args:
        z_hat: (B, P, K, d) unit-norm predictions Z_hat (gradients flow through it).
        z_t: (B, P, K, d) unit-norm EMA targets Z_T (treated as constants).
        primary: (B, P, K) bool, the scored tokens Omega_b; every sample needs at least one.

    Returns:
        (B,) float32, mean of (2 - 2 zhat . z_t) over each sample's primary tokens.
    """
    if z_hat.dim() != 4 or z_hat.shape != z_t.shape:
        raise ValueError(
            f"branch_error: z_hat and z_t must both be (B, P, K, d), got {tuple(z_hat.shape)} and {tuple(z_t.shape)}"
        )
    if primary.shape != z_hat.shape[:3]:
        raise ValueError(
            f"branch_error: primary must be (B, P, K) = {tuple(z_hat.shape[:3])}, got {tuple(primary.shape)}"
        )
    if primary.dtype != torch.bool:
        raise ValueError(f"branch_error: primary must be a bool mask, got dtype {primary.dtype}")
    counts = primary.sum(dim=(1, 2))  # (B,)
    if value_checks_enabled() and bool((counts == 0).any()):
        empty = torch.nonzero(counts == 0).flatten()[:10].tolist()
        raise ValueError(f"branch_error: sample(s) {empty} have no primary masked token (|Omega_b| = 0)")
    cos = (z_hat.float() * z_t.detach().float()).sum(dim=-1)  # (B, P, K)
    err = (2.0 - 2.0 * cos) * primary
    return err.sum(dim=(1, 2)) / counts.to(err.dtype)


def _check_branch(name: str, e: Tensor, ref: Tensor) -> None:
    if e.shape != ref.shape:
        raise ValueError(
            f"biview_objective: {name} must have shape {tuple(ref.shape)} like e_plus, got {tuple(e.shape)}"
        )


def biview_objective(
    e_plus: Tensor,
    e_delta: Tensor | None,
    e_pi: Tensor | None,
    mu_sync: float = 0.1,
    mu_layout: float = 0.05,
    lambda_sync: float = 1.0,
    lambda_layout: float = 0.5,
    use_sync: bool = True,
    use_layout: bool = True,
) -> dict[str, Tensor]:
    """Total pretraining loss L and its parts (seed eq. 5).

    Args:
        e_plus: (B,) E+ of the synchronized source.
        e_delta: (B,) E^Delta of the temporally shifted source; may be ``None`` only if ``use_sync``
            is False.
        e_pi: (B,) E^pi of the layout-permuted source; may be ``None`` only if ``use_layout`` is False.
        mu_sync, mu_layout: hinge margins.
        lambda_sync, lambda_layout: loss weights.
        use_sync, use_layout: ``False`` removes the ranking loss from ``loss`` (ablation).

    Returns:
        dict of 0-d tensors: ``loss`` (differentiable), ``comp``, ``sync``, ``layout`` (the
        unweighted terms; an ablated term is 0 unless its branch was still given, in which case its
        value is reported detached for monitoring); and, for each given branch, ``gap_sync`` =
        mean(E^Delta - E+) / ``gap_layout`` = mean(E^pi - E+) and ``active_sync`` / ``active_layout``
        = fraction of samples whose hinge is active (all detached).
    """
    if e_plus.dim() != 1 or e_plus.numel() == 0:
        raise ValueError(f"biview_objective: e_plus must be a non-empty (B,) tensor, got shape {tuple(e_plus.shape)}")
    if use_sync and e_delta is None:
        raise ValueError("biview_objective: use_sync=True needs e_delta (pass use_sync=False to ablate L_sync)")
    if use_layout and e_pi is None:
        raise ValueError("biview_objective: use_layout=True needs e_pi (pass use_layout=False to ablate L_layout)")
    comp = e_plus.mean()
    out: dict[str, Tensor] = {"comp": comp}
    loss = comp
    zero = torch.zeros((), dtype=comp.dtype, device=comp.device)
    for key, e_c, mu, lam, use in (
        ("sync", e_delta, mu_sync, lambda_sync, use_sync),
        ("layout", e_pi, mu_layout, lambda_layout, use_layout),
    ):
        if e_c is None:
            out[key] = zero
            continue
        _check_branch(f"e_{'delta' if key == 'sync' else 'pi'}", e_c, e_plus)
        hinge_arg = mu + e_plus - e_c
        term = torch.clamp(hinge_arg, min=0.0).mean()
        out[f"gap_{key}"] = (e_c - e_plus).mean().detach()
        out[f"active_{key}"] = (hinge_arg > 0).float().mean().detach()
        if use:
            loss = loss + lam * term
            out[key] = term
        else:
            out[key] = term.detach()
    out["loss"] = loss
    return out


# ---------------------------------------------------------------------------- diagnostics
def collapse_stats(z: Tensor) -> dict[str, float]:
    """Representation-collapse diagnostics of unit vectors.

    Args:
        z: (B, ..., d) unit-norm latents (e.g. Z_T or Z_hat (B, P, K, d), or (N, d) selected
            tokens); statistics are taken across the first (batch) axis. B >= 2.

    Returns:
        ``batch_std``: mean over positions and dims of the std across the batch;
        ``batch_std_ratio``: ``batch_std * sqrt(d)`` (about 1 for spread-out unit vectors, 0 when
        every window maps to the same latent at a position: the collapse to warn about);
        ``token_std_ratio``: the same over all B*... tokens pooled (also catches position-constant
        collapse being hidden by position differences);
        ``mean_norm``: norm of the mean vector of all tokens (0 spread out, 1 all identical);
        ``norm_mean``: mean of ||z|| (should be 1 for unit-norm inputs).
    """
    if z.dim() < 2 or z.shape[0] < 2:
        raise ValueError(f"collapse_stats: need z of shape (B>=2, ..., d), got {tuple(z.shape)}")
    zf = z.detach().float()
    d = zf.shape[-1]
    batch_std = zf.std(dim=0, unbiased=False).mean()
    tokens = zf.reshape(-1, d)
    token_std = tokens.std(dim=0, unbiased=False).mean()
    return {
        "batch_std": float(batch_std),
        "batch_std_ratio": float(batch_std * math.sqrt(d)),
        "token_std_ratio": float(token_std * math.sqrt(d)),
        "mean_norm": float(tokens.mean(dim=0).norm()),
        "norm_mean": float(tokens.norm(dim=-1).mean()),
    }
