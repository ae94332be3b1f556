"""The optimised model code computes the reference formulas (tiny config, real torch, fast).

(1) ``attend``'s batched-matmul path equals SDPA (the reference formula) within 1e-5 in fp32 on
    every attention shape the model uses (time, router send / read-back, masked region pooling,
    region layers, decoder), forward and gradients, masked and unmasked;
(2) the path rule depends on shapes, dtype and grad mode only, and picks what the measurements in
    ``model/attention.py`` say;
(3) ``BiViewTouch.features`` equals a from-scratch functional reference of the architecture (written
    from the state dict with SDPA, separate projections and the pre-optimisation layouts) within
    1e-5 for every decoder / cross-taxel variant, also for the shipped checkpoint; inference
    (no grad: in-place shortcuts) equals the autograd path and never writes into its inputs;
(4) the state dict keys are unchanged (the shipped checkpoint loads strictly);
(5) ``torch.export`` captures ``BiViewTouch`` without graph breaks or data-dependent errors and the
    exported program reproduces eager.
"""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from torch import Tensor

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.resources import model_path
from biview_touch_ros.model import BiViewTouch, ModelConfig
from biview_touch_ros.model.attention import (
    MIN_ROWS,
    SHORT_KEYS,
    MultiHeadAttention,
    attend,
    attention_path,
    softmax_short,
)

TOL = 1e-5


def _randn(*shape: int, seed: int, scale: float = 1.0) -> Tensor:
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed)) * scale


# ---------------------------------------------------------------------------------------- (1) attention
# (N, H, Lq, Lk, E, masked, shared queries): the paper / small configs' sites at batch 1, scaled down in N
SITES = {
    "time_attn_paper": (58, 8, 12, 12, 24, False, False),
    "time_attn_small": (58, 2, 6, 6, 24, False, False),
    "router_send": (24, 8, 10, 290, 24, False, True),
    "router_receive": (24, 8, 290, 10, 24, False, False),
    "region_pool": (12, 2, 11, 290, 24, True, True),
    "region_attn": (24, 8, 11, 11, 24, False, False),
    "short_masked": (16, 2, 12, 12, 8, True, False),
    "decoder": (2, 8, 132, 132, 16, False, False),
}


def _site_inputs(N: int, H: int, Lq: int, Lk: int, E: int, masked: bool, shared: bool, seed: int):
    """Strided (N, H, L, E) head views of fused projections, as MultiHeadAttention passes them."""
    q_src = _randn(1 if shared else N, Lq, H * E, seed=seed, scale=2.0).requires_grad_(True)
    kv_src = _randn(N, Lk, 2 * H * E, seed=seed + 1, scale=2.0).requires_grad_(True)
    mask = None
    if masked:
        mask = _randn(Lq, Lk, seed=seed + 2) > 0.3
        mask[:, seed % Lk] = True  # every query may attend to something
    return q_src, kv_src, mask


def _heads(q_src: Tensor, kv_src: Tensor, N: int, H: int, E: int) -> tuple[Tensor, Tensor, Tensor]:
    q = q_src.unflatten(-1, (H, E)).transpose(-2, -3)
    q = q.expand(N, *q.shape[1:])
    k, v = (t.unflatten(-1, (H, E)).transpose(-2, -3) for t in kv_src.chunk(2, dim=-1))
    return q, k, v


@pytest.mark.parametrize("site", sorted(SITES))
def test_matmul_and_elementwise_paths_equal_sdpa_forward_and_gradients(site: str) -> None:
    N, H, Lq, Lk, E, masked, shared = SITES[site]
    q_src, kv_src, mask = _site_inputs(N, H, Lq, Lk, E, masked, shared, seed=len(site))
    outs, grads = {}, {}
    w = _randn(N, H, Lq, E, seed=7)
    # the elementwise path is the rule's only for short keys (compiled fp32); over 290 keys its summation order
    # differs from SDPA's by ~1e-5 in the gradient, so it is compared where the rule can pick it
    paths = ("sdpa", "matmul", "elementwise") if Lk <= SHORT_KEYS else ("sdpa", "matmul")
    for path in paths:
        q_src.grad = kv_src.grad = None
        q, k, v = _heads(q_src, kv_src, N, H, E)
        if path == "sdpa":  # the reference formula, called directly
            out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        else:
            out = attend(q, k, v, attn_mask=mask, path=path)
        (out * w).sum().backward()
        outs[path], grads[path] = out.detach(), (q_src.grad.clone(), kv_src.grad.clone())
    for path in paths[1:]:
        torch.testing.assert_close(outs[path], outs["sdpa"], atol=TOL, rtol=0)
        for g_got, g_ref in zip(grads[path], grads["sdpa"], strict=True):
            torch.testing.assert_close(g_got, g_ref, atol=TOL * max(1.0, float(g_ref.abs().max())), rtol=0)
    # inference (no grad): the in-place softmax gives the same values, the inputs are untouched
    with torch.no_grad():
        q, k, v = _heads(q_src, kv_src, N, H, E)
        before = (q_src.clone(), kv_src.clone())
        torch.testing.assert_close(attend(q, k, v, attn_mask=mask, path="matmul"), outs["sdpa"], atol=TOL, rtol=0)
        assert torch.equal(q_src, before[0]) and torch.equal(kv_src, before[1])


