"""Latent predictor P_psi: decoder tokens R (..., d_d) -> unit-norm latent predictions Z_hat (..., d_d)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from biview_touch_ros.model.attention import init_transformer_weights


class LatentPredictor(nn.Module):
    """Small MLP d_d -> hidden -> d_d (GELU), followed by L2 normalisation of the last dimension.

    The normalisation is computed in float32 (also under bf16 autocast) and the output is float32.
    """

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))
        init_transformer_weights(self)

    def forward(self, r: Tensor) -> Tensor:
        """r (..., d_d) -> Z_hat (..., d_d) float32 with ||Z_hat||_2 = 1 on the last dim."""
        return F.normalize(self.net(r).to(torch.float32), dim=-1)
