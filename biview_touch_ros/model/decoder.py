"""Decoders D_phi: region-time encodings U (B, P, K, d_e) -> decoder tokens R (B, P, K, d_d).

All three share: role projection Pi_t (Linear d_e -> d_d) of the target, a shared decoder mask token
that replaces masked target locations after Pi_t, the geometry embedding g^h_{p,r} (seed eq. 2),
``dec_blocks`` pre-LN residual blocks over the P*K target tokens, and a final LayerNorm.

Every block starts with target self-attention over all P*K target tokens, with the target geometry
G^t added to its query and key inputs (values: target features only), and ends with an MLP. The middle
sub-layer differs:

* :class:`InteractionDecoder` (``cross``, BiView-Touch): target -> source cross-attention over all
  P*K source tokens C^s = Pi_s(U^s). Queries: LN(x) + G^t; keys: LN(C^s) + G^s; values: LN(C^s) --
  geometry reaches only the query and key streams, the values are tactile features only.
* :class:`DenseFusionDecoder` (``dense``): no cross-attention; each target token x_{p,k} is updated by
  an MLP over the concatenation [LN(x_{p,k}); LN(C^s_{p,k})] of the target token and the source token
  at the same (patch, region) location: x <- x + MLP([.;.]) with MLP 2*d_d -> mlp_ratio*d_d -> d_d.
  The pairing by location is a fixed homologous correspondence; no source geometry is used.
* :class:`WithinHandDecoder` (``within``): no source input and no middle sub-layer.

Layout counterfactual (``source_perm``): the encoded source contents are permuted across regions,
U^s'[:, :, k] = U^s[:, :, perm[k]], before Pi_s, while G^s stays at the original region positions.

Shapes: B batch, P patches, K regions, N = P * K tokens, d = d_d.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.model.attention import FeedForward, MultiHeadAttention, init_transformer_weights, residual
from biview_touch_ros.model.config import ModelConfig
from biview_touch_ros.model.embedding import GeometryEmbedding
from biview_touch_ros.model.guards import value_checks_enabled


# ---------------------------------------------------------------------------------------- sub-layers
class GeometricSelfAttention(nn.Module):
    """x <- x + Attn(LN(x) + g, LN(x) + g, LN(x)) over the N target tokens."""

    def __init__(self, dim: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.attn = MultiHeadAttention(dim, heads, dropout)

    def forward(self, x: Tensor, g: Tensor) -> Tensor:
        """x, g (B, N, d) -> (B, N, d)."""
        h = self.norm(x)
        qk = h + g
        return x + self.attn(qk, qk, h)


class GeometricCrossAttention(nn.Module):
    """x <- x + Attn(LN_q(x) + g_t, LN_s(c) + g_s, LN_s(c)): geometry on queries and keys only."""

    def __init__(self, dim: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.attn = MultiHeadAttention(dim, heads, dropout)

    def forward(self, x: Tensor, g_t: Tensor, c: Tensor, g_s: Tensor) -> Tensor:
        """x, g_t (B, N, d) target; c, g_s (B, N, d) source -> (B, N, d)."""
        src = self.norm_kv(c)
        return x + self.attn(self.norm_q(x) + g_t, src + g_s, src)


class DenseFusion(nn.Module):
    """x_i <- x_i + MLP([LN_t(x_i); LN_s(c_i)]) for each location i (same patch and region)."""

    def __init__(self, dim: int, mlp_ratio: float, dropout: float) -> None:
        super().__init__()
        self.norm_t = nn.LayerNorm(dim)
        self.norm_s = nn.LayerNorm(dim)
        self.mlp = FeedForward(dim, mlp_ratio, dropout, in_dim=2 * dim)

    def forward(self, x: Tensor, g_t: Tensor, c: Tensor, g_s: Tensor) -> Tensor:
        """x (B, N, d) target, c (B, N, d) source (g_t, g_s unused) -> (B, N, d)."""
        return x + self.mlp(torch.cat([self.norm_t(x), self.norm_s(c)], dim=-1))


class DecoderBlock(nn.Module):
    """Self-attention, optional source sub-layer (``cross`` | ``dense`` | None), MLP."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, dropout: float, source: str | None) -> None:
        super().__init__()
        self.self_attn = GeometricSelfAttention(dim, heads, dropout)
        if source == "cross":
            self.source: nn.Module | None = GeometricCrossAttention(dim, heads, dropout)
        elif source == "dense":
            self.source = DenseFusion(dim, mlp_ratio, dropout)
        elif source is None:
            self.source = None
        else:
            raise ValueError(f"DecoderBlock: source sub-layer must be 'cross', 'dense' or None, got {source!r}")
        self.mlp_norm = nn.LayerNorm(dim)
        self.mlp = FeedForward(dim, mlp_ratio, dropout)

    def forward(self, x: Tensor, g_t: Tensor, c: Tensor | None = None, g_s: Tensor | None = None) -> Tensor:
        """x, g_t (B, N, d); c, g_s (B, N, d) or None (within-hand) -> (B, N, d)."""
        x = self.self_attn(x, g_t)  # a new tensor: the in-place residual below never touches the input
        if self.source is not None:
            x = self.source(x, g_t, c, g_s)
        return residual(x, self.mlp(self.mlp_norm(x)))


