"""Transformer building blocks: multi-head attention, feed-forward MLP, residual add, init.

Every attention in the model goes through :func:`attend`, which takes one of three paths chosen by
:func:`attention_path` from static shapes, the dtype, the grad mode and whether ``torch.compile`` is
tracing -- never tensor values, so eager, ``torch.compile``, ``torch.export`` and ``torch.jit.trace``
(``openvino.convert_model``) each see one graph per shape (a captured graph is treated as inference):

* ``sdpa``: :func:`torch.nn.functional.scaled_dot_product_attention` on the strided head views of
  the fused projection (no head-split copies; its output layout makes the head merge a view);
* ``matmul``: the head views copied once to (N*H, L, E), scores by one ``baddbmm`` (the 1/sqrt(E)
  scale is its ``alpha``; a boolean (Lq, Lk) mask becomes an additive bias inside it), the softmax
  written out as detached row max, exp, row sum and divide (:func:`softmax_short`; in place when no
  gradient is recorded; bf16 scores are soft-maxed in fp32), then one ``bmm`` with the values;
* ``elementwise``: scores as a broadcast product summed over E, softmax, output as a broadcast product
  summed over the keys (:func:`_attend_elementwise`). Eagerly it would materialise (..., Lq, Lk, E)
  products; under ``torch.compile`` inductor fuses each sum with its product into one loop nest (and
  the backward likewise), so nothing of that size is written and there is no per-(sequence, head)
  kernel call.

The rule (``SHORT_KEYS`` = 32, ``MIN_ROWS`` = 32768):

    fp32 / fp64 under torch.compile (dynamo tracing, not export), Lk <= 32 -> elementwise
    fp32                       -> sdpa
    bf16 / fp16, training      -> matmul                       (autograd records: the old bf16 rule)
    bf16 / fp16, inference     -> matmul if Lk <= 32 and N*H*Lq >= 32768, else sdpa

Why: the model runs thousands of tiny sequences, so attention cost is per-row overhead, not arithmetic; the
per-site timings behind the rule are in ``models/MODEL_CARD.md`` ("Attention paths: measurements") and are
re-measured with ``benchmarks/profile_stages.py --attention``.

In fp32 without autograd recording, in plain eager execution only (:func:`inplace_ok`), the GELU of
:class:`FeedForward`, :func:`residual` adds and the softmax run in place on the module's own fresh
intermediates (fewer large allocations and page faults); bf16 stays out of place.

Shapes: N independent sequences, Lq query tokens, Lk key/value tokens, width d, H heads, E = d / H.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from biview_touch_ros.model.attention_paths import COMPILED_ATTENTION
from biview_touch_ros.model.guards import capturing, eager_shortcuts_enabled

#: Largest key count for which :func:`attend` may use the batched-matmul path (see the module docstring).
SHORT_KEYS = 32
#: Fewest score rows (sequences x heads x queries) for which inference in bf16 uses the matmul path.
MIN_ROWS = 32768

PATHS = ("matmul", "sdpa", "elementwise")
#: What compiled fp32 attention over short keys uses: ``"elementwise"`` (the rule) or ``"sdpa"`` (the
#: path before it; ``bench --train`` candidates with ``compiled_attention: sdpa``). Set per process
#: with :func:`set_compiled_attention` before anything is compiled.
_COMPILED_SHORT_PATH = "elementwise"


def set_compiled_attention(path: str) -> None:
    """Choose the path of compiled fp32 attention over short keys for this process (before compiling):
    ``"elementwise"`` (default) or ``"sdpa"``. Graphs compiled earlier keep the path they were traced with."""
    global _COMPILED_SHORT_PATH
    if path not in COMPILED_ATTENTION:
        raise ValueError(f"compiled attention path must be one of {COMPILED_ATTENTION}, got {path!r}")
    _COMPILED_SHORT_PATH = path


def compiling_for_inductor() -> bool:
    """True while dynamo traces for ``torch.compile`` (not ``torch.export``, whose graphs go to ONNX /
    OpenVINO and keep the SDPA / matmul paths)."""
    return torch.compiler.is_compiling() and not torch.compiler.is_exporting()


def attention_path(lq: int, lk: int, dtype: torch.dtype = torch.float32, grad: bool = False,
                   rows: int | None = None, compiled: bool = False) -> str:
    """The path :func:`attend` takes for ``lq`` queries over ``lk`` keys (the rule; measurements in the
    module docstring). Shapes, dtype, grad mode and ``compiled`` (dynamo is tracing for inductor) only
    -- never tensor values:

    * fp32 (fp64) compiled, lk <= :data:`SHORT_KEYS`: ``"elementwise"`` (``"sdpa"`` after
      :func:`set_compiled_attention` ``("sdpa")``);
    * fp32 (fp64): ``"sdpa"``;
    * bf16 / fp16 while autograd records (``grad``, training): ``"matmul"``;
    * bf16 / fp16 inference: ``"matmul"`` iff lk <= :data:`SHORT_KEYS` and ``rows`` (sequences x
      heads x lq; default lq) >= :data:`MIN_ROWS`, else ``"sdpa"``.
    """
    if dtype == torch.float32 or dtype == torch.float64:
        return _COMPILED_SHORT_PATH if compiled and lk <= SHORT_KEYS else "sdpa"
    if grad:
        return "matmul"
    return "matmul" if lk <= SHORT_KEYS and (lq if rows is None else rows) >= MIN_ROWS else "sdpa"


def recording_grad(*tensors: Tensor) -> bool:
    """True when autograd records an op on ``tensors`` (then no in-place rewrites of intermediates)."""
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


def inplace_ok(*tensors: Tensor) -> bool:
    """In-place rewrites of fp32 intermediates computed from ``tensors`` are allowed: plain eager
    execution (:func:`~biview_touch_ros.model.guards.eager_shortcuts_enabled`), no gradient recorded,
    all fp32 (in bf16 ATen's in-place add / GELU measured slower than out-of-place: module docstring)."""
    return (eager_shortcuts_enabled() and not recording_grad(*tensors)
            and all(t.dtype == torch.float32 for t in tensors))


def softmax_short(scores: Tensor, inplace: bool) -> Tensor:
    """Softmax over the last dim, written out (row max, exp, row sum, divide): fast for short rows.

    The row max is detached (softmax is shift-invariant, so the gradient is unchanged). ``inplace``
    overwrites ``scores`` (only for a fresh intermediate when no gradient is recorded).
    """
    m = scores.detach().amax(dim=-1, keepdim=True)
    if inplace:
        e = scores.sub_(m).exp_()
        return e.div_(e.sum(dim=-1, keepdim=True))
    e = (scores - m).exp()
    return e / e.sum(dim=-1, keepdim=True)


def _attend_matmul(q: Tensor, k: Tensor, v: Tensor, attn_mask: Tensor | None, dropout_p: float) -> Tensor:
    batch = torch.broadcast_shapes(q.shape[:-2], k.shape[:-2])
    Lq, Lk, E = q.shape[-2], k.shape[-2], q.shape[-1]
    q3 = q.expand(*batch, Lq, E).reshape(-1, Lq, E)  # one copy of the head views (none if already laid out)
    k3 = k.expand(*batch, Lk, E).reshape(-1, Lk, E)
    v3 = v.expand(*batch, Lk, v.shape[-1]).reshape(-1, Lk, v.shape[-1])
    scale = E ** -0.5
    if attn_mask is not None and attn_mask.dim() <= 2:  # (Lq, Lk) or (Lk,): an additive bias inside the GEMM
        bias = torch.zeros(attn_mask.shape, dtype=q3.dtype, device=q3.device).masked_fill(~attn_mask, float("-inf"))
        scores = torch.baddbmm(bias.expand(q3.shape[0], Lq, Lk), q3, k3.transpose(1, 2), alpha=scale)
    else:
        scores = torch.baddbmm(q3.new_zeros(()).expand(q3.shape[0], Lq, Lk), q3, k3.transpose(1, 2),
                               beta=0.0, alpha=scale)
        if attn_mask is not None:
            scores = scores.view(*batch, Lq, Lk).masked_fill(~attn_mask, float("-inf")).view(-1, Lq, Lk)
    scores = scores.float()  # bf16 scores are soft-maxed in fp32; either way a fresh tensor of ours
    probs = softmax_short(scores, inplace=inplace_ok(scores))
    if dropout_p > 0.0:
        probs = F.dropout(probs, dropout_p)
    return torch.bmm(probs.to(v3.dtype), v3).view(*batch, Lq, v.shape[-1])


def _attend_elementwise(q: Tensor, k: Tensor, v: Tensor, attn_mask: Tensor | None, dropout_p: float) -> Tensor:
    """Attention as broadcast products and sums (for inductor to fuse; see the module docstring).
    q (..., Lq, E), k / v (..., Lk, E) broadcastable batch dims (expanded views are not copied)."""
    scores = (q.unsqueeze(-2) * k.unsqueeze(-3)).sum(-1) * (q.shape[-1] ** -0.5)  # (..., Lq, Lk)
    if attn_mask is not None:
        scores = scores.masked_fill(~attn_mask, float("-inf"))
    probs = torch.softmax(scores, dim=-1)
    if dropout_p > 0.0:
        probs = F.dropout(probs, dropout_p)
    return (probs.unsqueeze(-1) * v.unsqueeze(-3)).sum(-2)  # (..., Lq, E)


def attend(q: Tensor, k: Tensor, v: Tensor, attn_mask: Tensor | None = None, dropout_p: float = 0.0,
           path: str | None = None) -> Tensor:
    """Scaled dot-product attention: q (..., Lq, E), k / v (..., Lk, E) -> (..., Lq, E).

    Args:
        q, k, v: any strides (e.g. head views of a fused projection); same dtype.
        attn_mask: bool, True = may attend, broadcastable to (..., Lq, Lk).
        dropout_p: dropout on the attention probabilities (pass 0 in eval).
        path: ``"matmul"`` | ``"sdpa"`` | ``"elementwise"`` to force a path; default
            :func:`attention_path` (shapes, dtype, grad mode, compile tracing).
    """
    if path is None:  # a captured graph (export, trace) is an inference graph: grad does not enter
        grad = recording_grad(q, k, v) and not capturing()
        rows = math.prod(torch.broadcast_shapes(q.shape[:-1], k.shape[:-2] + q.shape[-2:-1]))
        path = attention_path(q.shape[-2], k.shape[-2], q.dtype, grad, rows, compiling_for_inductor())
    if path == "sdpa":
        return F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, dropout_p=dropout_p)
    if path == "elementwise":
        return _attend_elementwise(q, k, v, attn_mask, dropout_p)
    if path != "matmul":
        raise ValueError(f"attend: path must be one of {PATHS} or None, got {path!r}")
    return _attend_matmul(q, k, v, attn_mask, dropout_p)


