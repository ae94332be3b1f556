"""Anatomy-aware region encoder (seed eq. 1): taxel tokens S -> region-time tokens U.

Region query q_r attends only to the taxels of region r: one SDPA call over all K queries with a
boolean (K, C) attention mask built from the layout (no loop over regions). ``region_layers``
factorized layers (temporal attention over P per region, region attention over K per patch, MLP)
follow. Pre-LN residual blocks throughout, with a final LayerNorm.

Shapes: B batch, P patches, C taxels, K regions, d = d_e.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from biview_touch_ros.model.attention import FeedForward, MultiHeadAttention, residual


class FactorizedRegionLayer(nn.Module):
    """Temporal attention over P (per region), region attention over K (per patch), then an MLP."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, dropout: float) -> None:
        super().__init__()
        self.time_norm = nn.LayerNorm(dim)
        self.time_attn = MultiHeadAttention(dim, heads, dropout)
        self.region_norm = nn.LayerNorm(dim)
        self.region_attn = MultiHeadAttention(dim, heads, dropout)
        self.mlp_norm = nn.LayerNorm(dim)
        self.mlp = FeedForward(dim, mlp_ratio, dropout)

    def forward(self, u: Tensor) -> Tensor:
        """(B, P, K, d) -> (B, P, K, d)."""
        B, P, K, d = u.shape
        t = u.transpose(1, 2).reshape(B * K, P, d)
        h = self.time_norm(t)
        t = t + self.time_attn(h, h, h)
        r = t.reshape(B, K, P, d).transpose(1, 2).reshape(B * P, K, d)
        h = self.region_norm(r)
        r = residual(r, self.region_attn(h, h, h))  # r is ours (t was allocated above)
        r = residual(r, self.mlp(self.mlp_norm(r)))
        return r.reshape(B, P, K, d)


class RegionEncoder(nn.Module):
    """Region pooling with anatomy-restricted learned queries, then factorized region-time attention.

    Args:
        region_of_taxel: (C,) long region id of each taxel (K = max + 1 regions, each non-empty).
        dim: d_e.
        heads: attention heads.
        layers: number of :class:`FactorizedRegionLayer` after pooling (may be 0).
        mlp_ratio, dropout: as in the config.
    """

    def __init__(self, region_of_taxel: Tensor, dim: int, heads: int, layers: int, mlp_ratio: float,
                 dropout: float) -> None:
        super().__init__()
        region_of_taxel = region_of_taxel.detach().to(torch.long)
        K = int(region_of_taxel.max()) + 1
        allowed = region_of_taxel[None, :] == torch.arange(K)[:, None]  # (K, C) True = query k may see taxel c
        if not bool(allowed.any(dim=1).all()):
            empty = torch.nonzero(~allowed.any(dim=1)).flatten().tolist()
            raise ValueError(f"RegionEncoder: region(s) {empty} have no taxels; every region needs at least one")
        self.num_regions = K
        self.register_buffer("allowed", allowed, persistent=False)
        self.queries = nn.Parameter(torch.zeros(K, dim))
        nn.init.trunc_normal_(self.queries, std=0.02)
        self.taxel_norm = nn.LayerNorm(dim)
        self.pool_attn = MultiHeadAttention(dim, heads, dropout)
        self.layers = nn.ModuleList(FactorizedRegionLayer(dim, heads, mlp_ratio, dropout) for _ in range(layers))
        self.out_norm = nn.LayerNorm(dim)

    def aggregate(self, s: Tensor) -> Tensor:
        """Seed eq. 1: a_{p,r} = q_r + Attn(q_r, S_{p,I_r}, S_{p,I_r}).

        Args:
            s: (B, P, C, d) taxel-time tokens.

        Returns:
            a: (B, P, K, d); token r depends only on the taxels of region r (and the learned q_r).
        """
        B, P, C, d = s.shape
        h = self.taxel_norm(s).reshape(B * P, C, d)
        a = self.queries + self.pool_attn(self.queries, h, h, attn_mask=self.allowed)
        return a.reshape(B, P, self.num_regions, d)

    def forward(self, s: Tensor) -> Tensor:
        """(B, P, C, d) taxel tokens -> U (B, P, K, d) region-time tokens."""
        u = self.aggregate(s)
        for layer in self.layers:
            u = layer(u)
        return self.out_norm(u)