def test_matmul_path_in_bf16_matches_fp32_to_bf16_rounding() -> None:
    N, H, Lq, Lk, E, _, _ = SITES["time_attn_paper"]
    q_src, kv_src, _ = _site_inputs(N, H, Lq, Lk, E, False, False, seed=3)
    with torch.no_grad():
        ref = attend(*_heads(q_src, kv_src, N, H, E), path="sdpa")
        got = attend(*_heads(q_src.bfloat16(), kv_src.bfloat16(), N, H, E), path="matmul")
        sdpa16 = attend(*_heads(q_src.bfloat16(), kv_src.bfloat16(), N, H, E), path="sdpa")
    assert got.dtype == torch.bfloat16
    err, err_sdpa = float((got.float() - ref).abs().max()), float((sdpa16.float() - ref).abs().max())
    assert err < 0.02 * float(ref.abs().max())  # bf16 inputs: ~3 significant digits
    assert err < 2.0 * err_sdpa + 1e-3  # no worse than the fused kernel in bf16


def test_softmax_short_equals_softmax_and_is_shift_safe() -> None:
    s = _randn(64, 7, seed=0, scale=30.0) + 500.0  # large logits: no overflow thanks to the row max
    ref = torch.softmax(s, dim=-1)
    torch.testing.assert_close(softmax_short(s.clone(), inplace=True), ref, atol=1e-6, rtol=0)
    s2 = s.clone().requires_grad_(True)
    g = _randn(64, 7, seed=1)
    (softmax_short(s2, inplace=False) * g).sum().backward()
    s3 = s.clone().requires_grad_(True)
    (torch.softmax(s3, dim=-1) * g).sum().backward()
    torch.testing.assert_close(s2.grad, s3.grad, atol=1e-6, rtol=0)


def test_attention_path_rule() -> None:
    f32, bf16 = torch.float32, torch.bfloat16
    # fp32 eager: SDPA everywhere (measured faster or equal at every site, forward and backward)
    assert {attention_path(12, 12, f32, g, 55680) for g in (False, True)} == {"sdpa"}
    # fp32 compiled: inductor-fused elementwise attention over short keys, SDPA over long ones
    assert {attention_path(lq, lk, f32, g, 1, compiled=True) for lq, lk in ((6, 6), (290, 6), (11, SHORT_KEYS))
            for g in (False, True)} == {"elementwise"}
    assert attention_path(6, 290, f32, True, 1, compiled=True) == "sdpa"
    assert attention_path(6, 6, bf16, True, 1, compiled=True) == "matmul"  # bf16 keeps its rule
    # bf16 training: the matmul path everywhere
    assert attention_path(132, 132, bf16, True, 2 * 8 * 132) == "matmul"
    # bf16 inference: matmul for many rows over few keys (paper time attention, router read-back) ...
    assert attention_path(12, 12, bf16, False, 580 * 8 * 12) == "matmul"
    assert attention_path(290, 10, bf16, False, 24 * 8 * 290) == "matmul"
    # ... SDPA for long keys (router send, region pooling, decoder) and for few rows
    assert attention_path(10, 290, bf16, False, 24 * 8 * 10) == "sdpa"
    assert attention_path(132, 132, bf16, False, 2 * 8 * 132) == "sdpa"
    assert attention_path(11, 11, bf16, False, 24 * 8 * 11) == "sdpa"
    assert attention_path(12, SHORT_KEYS + 1, bf16, False, 10 * MIN_ROWS) == "sdpa"
    with pytest.raises(ValueError, match="path"):
        q = torch.zeros(1, 1, 2, 4)
        attend(q, q, q, path="flash")