class MultiHeadAttention(nn.Module):
    """Multi-head attention with separate query / key / value input streams.

    The three inputs are projected by the three row blocks of one ``in_proj`` linear (d -> 3d: query,
    key, value), so a caller can add positional or geometric terms to the query and key inputs while
    the value input stays pure content (the decoder relies on this). When inputs are the same tensor
    object, their projections are computed in one matmul (self-attention fast path).

    Queries may be shared: ``q_in`` of shape (Lq, d) is used by all N sequences, and ``q_in`` of shape
    (G, Lq, d) with N = B * G sequences gives sequence b * G + g the queries of group g (the router
    tokens of one patch for every window). Shared queries are projected once, not once per sequence.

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
        if first == 0 and count == 3:
            return self.in_proj(x)
        rows = slice(first * d, (first + count) * d)
        return F.linear(x, self.in_proj.weight[rows], self.in_proj.bias[rows])

    def _split(self, x: Tensor) -> Tensor:
        """(..., L, d) -> (..., H, L, E) (a strided view)."""
        return x.unflatten(-1, (self.heads, -1)).transpose(-2, -3)

    def forward(self, q_in: Tensor, k_in: Tensor, v_in: Tensor, attn_mask: Tensor | None = None) -> Tensor:
        """Attend.

        Args:
            q_in: (N, Lq, d) queries, or shared queries: (Lq, d) for all N, or (G, Lq, d) with N % G == 0.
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
        n = k.shape[0]
        if q.dim() < k.dim():  # (H, Lq, E) shared by all N sequences: broadcast without copying
            q = q.unsqueeze(0).expand(n, *q.shape)
        elif q.shape[0] != n:  # (G, H, Lq, E) per group of sequences: sequence b * G + g uses group g
            g = q.shape[0]
            q = q.unsqueeze(0).expand(n // g, *q.shape).reshape(n, *q.shape[1:])
        if q.dtype != k.dtype:  # e.g. fp32 learned queries against bf16 keys under autocast
            q = q.to(k.dtype)
        drop = self.dropout if self.training else 0.0
        out = attend(q, k, v, attn_mask=attn_mask, dropout_p=drop)
        return self.out_proj(out.transpose(-2, -3).flatten(-2))


def residual(x: Tensor, update: Tensor) -> Tensor:
    """x + update, the same value and dtype as ``x + update``; written into ``x`` (which the caller must
    own) when no gradient is recorded, ``update`` broadcasts to ``x`` and the promoted dtype is x's."""
    if (not inplace_ok(x, update) or torch.result_type(x, update) != x.dtype
            or torch.broadcast_shapes(x.shape, update.shape) != x.shape):
        return x + update
    return x.add_(update)


class FeedForward(nn.Module):
    """Position-wise MLP: Linear(d, h) -> GELU -> Dropout -> Linear(h, d) -> Dropout, h = round(d * ratio).

    Without autograd recording (inference, the EMA teacher) the GELU runs in place on the hidden
    activation, which saves the largest allocation of the encoder (tokens x h) per call.
    """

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
        fc1, act, drop1, fc2, drop2 = self.net
        if self.training or not inplace_ok(x, fc1.weight):
            return self.net(x)
        h = fc1(x)
        if act.approximate == "none" and h.dtype in (torch.float32, torch.bfloat16):
            h = torch.ops.aten.gelu_(h)
        else:
            h = act(h)
        return fc2(h)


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
