"""Canonical anatomy-aware encoder E_theta: taxel encoder (DSW + two-stage attention) + region encoder.

Taxel encoder (CrossFormer): DSW patch embedding (B, T, C) -> (B, P, C, d_e); masked target patches
are replaced by one shared learned mask token; learned taxel (C, d_e), region (K, d_e, indexed by the
taxel's region) and temporal (P, d_e) embeddings are added; ``tsa_blocks`` two-stage-attention
blocks follow (stage 1: attention over P per taxel; stage 2: attention over the C taxels per patch,
full or through ``routers`` learned router tokens). All blocks are pre-LN residual.

Shapes: B batch, T frames, C taxels, P patches, K regions, R routers, d = d_e.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.model.attention import FeedForward, MultiHeadAttention, init_transformer_weights, residual
from biview_touch_ros.model.config import ModelConfig
from biview_touch_ros.model.embedding import DSWEmbedding
from biview_touch_ros.model.region import RegionEncoder


def check_window(x: Tensor, window: int, num_taxels: int, name: str = "x") -> None:
    """Raise TypeError (not a tensor) or ValueError (wrong shape / dtype) unless ``x`` is a floating (B, T, C)."""
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape (B, {window}, {num_taxels}), got {type(x).__name__}")
    if x.dim() != 3 or x.shape[1] != window or x.shape[2] != num_taxels:
        raise ValueError(f"{name} must have shape (B, T={window}, C={num_taxels}), got {tuple(x.shape)}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")


def check_region_mask(mask: Tensor, batch: int, num_patches: int, num_regions: int, name: str = "mask") -> None:
    """Raise ValueError unless ``mask`` is a bool (B, P, K) tensor."""
    if not isinstance(mask, Tensor) or mask.dtype != torch.bool:
        got = mask.dtype if isinstance(mask, Tensor) else type(mask).__name__
        raise ValueError(f"{name} must be a bool tensor (B, P={num_patches}, K={num_regions}), got {got}")
    if tuple(mask.shape) != (batch, num_patches, num_regions):
        raise ValueError(f"{name} must have shape (B={batch}, P={num_patches}, K={num_regions}), "
                         f"got {tuple(mask.shape)}")


class RouterCrossTaxel(nn.Module):
    """CrossFormer router attention over taxels: R learned routers per patch gather from the C taxels,
    then every taxel reads back from the R router buffers (cost O(C R) instead of O(C^2))."""

    def __init__(self, num_patches: int, routers: int, dim: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.routers = nn.Parameter(torch.zeros(num_patches, routers, dim))
        nn.init.trunc_normal_(self.routers, std=0.02)
        self.send = MultiHeadAttention(dim, heads, dropout)
        self.receive = MultiHeadAttention(dim, heads, dropout)

    def forward(self, h: Tensor, batch: int) -> Tensor:
        """h (B*P, C, d) normalized taxel tokens -> (B*P, C, d) update."""
        # the (P, R, d) routers are shared queries: sequence b * P + p reads patch p's routers, which
        # are projected once per call instead of once per window (no (B*P, R, d) copy either)
        buffer = self.send(self.routers, h, h)  # (B*P, R, d)
        return self.receive(h, buffer, buffer)


class FullCrossTaxel(nn.Module):
    """Full self-attention over the C taxels of each patch."""

    def __init__(self, dim: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.attn = MultiHeadAttention(dim, heads, dropout)

    def forward(self, h: Tensor, batch: int) -> Tensor:
        """h (B*P, C, d) normalized taxel tokens -> (B*P, C, d) update."""
        return self.attn(h, h, h)


class TwoStageAttentionBlock(nn.Module):
    """CrossFormer TSA block: cross-time attention + MLP, then cross-taxel attention + MLP (pre-LN)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d, heads, drop = cfg.d_e, cfg.enc_heads, cfg.dropout
        self.time_norm = nn.LayerNorm(d)
        self.time_attn = MultiHeadAttention(d, heads, drop)
        self.time_mlp_norm = nn.LayerNorm(d)
        self.time_mlp = FeedForward(d, cfg.mlp_ratio, drop)
        self.taxel_norm = nn.LayerNorm(d)
        if cfg.cross_taxel == "router":
            self.cross_taxel: nn.Module = RouterCrossTaxel(cfg.num_patches, cfg.routers, d, heads, drop)
        else:
            self.cross_taxel = FullCrossTaxel(d, heads, drop)
        self.taxel_mlp_norm = nn.LayerNorm(d)
        self.taxel_mlp = FeedForward(d, cfg.mlp_ratio, drop)

    def forward(self, s: Tensor) -> Tensor:
        """(B, P, C, d) -> (B, P, C, d).

        Two layout changes per block ((B, P, C) -> (B, C, P) and back), each one copy; the first
        residual allocates (``t`` may be a view of the input ``s``), the later ones are in place
        when no gradient is recorded (:func:`~biview_touch_ros.model.attention.residual`).

        Kept after measuring: the two copies (paper, batch 1: 1.3 M values each, 1-2 ms of the
        block's ~75 ms bf16 / ~157 ms fp32 on one core). Any other token layout leaves one of the
        two stages with batch dims that do not collapse into one (so its batched matmuls would
        copy the same bytes), and running the block depth-first over chunks of sequences to stay
        in L2 was slower (fp32 157 -> 177-208 ms, bf16 76 -> 74-108 ms for chunks of 32-290
        taxel sequences: the GEMMs lose more with the smaller M than the memory traffic saves).
        """
        B, P, C, d = s.shape
        t = s.transpose(1, 2).reshape(B * C, P, d)  # stage 1: sequences over time, one per taxel
        h = self.time_norm(t)
        t = t + self.time_attn(h, h, h)
        t = residual(t, self.time_mlp(self.time_mlp_norm(t)))
        x = t.view(B, C, P, d).transpose(1, 2).reshape(B * P, C, d)  # stage 2: over taxels, one per patch
        x = residual(x, self.cross_taxel(self.taxel_norm(x), B))
        x = residual(x, self.taxel_mlp(self.taxel_mlp_norm(x)))
        return x.reshape(B, P, C, d)


