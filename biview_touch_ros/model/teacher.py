"""EMA target encoder and frozen projection head (seed §Method, eq. 3).

The teacher E_bar is an exponential moving average of the online (student) encoder E. It sees the
complete, unmasked target hand and produces the full-view latent targets

    Z_T = sg[ norm_2( A[ E_bar(X) - E_bar(0) ] ) ]            (B, P, K, d_d), unit norm

where ``0`` is a zero input in the *normalized* input space (the encoder's input ``x_n``), A is the
frozen :class:`ProjectionHead` (LayerNorm + Linear, d_e -> d_d) and sg is stop-gradient.
Subtracting the zero-input response removes the input-independent part of the encoder output
(embeddings, biases).

E_bar(0) is recomputed once per :meth:`EMATeacher.targets` call from a single (1, T, C) zero
window and broadcast over the batch (the encoder treats windows independently), so it can never
be stale after an update or a state-dict load; it costs 1/B of the batch forward.

Momentum schedule (cosine, seed: 0.996 -> 1.0):

    m(step) = end - (end - start) * (cos(pi * step / total_steps) + 1) / 2,   step clamped to [0, total_steps]

Update: theta_bar <- m * theta_bar + (1 - m) * theta for parameters; buffers are copied.
Pure torch, no ROS.
"""

from __future__ import annotations

import copy
import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["EMATeacher", "ProjectionHead"]


class ProjectionHead(nn.Module):
    """The frozen target projection A: LayerNorm(d_e) then Linear(d_e -> d_d).

    The LayerNorm has no affine parameters (a frozen affine would be the identity at init anyway);
    the Linear is initialised from ``seed`` with the default PyTorch bound U(-1/sqrt(d_e),
    1/sqrt(d_e)) for weight and bias and never trained (``requires_grad=False``).

    Shapes: input (..., d_e) -> output (..., d_d).
    """

    def __init__(self, d_e: int, d_d: int, seed: int = 0) -> None:
        super().__init__()
        if d_e < 1 or d_d < 1:
            raise ValueError(f"ProjectionHead widths must be positive, got d_e={d_e}, d_d={d_d}")
        self.d_e = int(d_e)
        self.d_d = int(d_d)
        self.seed = int(seed)
        self.norm = nn.LayerNorm(d_e, elementwise_affine=False)
        self.linear = nn.Linear(d_e, d_d)
        gen = torch.Generator().manual_seed(self.seed)
        bound = 1.0 / math.sqrt(d_e)
        with torch.no_grad():
            nn.init.uniform_(self.linear.weight, -bound, bound, generator=gen)
            nn.init.uniform_(self.linear.bias, -bound, bound, generator=gen)
        self.requires_grad_(False)

    def forward(self, u: Tensor) -> Tensor:
        """(..., d_e) -> (..., d_d)."""
        if u.shape[-1] != self.d_e:
            raise ValueError(f"ProjectionHead expects last dim d_e={self.d_e}, got shape {tuple(u.shape)}")
        return self.linear(self.norm(u))