def _traced_ops(fn, *args) -> set[str]:
    """The ops of the FX graph(s) dynamo traces from ``fn(*args)`` (no inductor: a recording backend)."""
    ops: set[str] = set()

    def backend(gm: torch.fx.GraphModule, example_inputs):
        ops.update(str(n.target) for n in gm.graph.nodes if n.op in ("call_function", "call_method"))
        return gm.forward

    torch._dynamo.reset()
    try:
        torch.compile(fn, backend=backend, fullgraph=True)(*args)
    finally:
        torch._dynamo.reset()
    return ops


def test_compiled_fp32_short_key_attention_traces_elementwise_unless_set_to_sdpa(monkeypatch) -> None:
    """Under torch.compile the time attention (6 keys) traces to products and sums, no SDPA call; the
    router send (290 keys) keeps SDPA; ``set_compiled_attention("sdpa")`` restores SDPA (bench --train)."""
    from biview_touch_ros.core.schema import ConfigError
    from biview_touch_ros.model import attention as A
    from biview_touch_ros.train.bench_settings import Candidate

    good = {"name": "c", "dtype": "float32", "threads": 1, "ranks": 1, "compile": True}
    assert Candidate.from_dict(good, "c").compiled_attention == "elementwise"  # the bench's default is the rule's
    with pytest.raises(ConfigError, match=r"compiled_attention: expected one of \['elementwise', 'sdpa'\]"):
        Candidate.from_dict({**good, "compiled_attention": "matmul"}, "c")
    mha = MultiHeadAttention(16, 2)
    short, long = torch.randn(5, 6, 16), torch.randn(5, 290, 16)

    def sdpa_calls(ops: set[str]) -> bool:
        return any("scaled_dot_product_attention" in o for o in ops)

    assert not sdpa_calls(_traced_ops(lambda x: mha(x, x, x), short))
    assert sdpa_calls(_traced_ops(lambda q, x: mha(q, x, x), short, long))
    monkeypatch.setattr(A, "_COMPILED_SHORT_PATH", A._COMPILED_SHORT_PATH)  # restored after the test
    A.set_compiled_attention("sdpa")
    assert sdpa_calls(_traced_ops(lambda x: mha(x, x, x), short))
    with pytest.raises(ValueError, match="compiled attention path must be one of"):
        A.set_compiled_attention("matmul")


def test_mha_group_queries_equal_per_sequence_queries() -> None:
    torch.manual_seed(0)
    mha = MultiHeadAttention(16, 2)
    B, G, R, C = 3, 4, 5, 7
    routers = _randn(G, R, 16, seed=1)
    h = _randn(B * G, C, 16, seed=2)
    expanded = routers.expand(B, G, R, 16).flatten(0, 1)  # the pre-optimisation (B*G, R, d) copy
    torch.testing.assert_close(mha(routers, h, h), mha(expanded, h, h), atol=1e-6, rtol=0)


