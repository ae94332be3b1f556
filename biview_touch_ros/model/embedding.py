"""Input and position embeddings: CrossFormer DSW patch embedding, Fourier features, decoder geometry.

Shapes: B batch, T frames, C taxels, L = patch_len, P = T / L patches, K regions, d width.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from biview_touch_ros.model.attention import FeedForward


class DSWEmbedding(nn.Module):
    """CrossFormer dimension-segment-wise embedding.

    Each taxel's T-frame series is cut into P non-overlapping segments of L frames and every segment is
    mapped by one Linear(L -> d) shared across taxels and segments.
    """

    def __init__(self, patch_len: int, dim: int) -> None:
        super().__init__()
        self.patch_len = patch_len
        self.proj = nn.Linear(patch_len, dim)

    def forward(self, x: Tensor) -> Tensor:
        """(B, T, C) -> (B, P, C, d)."""
        B, T, C = x.shape
        if T % self.patch_len:
            raise ValueError(f"DSWEmbedding: T={T} frames is not divisible by patch_len={self.patch_len}")
        segments = x.reshape(B, T // self.patch_len, self.patch_len, C).transpose(2, 3)  # (B, P, C, L)
        return self.proj(segments)


def fourier_features(u: Tensor, bands: int) -> Tensor:
    """gamma(u): [sin(2^k pi u), cos(2^k pi u)] for k < bands, per coordinate.

    Args:
        u: (..., D) coordinates, already scaled to roughly [-1, 1].
        bands: number of octaves.

    Returns:
        (..., 2 * bands * D), sines of all (k, dim) pairs first, then cosines.
    """
    freqs = (2.0 ** torch.arange(bands, dtype=u.dtype, device=u.device)) * math.pi  # (bands,)
    angles = (u.unsqueeze(-1) * freqs).flatten(-2)  # (..., D * bands)
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class GeometryEmbedding(nn.Module):
    """Decoder geometry g^h_{p,r} = LN(e_time_p + e_hand_h + MLP[u_r, gamma(u_r)]) (seed eq. 2).

    ``u_r`` is region r's canonical 2-D centroid divided by ``extent`` (metres); gamma its Fourier map.
    ``[u_r, gamma(u_r)]`` depends on the layout only: it is computed once in float32 (the same values
    the per-call fp32 computation gave) and kept as a non-persistent buffer (``centroid_features``),
    so a call does no sin / cos, and a bf16 copy of the module only rounds features in [-1, 1] instead
    of computing angles up to 2^(bands-1) * pi * |u| in bf16 (which lost the upper octaves' phase).

    Args:
        num_patches: P.
        dim: d_d.
        centroids: (K, 2) region centroids in metres (stored as a non-persistent buffer).
        bands: Fourier octaves.
        extent: metres; centroids are divided by it before the MLP / Fourier map.
        mlp_ratio: hidden width of the centroid MLP relative to ``dim``.
    """

    def __init__(self, num_patches: int, dim: int, centroids: Tensor, bands: int, extent: float,
                 mlp_ratio: float = 1.0) -> None:
        super().__init__()
        if centroids.dim() != 2 or centroids.shape[1] != 2:
            raise ValueError(f"GeometryEmbedding: centroids must be (K, 2), got {tuple(centroids.shape)}")
        self.bands = bands
        self.register_buffer("centroids", centroids.detach().to(torch.float32) / extent, persistent=False)
        u = self.centroids
        self.register_buffer("centroid_features", torch.cat([u, fourier_features(u, bands)], dim=-1),
                             persistent=False)  # (K, 2 + 4 * bands)
        self.time = nn.Parameter(torch.zeros(num_patches, dim))
        self.hand = nn.Parameter(torch.zeros(2, dim))
        self.centroid_mlp = FeedForward(dim, mlp_ratio, in_dim=2 + 4 * bands)
        self.norm = nn.LayerNorm(dim)
        nn.init.trunc_normal_(self.time, std=0.02)
        nn.init.trunc_normal_(self.hand, std=0.02)

    def table(self) -> Tensor:
        """(2, P, K, d): geometry for hand 0 (left) and hand 1 (right) at every patch and region."""
        region = self.centroid_mlp(self.centroid_features.to(self.time.dtype))  # (K, d)
        g = self.time[None, :, None, :] + self.hand[:, None, None, :] + region[None, None, :, :]
        return self.norm(g)

    def forward(self, hand: Tensor) -> Tensor:
        """hand (B,) long in {0, 1} -> (B, P, K, d)."""
        return self.table()[hand]