# ---------------------------------------------------------------------------------------- helpers
def permute_source_regions(u: Tensor, perm: Tensor) -> Tensor:
    """Region-content permutation u'[:, :, k] = u[:, :, perm[k]].

    Args:
        u: (B, P, K, d).
        perm: (K,) shared or (B, K) per-sample long permutations of 0..K-1.
    """
    if perm.dim() == 1:
        return u.index_select(2, perm)
    B, P, K, d = u.shape
    return torch.gather(u, 2, perm[:, None, :, None].expand(B, P, K, d))


def check_permutation(perm: Tensor, batch: int, num_regions: int) -> Tensor:
    """Validate ``source_perm``: integer (K,) or (B, K), every row a permutation of 0..K-1; returns it as long."""
    if not isinstance(perm, Tensor) or perm.is_floating_point() or perm.dtype == torch.bool:
        raise ValueError(f"source_perm must be an integer tensor (K={num_regions},) or (B={batch}, K), got "
                         f"{perm.dtype if isinstance(perm, Tensor) else type(perm).__name__}")
    if perm.shape not in ((num_regions,), (batch, num_regions)):
        raise ValueError(f"source_perm must have shape (K={num_regions},) or (B={batch}, K={num_regions}), "
                         f"got {tuple(perm.shape)}")
    perm = perm.to(torch.long)
    ident = torch.arange(num_regions, device=perm.device)
    if value_checks_enabled() and not bool((perm.sort(dim=-1).values == ident).all()):
        raise ValueError(f"source_perm rows must each be a permutation of 0..{num_regions - 1}, got {perm.tolist()}")
    return perm


def check_hand(hand_t: Tensor, batch: int) -> Tensor:
    """Validate ``hand_t``: integer (B,) with values 0 (left) or 1 (right); returns it as long."""
    if not isinstance(hand_t, Tensor) or hand_t.is_floating_point() or hand_t.dtype == torch.bool:
        raise ValueError(f"hand_t must be an integer tensor (B={batch},) of 0=left / 1=right, got "
                         f"{hand_t.dtype if isinstance(hand_t, Tensor) else type(hand_t).__name__}")
    if tuple(hand_t.shape) != (batch,):
        raise ValueError(f"hand_t must have shape (B={batch},), got {tuple(hand_t.shape)}")
    hand_t = hand_t.to(torch.long)
    if value_checks_enabled() and bool(((hand_t < 0) | (hand_t > 1)).any()):
        raise ValueError(f"hand_t values must be 0 (left) or 1 (right), got {hand_t.tolist()}")
    return hand_t