# ---------------------------------------------------------------------------------------- (3) reference
def reference_features(sd: dict[str, Tensor], cfg: ModelConfig, layout: HandLayout, left: Tensor,
                       right: Tensor) -> tuple[Tensor, Tensor]:
    """BiView-Touch features from the state dict: the architecture's formulas, nothing optimised."""
    B, P, C, K, L = left.shape[0], cfg.num_patches, layout.num_taxels, layout.num_regions, cfg.patch_len
    region = torch.as_tensor(layout.region_of_taxel, dtype=torch.long)

    def lin(x: Tensor, p: str) -> Tensor:
        return F.linear(x, sd[p + ".weight"], sd[p + ".bias"])

    def ln(x: Tensor, p: str) -> Tensor:
        return F.layer_norm(x, (x.shape[-1],), sd[p + ".weight"], sd[p + ".bias"])

    def mlp(x: Tensor, p: str) -> Tensor:
        return lin(F.gelu(lin(x, p + ".net.0")), p + ".net.3")

    def mha(p: str, q_in: Tensor, k_in: Tensor, v_in: Tensor, heads: int, mask: Tensor | None = None) -> Tensor:
        d = q_in.shape[-1]
        W, b = sd[p + ".in_proj.weight"], sd[p + ".in_proj.bias"]
        q, k, v = (F.linear(x, W[i * d:(i + 1) * d], b[i * d:(i + 1) * d]) for i, x in enumerate((q_in, k_in, v_in)))
        q, k, v = (t.unflatten(-1, (heads, -1)).transpose(-2, -3) for t in (q, k, v))
        if q.dim() < k.dim():
            q = q.unsqueeze(0).expand(k.shape[0], *q.shape)
        o = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return lin(o.transpose(-2, -3).flatten(-2), p + ".out_proj")

    d, H = cfg.d_e, cfg.enc_heads
    x = (torch.cat([left, right]) - sd["input_mean"]) / sd["input_std"]
    N = 2 * B
    te = "encoder.taxel_encoder"
    tok = lin(x.reshape(N, P, L, C).transpose(2, 3), te + ".dsw.proj")  # (N, P, C, d)
    tok = tok + sd[te + ".taxel_embed"] + sd[te + ".region_embed"][region] + sd[te + ".time_embed"][:, None, :]
    for i in range(cfg.tsa_blocks):
        p = f"{te}.blocks.{i}"
        t = tok.transpose(1, 2).reshape(N * C, P, d)
        h = ln(t, p + ".time_norm")
        t = t + mha(p + ".time_attn", h, h, h, H)
        t = t + mlp(ln(t, p + ".time_mlp_norm"), p + ".time_mlp")
        s = t.reshape(N, C, P, d).transpose(1, 2).reshape(N * P, C, d)
        h = ln(s, p + ".taxel_norm")
        if cfg.cross_taxel == "router":
            routers = sd[p + ".cross_taxel.routers"].expand(N, P, cfg.routers, d).flatten(0, 1)
            buf = mha(p + ".cross_taxel.send", routers, h, h, H)
            s = s + mha(p + ".cross_taxel.receive", h, buf, buf, H)
        else:
            s = s + mha(p + ".cross_taxel.attn", h, h, h, H)
        s = s + mlp(ln(s, p + ".taxel_mlp_norm"), p + ".taxel_mlp")
        tok = s.reshape(N, P, C, d)
    re = "encoder.region_encoder"
    allowed = region[None, :] == torch.arange(K)[:, None]
    h = ln(tok, re + ".taxel_norm").reshape(N * P, C, d)
    queries = sd[re + ".queries"]
    u = (queries + mha(re + ".pool_attn", queries, h, h, H, mask=allowed)).reshape(N, P, K, d)
    for j in range(cfg.region_layers):
        p = f"{re}.layers.{j}"
        t = u.transpose(1, 2).reshape(N * K, P, d)
        h = ln(t, p + ".time_norm")
        t = t + mha(p + ".time_attn", h, h, h, H)
        r = t.reshape(N, K, P, d).transpose(1, 2).reshape(N * P, K, d)
        h = ln(r, p + ".region_norm")
        r = r + mha(p + ".region_attn", h, h, h, H)
        r = r + mlp(ln(r, p + ".mlp_norm"), p + ".mlp")
        u = r.reshape(N, P, K, d)
    u = ln(u, re + ".out_norm")

    Hd = cfg.dec_heads
    c_xy = torch.as_tensor(layout.region_centroids, dtype=torch.float32) / cfg.fourier_extent  # (K, 2)
    freqs = (2.0 ** torch.arange(cfg.fourier_bands, dtype=torch.float32)) * math.pi
    angles = (c_xy.unsqueeze(-1) * freqs).flatten(-2)
    geo_in = torch.cat([c_xy, angles.sin(), angles.cos()], dim=-1)
    g = "decoder.geometry"
    reg = mlp(geo_in, g + ".centroid_mlp")
    table = ln(sd[g + ".time"][None, :, None, :] + sd[g + ".hand"][:, None, None, :] + reg[None, None], g + ".norm")
    table = table.flatten(1, 2)  # (2, P*K, d_d)
    hand_t = torch.cat([torch.zeros(B, dtype=torch.long), torch.ones(B, dtype=torch.long)])
    g_t, g_s = table[hand_t], table[1 - hand_t]
    xd = lin(u, "decoder.target_proj").flatten(1, 2)
    c = None if cfg.decoder == "within" else lin(torch.cat([u[B:], u[:B]]), "decoder.source_proj").flatten(1, 2)
    for i in range(cfg.dec_blocks):
        p = f"decoder.blocks.{i}"
        h = ln(xd, p + ".self_attn.norm")
        xd = xd + mha(p + ".self_attn.attn", h + g_t, h + g_t, h, Hd)
        if cfg.decoder == "cross":
            src = ln(c, p + ".source.norm_kv")
            xd = xd + mha(p + ".source.attn", ln(xd, p + ".source.norm_q") + g_t, src + g_s, src, Hd)
        elif cfg.decoder == "dense":
            xd = xd + mlp(torch.cat([ln(xd, p + ".source.norm_t"), ln(c, p + ".source.norm_s")], dim=-1),
                          p + ".source.mlp")
        xd = xd + mlp(ln(xd, p + ".mlp_norm"), p + ".mlp")
    r = ln(xd, "decoder.out_norm").unflatten(1, (P, K))
    return r[:B], r[B:]