class TaxelEncoder(nn.Module):
    """DSW embedding + mask token + learned embeddings + TSA blocks: x_n (B, T, C) -> S (B, P, C, d_e)."""

    def __init__(self, cfg: ModelConfig, region_of_taxel: Tensor) -> None:
        super().__init__()
        C = int(region_of_taxel.shape[0])
        K = int(region_of_taxel.max()) + 1
        d = cfg.d_e
        self.register_buffer("region_of_taxel", region_of_taxel.detach().to(torch.long), persistent=False)
        self.dsw = DSWEmbedding(cfg.patch_len, d)
        self.taxel_embed = nn.Parameter(torch.zeros(C, d))
        self.region_embed = nn.Parameter(torch.zeros(K, d))
        self.time_embed = nn.Parameter(torch.zeros(cfg.num_patches, d))
        self.mask_token = nn.Parameter(torch.zeros(d))
        for p in (self.taxel_embed, self.region_embed, self.time_embed, self.mask_token):
            nn.init.trunc_normal_(p, std=0.02)
        self.blocks = nn.ModuleList(TwoStageAttentionBlock(cfg) for _ in range(cfg.tsa_blocks))

    def forward(self, x_n: Tensor, mask: Tensor | None = None) -> Tensor:
        """x_n (B, T, C) normalized; mask (B, P, K) bool (True = hidden) or None -> S (B, P, C, d_e).

        A masked (p, k) replaces the patch tokens of all of region k's taxels at patch p by the mask
        token before any embedding is added, so the hidden values cannot reach the output.
        """
        tokens = self.dsw(x_n)  # (B, P, C, d), a fresh tensor
        if mask is not None:
            hidden = mask.index_select(2, self.region_of_taxel).unsqueeze(-1)  # (B, P, C, 1)
            tokens = torch.where(hidden, self.mask_token.to(tokens.dtype), tokens)
        position = self.taxel_embed + self.region_embed[self.region_of_taxel]  # (C, d)
        position = position + self.time_embed[:, None, :]  # (P, C, d): one pass over the tokens, not two
        tokens = residual(tokens, position)
        for block in self.blocks:
            tokens = block(tokens)
        return tokens


class TactileEncoder(nn.Module):
    """Student encoder E_theta (the EMA teacher deep-copies this module): x_n (B, T, C) -> U (B, P, K, d_e).

    Args:
        cfg: model config (uses window, patch_len, d_e, enc_heads, tsa_blocks, cross_taxel, routers,
            region_layers, mlp_ratio, dropout).
        layout: the glove layout (C taxels, K regions, region of each taxel).
    """

    def __init__(self, cfg: ModelConfig, layout: HandLayout) -> None:
        super().__init__()
        self.window, self.num_patches = cfg.window, cfg.num_patches
        self.num_taxels, self.num_regions = layout.num_taxels, layout.num_regions
        region_of_taxel = torch.as_tensor(layout.region_of_taxel, dtype=torch.long)
        self.taxel_encoder = TaxelEncoder(cfg, region_of_taxel)
        self.region_encoder = RegionEncoder(region_of_taxel, cfg.d_e, cfg.enc_heads, cfg.region_layers,
                                            cfg.mlp_ratio, cfg.dropout)
        init_transformer_weights(self)

    def _check(self, x_n: Tensor, mask: Tensor | None) -> None:
        check_window(x_n, self.window, self.num_taxels, "x_n")
        if mask is not None:
            check_region_mask(mask, x_n.shape[0], self.num_patches, self.num_regions)

    def taxel_tokens(self, x_n: Tensor, mask: Tensor | None = None) -> Tensor:
        """x_n (B, T, C), mask (B, P, K) bool | None -> taxel-time tokens S (B, P, C, d_e)."""
        self._check(x_n, mask)
        return self.taxel_encoder(x_n, mask)

    def forward(self, x_n: Tensor, mask: Tensor | None = None) -> Tensor:
        """x_n (B, T, C), mask (B, P, K) bool | None -> region-time tokens U (B, P, K, d_e)."""
        return self.region_encoder(self.taxel_tokens(x_n, mask))