# ---------------------------------------------------------------------------------------- decoders
class _GeometryDecoder(nn.Module):
    """Shared machinery of the three decoders; ``source`` selects the middle sub-layer."""

    source_kind: str | None = None

    def __init__(self, cfg: ModelConfig, layout: HandLayout) -> None:
        super().__init__()
        d = cfg.d_d
        self.num_patches, self.num_regions, self.d_e = cfg.num_patches, layout.num_regions, cfg.d_e
        self.target_proj = nn.Linear(cfg.d_e, d)  # Pi_t
        self.source_proj = nn.Linear(cfg.d_e, d) if self.source_kind is not None else None  # Pi_s
        self.mask_token = nn.Parameter(torch.zeros(d))
        nn.init.trunc_normal_(self.mask_token, std=0.02)
        centroids = torch.as_tensor(layout.region_centroids, dtype=torch.float32)
        self.geometry = GeometryEmbedding(cfg.num_patches, d, centroids, cfg.fourier_bands, cfg.fourier_extent)
        self.blocks = nn.ModuleList(
            DecoderBlock(d, cfg.dec_heads, cfg.mlp_ratio, cfg.dropout, self.source_kind) for _ in range(cfg.dec_blocks)
        )
        self.out_norm = nn.LayerNorm(d)
        init_transformer_weights(self)

    def _check_encoding(self, u: Tensor, name: str, batch: int | None = None) -> None:
        want = (self.num_patches, self.num_regions, self.d_e)
        if not isinstance(u, Tensor) or u.dim() != 4 or tuple(u.shape[1:]) != want:
            got = tuple(u.shape) if isinstance(u, Tensor) else type(u).__name__
            raise ValueError(f"{name} must have shape (B, P={want[0]}, K={want[1]}, d_e={want[2]}), got {got}")
        if batch is not None and u.shape[0] != batch:
            raise ValueError(f"{name} batch size {u.shape[0]} does not match u_t batch size {batch}")

    def forward(self, u_t: Tensor, u_s: Tensor | None, hand_t: Tensor, mask: Tensor | None = None,
                source_perm: Tensor | None = None) -> Tensor:
        """Decode the target hand given (optionally) the contralateral source.

        Args:
            u_t: (B, P, K, d_e) target encoding.
            u_s: (B, P, K, d_e) source encoding; must be None for the within-hand decoder.
            hand_t: (B,) long target hand id (0 = left, 1 = right); the source hand is 1 - hand_t.
            mask: (B, P, K) bool, True = target location replaced by the decoder mask token after Pi_t.
            source_perm: (K,) or (B, K) long region-content permutation of the source (see module doc).

        Returns:
            R: (B, P, K, d_d).
        """
        self._check_encoding(u_t, "u_t")
        B, P, K, _ = u_t.shape
        hand_t = check_hand(hand_t, B)
        if self.source_kind is None:
            if u_s is not None or source_perm is not None:
                raise ValueError("the within-hand decoder takes no source: pass u_s=None and source_perm=None")
        else:
            if u_s is None:
                raise ValueError(f"the '{self.source_kind}' decoder needs the source encoding u_s (B, P, K, d_e)")
            self._check_encoding(u_s, "u_s", B)
        if mask is not None:
            if not isinstance(mask, Tensor) or mask.dtype != torch.bool or tuple(mask.shape) != (B, P, K):
                got = (mask.dtype, tuple(mask.shape)) if isinstance(mask, Tensor) else type(mask).__name__
                raise ValueError(f"mask must be a bool tensor (B={B}, P={P}, K={K}), got {got}")

        table = self.geometry.table().flatten(1, 2)  # (2, N, d)
        g_t = table[hand_t]
        x = self.target_proj(u_t)
        if mask is not None:
            x = torch.where(mask.unsqueeze(-1), self.mask_token.to(x.dtype), x)
        x = x.flatten(1, 2)  # (B, N, d)
        c = g_s = None
        if self.source_proj is not None:
            if source_perm is not None:
                u_s = permute_source_regions(u_s, check_permutation(source_perm, B, K))
            c = self.source_proj(u_s).flatten(1, 2)
            g_s = table[1 - hand_t]
        for block in self.blocks:
            x = block(x, g_t, c, g_s)
        return self.out_norm(x).unflatten(1, (P, K))


class InteractionDecoder(_GeometryDecoder):
    """BiView-Touch geometry-conditioned interaction decoder D^g_phi (target self-attn + cross-attn + MLP)."""

    source_kind = "cross"


class DenseFusionDecoder(_GeometryDecoder):
    """Dense-fusion baseline: cross-attention replaced by an MLP over [target; source] tokens per location."""

    source_kind = "dense"


class WithinHandDecoder(_GeometryDecoder):
    """Within-hand baseline D^wh_phi: geometry-conditioned self-attention + MLP blocks, no source."""

    source_kind = None


DECODERS: dict[str, type[_GeometryDecoder]] = {
    "cross": InteractionDecoder,
    "dense": DenseFusionDecoder,
    "within": WithinHandDecoder,
}


def build_decoder(cfg: ModelConfig, layout: HandLayout) -> nn.Module:
    """The decoder selected by ``cfg.decoder``."""
    return DECODERS[cfg.decoder](cfg, layout)