def _max_diff(a: tuple[Tensor, Tensor], b: tuple[Tensor, Tensor]) -> float:
    return max(float((x - y).abs().max()) for x, y in zip(a, b, strict=True))


@pytest.mark.parametrize("cross_taxel", ["router", "full"])
@pytest.mark.parametrize("decoder", ["cross", "dense", "within"])
def test_features_equal_the_reference_formulas(tiny: ModelConfig, layout: HandLayout, decoder: str,
                                               cross_taxel: str) -> None:
    cfg = tiny.replace(decoder=decoder, cross_taxel=cross_taxel)
    torch.manual_seed(0)
    model = BiViewTouch(cfg, layout).eval()
    model.set_input_stats(_randn(layout.num_taxels, seed=3, scale=0.1), 0.5 + _randn(layout.num_taxels, seed=4).abs())
    left = _randn(3, cfg.window, layout.num_taxels, seed=1, scale=2.0)
    right = _randn(3, cfg.window, layout.num_taxels, seed=2, scale=2.0)
    sd = model.state_dict()
    with torch.no_grad():
        ref = reference_features(sd, cfg, layout, left, right)
        fast = model.features(left, right)
    assert _max_diff(fast, ref) <= TOL
    # the autograd path (no in-place shortcuts) gives the same values, and nothing wrote into the inputs
    before = (left.clone(), right.clone())
    slow = model.features(left, right)
    assert slow[0].requires_grad
    assert _max_diff(tuple(t.detach() for t in slow), fast) <= 1e-6
    assert torch.equal(left, before[0]) and torch.equal(right, before[1])


def test_shipped_checkpoint_loads_strictly_and_matches_the_reference(layout: HandLayout) -> None:
    from biview_touch_ros.serving.checkpoint import build_model, load_checkpoint

    ckpt = load_checkpoint(model_path("biview_small.pt"))
    model = build_model(ckpt, layout).eval()  # strict load: the state dict keys and shapes are unchanged
    assert list(model.state_dict()) == list(ckpt.model_state)
    assert all(model.state_dict()[k].shape == v.shape for k, v in ckpt.model_state.items())
    mean, std = ckpt.model_state["input_mean"], ckpt.model_state["input_std"]
    left = mean + std * _randn(2, ckpt.config.window, layout.num_taxels, seed=5)  # real-ish: the data's statistics
    right = mean + std * _randn(2, ckpt.config.window, layout.num_taxels, seed=6)
    with torch.no_grad():
        assert _max_diff(model.features(left, right), reference_features(ckpt.model_state, ckpt.config, layout,
                                                                          left, right)) <= TOL


# ---------------------------------------------------------------------------------------- (5) export
def test_torch_export_captures_features_without_breaks(tiny: ModelConfig, layout: HandLayout) -> None:
    torch.manual_seed(0)
    model = BiViewTouch(tiny, layout).eval()
    x, y = _randn(1, tiny.window, layout.num_taxels, seed=8), _randn(1, tiny.window, layout.num_taxels, seed=9)
    with torch.no_grad():
        ep = torch.export.export(model, (x, y))  # raises on a data-dependent branch or an unsupported op
        x2 = _randn(1, tiny.window, layout.num_taxels, seed=10, scale=3.0)  # nothing value-dependent baked in
        for a, b in ((x, y), (x2, y)):
            assert _max_diff(ep.module()(a, b), model(a, b)) <= 1e-6
    targets = {str(n.target) for n in ep.graph.nodes if n.op == "call_function"}
    assert not any("_local_scalar_dense" in t or t.startswith("aten.item") for t in targets)  # no tensor -> value
