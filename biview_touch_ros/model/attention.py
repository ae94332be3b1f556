"""Transformer building blocks: multi-head attention, feed-forward MLP, init.

Every attention in the model goes through :func:`attend`: fp32 uses
:func:`torch.nn.functional.scaled_dot_product_attention`; bf16 uses two matmuls with an fp32
softmax, because the CPU flash kernel is slow on the model's many tiny sequences in bf16 (measured
on the small config's shapes, 1 thread, forward + backward: 210 ms SDPA vs 83 ms matmul for
13,920 sequences of length 6; 278 ms vs 45 ms for the router read-back).
Shapes: N independent sequences, Lq query tokens, Lk key/value tokens, width d, H heads, E = d / H.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def attend(q: Tensor, k: Tensor, v: Tensor, attn_mask: Tensor | None = None, dropout_p: float = 0.0) -> Tensor:
    """Scaled dot-product attention: q (..., Lq, E), k / v (..., Lk, E) -> (..., Lq, E).

    ``attn_mask``: bool, True = may attend (broadcastable to (..., Lq, Lk)). fp32 (and anything but
    bf16) goes to SDPA; bf16 to matmuls with the softmax in fp32 (same result to bf16 rounding).
    """
    if q.dtype != torch.bfloat16:
        return F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, dropout_p=dropout_p)
    scores = torch.matmul(q, k.transpose(-1, -2)).float() * (q.shape[-1] ** -0.5)
    if attn_mask is not None:
        scores = scores.masked_fill(~attn_mask, float("-inf"))
    probs = scores.softmax(dim=-1)
    if dropout_p > 0.0:
        probs = F.dropout(probs, dropout_p)
    return torch.matmul(probs.to(v.dtype), v)


class MultiHeadAttention(nn.Module):
    """Multi-head attention with separate query / key / value input streams.

    The three inputs are projected by the three row blocks of one ``in_proj`` linear (d -> 3d: query,
    key, value), so a caller can add positional or geometric terms to the query and key inputs while
    the value input stays pure content (the decoder relies on this). When inputs are the same tensor
    object, their projections are computed in one matmul (self-attention fast path).

    Args:
        dim: model width d.
        heads: number of heads H (d % H == 0).
        dropout: attention-probability dropout, active only in training mode.
    """

    def __init__(self, dim: int, heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"MultiHeadAttention: dim={dim} is not divisible by heads={heads}")
        self.dim, self.heads, self.dropout = dim, heads, dropout
        self.in_proj = nn.Linear(dim, 3 * dim)
        self.out_proj = nn.Linear(dim, dim)

    def _project(self, x: Tensor, first: int, count: int) -> Tensor:
        """Apply row blocks ``first .. first+count-1`` (0 = q, 1 = k, 2 = v) of ``in_proj`` to x (..., d)."""
        d = self.dim
        rows = slice(first * d, (first + count) * d)
        return F.linear(x, self.in_proj.weight[rows], self.in_proj.bias[rows])

    def _split(self, x: Tensor) -> Tensor:
        """(..., L, d) -> (..., H, L, E)."""
        return x.unflatten(-1, (self.heads, -1)).transpose(-2, -3)

    def forward(self, q_in: Tensor, k_in: Tensor, v_in: Tensor, attn_mask: Tensor | None = None) -> Tensor:
        """Attend.

        Args:
            q_in: (N, Lq, d) queries, or (Lq, d) learned queries shared by all N sequences.
            k_in: (N, Lk, d) key inputs.
            v_in: (N, Lk, d) value inputs.
            attn_mask: optional bool (Lq, Lk) or broadcastable to (N, H, Lq, Lk); True = may attend.

        Returns:
            (N, Lq, d).
        """
        if q_in is k_in and k_in is v_in:
            q, k, v = self._project(q_in, 0, 3).chunk(3, dim=-1)
        elif q_in is k_in:
            (q, k), v = self._project(q_in, 0, 2).chunk(2, dim=-1), self._project(v_in, 2, 1)
        elif k_in is v_in:
            q, (k, v) = self._project(q_in, 0, 1), self._project(k_in, 1, 2).chunk(2, dim=-1)
        else:
            q, k, v = self._project(q_in, 0, 1), self._project(k_in, 1, 1), self._project(v_in, 2, 1)
        q, k, v = self._split(q), self._split(k), self._split(v)
        if q.dim() < k.dim():  # shared queries: broadcast over the N sequences without copying
            q = q.unsqueeze(0).expand(k.shape[0], *q.shape)
        if q.dtype != k.dtype:  # e.g. fp32 learned queries against bf16 keys under autocast
            q = q.to(k.dtype)
        drop = self.dropout if self.training else 0.0
        out = attend(q, k, v, attn_mask=attn_mask, dropout_p=drop)
        return self.out_proj(out.transpose(-2, -3).flatten(-2))


class FeedForward(nn.Module):
    """Position-wise MLP: Linear(d, h) -> GELU -> Dropout -> Linear(h, d) -> Dropout, h = round(d * ratio)."""

    def __init__(self, dim: int, ratio: float, dropout: float = 0.0, out_dim: int | None = None,
                 in_dim: int | None = None) -> None:
        super().__init__()
        hidden = max(1, int(round(dim * ratio)))
        self.net = nn.Sequential(
            nn.Linear(in_dim or dim, hidden),
            nn.GELU(),
            nn.Dropout(dropout),
            nn.Linear(hidden, out_dim or dim),
            nn.Dropout(dropout),
        )

    def forward(self, x: Tensor) -> Tensor:
        """(..., in_dim) -> (..., out_dim)."""
        return self.net(x)


def init_transformer_weights(module: nn.Module) -> None:
    """Initialise every ``nn.Linear`` (Xavier-uniform weight, zero bias) and ``nn.LayerNorm`` (1, 0) in ``module``.

    Learned embeddings and tokens are initialised by the modules that own them.
    """
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.xavier_uniform_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.LayerNorm):
            if m.weight is not None:
                nn.init.ones_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