class EMATeacher(nn.Module):
    """EMA copy of the student encoder plus the frozen projection head; produces Z_T.

    Args:
        student_encoder: the online encoder, ``forward(x_n (B, T, C), mask (B, P, K) | None)
            -> U (B, P, K, d_e)``. It is deep-copied; the copy has no gradients.
        d_e: encoder width (input of the projection head).
        d_d: decoder / latent width (output of the projection head).
        momentum_start: m at step 0 (seed: 0.996).
        momentum_end: m at ``total_steps`` (seed: 1.0).
        total_steps: length of the cosine schedule in optimizer steps (>= 1; keyword-only).
        projection_seed: seed of the frozen projection head's initialisation.

    The teacher is always in eval mode (``train()`` is a no-op for it). Its ``state_dict`` holds
    the EMA weights, the projection head and (as extra state) the schedule and the last update
    step, so a resumed run continues bit-for-bit; loading a state saved with a different schedule
    raises :class:`ValueError`.
    """

    def __init__(
        self,
        student_encoder: nn.Module,
        d_e: int,
        d_d: int,
        momentum_start: float = 0.996,
        momentum_end: float = 1.0,
        *,
        total_steps: int,
        projection_seed: int = 0,
    ) -> None:
        super().__init__()
        if not 0.0 <= momentum_start <= momentum_end <= 1.0:
            raise ValueError(
                "EMA momentum must satisfy 0 <= momentum_start <= momentum_end <= 1, got"
                f" start={momentum_start}, end={momentum_end}"
            )
        if not isinstance(total_steps, int) or total_steps < 1:
            raise ValueError(f"total_steps must be a positive int (optimizer steps), got {total_steps!r}")
        self.momentum_start = float(momentum_start)
        self.momentum_end = float(momentum_end)
        self.total_steps = int(total_steps)
        self.last_step = -1
        self.encoder = copy.deepcopy(student_encoder)
        self.encoder.requires_grad_(False)
        self.projection = ProjectionHead(d_e, d_d, seed=projection_seed)
        super().train(False)

    # ------------------------------------------------------------------ schedule / update
    def momentum(self, step: int) -> float:
        """Cosine EMA momentum m(step); ``step`` is clamped to [0, total_steps]."""
        s = min(max(int(step), 0), self.total_steps)
        cos = (math.cos(math.pi * s / self.total_steps) + 1.0) / 2.0
        return self.momentum_end - (self.momentum_end - self.momentum_start) * cos

    @torch.no_grad()
    def update(self, student_encoder: nn.Module, step: int) -> float:
        """theta_bar <- m(step) theta_bar + (1 - m(step)) theta; buffers copied. Returns m.

        Raises:
            ValueError: the student's parameter/buffer names or shapes differ from the teacher's.
        """
        m = self.momentum(step)
        student_params = dict(student_encoder.named_parameters())
        teacher_params = dict(self.encoder.named_parameters())
        self._check_same(teacher_params, student_params, "parameters")
        for name, p_bar in teacher_params.items():
            p = student_params[name].detach()
            p_bar.mul_(m).add_(p.to(dtype=p_bar.dtype, device=p_bar.device), alpha=1.0 - m)
        student_buffers = dict(student_encoder.named_buffers())
        teacher_buffers = dict(self.encoder.named_buffers())
        self._check_same(teacher_buffers, student_buffers, "buffers")
        for name, b_bar in teacher_buffers.items():
            b_bar.copy_(student_buffers[name])
        self.last_step = int(step)
        return m

    @staticmethod
    def _check_same(teacher: dict[str, Tensor], student: dict[str, Tensor], what: str) -> None:
        if teacher.keys() != student.keys():
            missing = sorted(teacher.keys() - student.keys())
            extra = sorted(student.keys() - teacher.keys())
            raise ValueError(
                f"EMA update: student encoder {what} do not match the teacher's"
                f" (missing in student: {missing[:5]}, unexpected: {extra[:5]})"
            )
        for name, t in teacher.items():
            if t.shape != student[name].shape:
                raise ValueError(
                    f"EMA update: {what[:-1]} '{name}' has shape {tuple(student[name].shape)} in the student,"
                    f" {tuple(t.shape)} in the teacher"
                )

    # ------------------------------------------------------------------ targets
    @torch.no_grad()
    def targets(self, x_n: Tensor) -> Tensor:
        """Full-view latent targets Z_T for the complete target hand (seed eq. 3).

        Args:
            x_n: (B, T, C) normalized, unmasked target-hand window.

        Returns:
            (B, P, K, d_d) unit-norm targets, detached (no autograd graph).
        """
        if x_n.dim() != 3:
            raise ValueError(f"EMATeacher.targets expects x_n of shape (B, T, C), got {tuple(x_n.shape)}")
        u = self.encoder(x_n, None)
        u0 = self.encoder(torch.zeros_like(x_n[:1]), None)
        z = self.projection(u - u0)
        return F.normalize(z, dim=-1).detach()

    def forward(self, x_n: Tensor) -> Tensor:
        """Alias of :meth:`targets`."""
        return self.targets(x_n)

    # ------------------------------------------------------------------ module plumbing
    def train(self, mode: bool = True) -> EMATeacher:
        """The teacher is never trained: it stays in eval mode whatever ``mode`` is."""
        return super().train(False)

    def get_extra_state(self) -> dict[str, Any]:
        """Schedule and last update step (saved in ``state_dict``)."""
        return {
            "momentum_start": self.momentum_start,
            "momentum_end": self.momentum_end,
            "total_steps": self.total_steps,
            "last_step": self.last_step,
        }

    def set_extra_state(self, state: dict[str, Any]) -> None:
        """Restore the last update step; a different schedule is an error."""
        for key in ("momentum_start", "momentum_end", "total_steps"):
            if key not in state:
                raise ValueError(f"EMATeacher state lacks '{key}' (not saved by this EMATeacher?)")
            if state[key] != getattr(self, key):
                raise ValueError(
                    f"EMATeacher state was saved with {key}={state[key]!r}, this teacher has"
                    f" {key}={getattr(self, key)!r}; construct it with the checkpoint's schedule to resume"
                )
        self.last_step = int(state.get("last_step", -1))
