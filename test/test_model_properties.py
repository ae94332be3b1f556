"""Structural properties of BiView-Touch that the method depends on (tiny config, real torch).

(1) hidden target content cannot reach the student's prediction; the source does;
(2) region queries see only their own region's taxels;
(3) decoder geometry reaches only the queries and keys of cross-attention, never its values;
(4) the layout counterfactual permutes source contents with geometry fixed (identity = no-op);
(5) the batched bimanual path equals separate per-hand / per-direction calls.
"""

from __future__ import annotations

import copy

import pytest
import torch

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.model import BiViewTouch, ModelConfig
from biview_touch_ros.model.decoder import GeometricCrossAttention, permute_source_regions

B = 2


def _model(cfg: ModelConfig, layout: HandLayout, seed: int = 0) -> BiViewTouch:
    torch.manual_seed(seed)
    return BiViewTouch(cfg, layout).eval()


def _randn(*shape: int, seed: int) -> torch.Tensor:
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed))


def _functional_mask(cfg: ModelConfig, layout: HandLayout) -> torch.Tensor:
    """(B, P, K): sample 0 hides the thumb+thenar group, sample 1 index+middle; plus distractor patches."""
    names = layout.region_names
    mask = torch.zeros(B, cfg.num_patches, layout.num_regions, dtype=torch.bool)
    mask[0, :, [names.index("thumb"), names.index("proximal_thenar")]] = True
    mask[1, :, [names.index("index"), names.index("middle")]] = True
    mask[0, 3, names.index("ring")] = True
    mask[1, 7:9, names.index("distal_ulnar")] = True
    return mask


def _frames_of(mask: torch.Tensor, cfg: ModelConfig, layout: HandLayout) -> torch.Tensor:
    """(B, P, K) region-patch mask -> (B, T, C) bool over the raw frames/taxels it hides."""
    per_taxel = mask[:, :, torch.as_tensor(layout.region_of_taxel)]  # (B, P, C)
    return per_taxel.repeat_interleave(cfg.patch_len, dim=1)  # (B, T, C)


def _student(model: BiViewTouch, x_t: torch.Tensor, x_s: torch.Tensor | None, hand: torch.Tensor,
             mask: torch.Tensor) -> torch.Tensor:
    u_t = model.encode(model.normalize(x_t), mask)
    u_s = None if x_s is None else model.encode(model.normalize(x_s))
    return model.predict_latent(model.decode(u_t, u_s, hand, mask=mask))


# ---------------------------------------------------------------------------------------- (1)
@pytest.mark.parametrize("decoder", ["cross", "dense", "within"])
@pytest.mark.parametrize("cross_taxel", ["full", "router"])
def test_hidden_target_content_cannot_influence_prediction(tiny: ModelConfig, layout: HandLayout, decoder: str,
                                                           cross_taxel: str) -> None:
    cfg = tiny.replace(decoder=decoder, cross_taxel=cross_taxel)
    model = _model(cfg, layout)
    model.set_input_stats(_randn(layout.num_taxels, seed=9), 1.0 + _randn(layout.num_taxels, seed=8).abs())
    T, C = cfg.window, layout.num_taxels
    x_t, x_s = _randn(B, T, C, seed=1), _randn(B, T, C, seed=2)
    hand = torch.tensor([0, 1])
    mask = _functional_mask(cfg, layout)
    hidden = _frames_of(mask, cfg, layout)
    source = None if decoder == "within" else x_s
    with torch.no_grad():
        z = _student(model, x_t, source, hand, mask)
        # hidden target frames replaced by large garbage: bit-identical prediction
        z_hidden = _student(model, torch.where(hidden, 100.0 * _randn(B, T, C, seed=3), x_t), source, hand, mask)
        # the same perturbation on visible target frames must matter (the test can fail)
        z_visible = _student(model, torch.where(~hidden, x_t + _randn(B, T, C, seed=4), x_t), source, hand, mask)
    assert hidden.any() and (~hidden).any()
    assert torch.equal(z_hidden, z)
    assert (z_visible - z).abs().max() > 1e-4
    if decoder != "within":
        with torch.no_grad():
            z_src = _student(model, x_t, x_s + _randn(B, T, C, seed=5), hand, mask)
        masked_change = (z_src - z).abs()[mask]
        assert masked_change.max() > 1e-4  # the source informs the masked target tokens


# ---------------------------------------------------------------------------------------- (2)
@pytest.mark.parametrize("cross_taxel", ["full", "router"])
def test_region_queries_see_only_their_own_taxels(tiny: ModelConfig, layout: HandLayout, cross_taxel: str) -> None:
    model = _model(tiny.replace(cross_taxel=cross_taxel), layout)
    region_encoder = model.encoder.region_encoder
    P, C, K, d = tiny.num_patches, layout.num_taxels, layout.num_regions, tiny.d_e
    s = _randn(B, P, C, d, seed=1)
    with torch.no_grad():
        a = region_encoder.aggregate(s)
        for r in range(K):
            s2 = s.clone()
            taxels = torch.as_tensor(layout.taxels_of_region(r))
            s2[:, :, taxels] += 3.0 * _randn(B, P, len(taxels), d, seed=10 + r)
            diff = (region_encoder.aggregate(s2) - a).abs().amax(dim=(0, 1, 3))  # (K,)
            assert diff[r] > 1e-3, f"region {r} did not react to its own taxels"
            others = torch.cat([diff[:r], diff[r + 1:]])
            assert torch.equal(others, torch.zeros(K - 1)), f"perturbing region {r} leaked into {others}"


def test_region_aggregation_mask_matches_layout(tiny: ModelConfig, layout: HandLayout) -> None:
    allowed = _model(tiny, layout).encoder.region_encoder.allowed
    expected = torch.zeros(layout.num_regions, layout.num_taxels, dtype=torch.bool)
    for r in range(layout.num_regions):
        expected[r, torch.as_tensor(layout.taxels_of_region(r))] = True
    assert torch.equal(allowed, expected)


# ---------------------------------------------------------------------------------------- (3)
@pytest.mark.parametrize("zero_source", [False, True])
def test_geometry_reaches_only_cross_attention_queries_and_keys(tiny: ModelConfig, layout: HandLayout,
                                                                zero_source: bool) -> None:
    model = _model(tiny, layout)
    dec = model.decoder
    P, K, d_e = tiny.num_patches, layout.num_regions, tiny.d_e
    u_t = _randn(B, P, K, d_e, seed=1)
    u_s = torch.zeros(B, P, K, d_e) if zero_source else _randn(B, P, K, d_e, seed=2)
    if zero_source:
        with torch.no_grad():
            dec.source_proj.bias.copy_(_randn(tiny.d_d, seed=4))
    hand = torch.tensor([0, 0])  # both targets are left hands, so the source geometry is that of hand 1
    crosses = [blk.source for blk in dec.blocks]
    assert all(isinstance(c, GeometricCrossAttention) for c in crosses)

    captured: list[tuple[torch.Tensor, ...]] = []
    hooks = [c.attn.register_forward_pre_hook(lambda _m, args: captured.append(tuple(a.clone() for a in args[:3])))
             for c in crosses]

    def run() -> tuple[torch.Tensor, list]:
        captured.clear()
        with torch.no_grad():
            r = model.decode(u_t, u_s, hand)
        return r, list(captured)

    r1, calls1 = run()
    with torch.no_grad():  # change ONLY the source geometry (the right-hand embedding)
        dec.geometry.hand[1].add_(_randn(tiny.d_d, seed=3))
    r2, calls2 = run()
    for h in hooks:
        h.remove()
    assert len(calls1) == len(calls2) == tiny.dec_blocks

    with torch.no_grad():
        pure = crosses[0].norm_kv(dec.source_proj(u_s).flatten(1, 2))  # LN(Pi_s(U^s)): tactile features only
        g_s = dec.geometry.table().flatten(1, 2)[1 - hand]
    # block 0: values are exactly the normalized projected source features; keys add the source geometry
    assert torch.equal(calls1[0][2], pure)
    torch.testing.assert_close(calls2[0][1], pure + g_s, rtol=1e-6, atol=1e-6)
    assert torch.equal(calls1[0][0], calls2[0][0]), "target-side queries should not see the source geometry"
    for i in range(tiny.dec_blocks):
        assert torch.equal(calls1[i][2], calls2[i][2]), f"source geometry leaked into block {i}'s values"
        assert not torch.allclose(calls1[i][1], calls2[i][1]), f"source geometry did not reach block {i}'s keys"
    if zero_source:
        # every value token is the same vector LN(Pi_s(0)), so attention weights -- the only place the
        # geometry enters -- cannot change the output; geometry in the values would
        assert calls1[0][2].abs().max() > 1e-3  # non-trivial constant values (random Pi_s bias)
        torch.testing.assert_close(r2, r1, rtol=0, atol=2e-5)  # float rounding only
    else:
        assert (r1 - r2).abs().max() > 1e-5  # geometry conditions the output (through attention weights)


def test_dense_fusion_uses_no_source_geometry(tiny: ModelConfig, layout: HandLayout) -> None:
    model = _model(tiny.replace(decoder="dense"), layout)
    P, K, d_e = tiny.num_patches, layout.num_regions, tiny.d_e
    u_t, u_s = _randn(B, P, K, d_e, seed=1), _randn(B, P, K, d_e, seed=2)
    with torch.no_grad():
        r1 = model.decode(u_t, u_s, torch.tensor([0, 0]))
        model.decoder.geometry.hand[1].add_(1.0)  # source hand of both samples; the target is hand 0
        r2 = model.decode(u_t, u_s, torch.tensor([0, 0]))
        r3 = model.decode(u_t, u_s + _randn(B, P, K, d_e, seed=3), torch.tensor([0, 0]))
    assert torch.equal(r1, r2)
    assert (r3 - r1).abs().max() > 1e-4


# ---------------------------------------------------------------------------------------- (4)
@pytest.mark.parametrize("decoder", ["cross", "dense"])
def test_layout_permutation(tiny: ModelConfig, layout: HandLayout, decoder: str) -> None:
    model = _model(tiny.replace(decoder=decoder), layout)
    P, K, d_e = tiny.num_patches, layout.num_regions, tiny.d_e
    u_t, u_s = _randn(B, P, K, d_e, seed=1), _randn(B, P, K, d_e, seed=2)
    hand = torch.tensor([1, 0])
    mask = _functional_mask(tiny, layout)
    ident = torch.arange(K)
    perm = torch.roll(ident, 3)
    with torch.no_grad():
        r = model.decode(u_t, u_s, hand, mask=mask)
        r_id = model.decode(u_t, u_s, hand, mask=mask, source_perm=ident)
        r_id_batch = model.decode(u_t, u_s, hand, mask=mask, source_perm=ident.expand(B, K))
        r_perm = model.decode(u_t, u_s, hand, mask=mask, source_perm=perm)
        r_mixed = model.decode(u_t, u_s, hand, mask=mask, source_perm=torch.stack([ident, perm]))
        # permuting contents with geometry fixed == feeding the region-permuted encoding
        r_manual = model.decode(u_t, u_s[:, :, perm], hand, mask=mask)
    assert torch.equal(r_id, r) and torch.equal(r_id_batch, r)
    assert (r_perm - r).abs().max() > 1e-4
    torch.testing.assert_close(r_perm, r_manual)
    torch.testing.assert_close(r_mixed[0], r[0])
    torch.testing.assert_close(r_mixed[1], r_perm[1])


def test_permute_source_regions_convention() -> None:
    u = torch.arange(2 * 1 * 4 * 1, dtype=torch.float32).reshape(2, 1, 4, 1)
    perm = torch.tensor([2, 0, 3, 1])
    out = permute_source_regions(u, perm)
    assert out[:, 0, :, 0].tolist() == [[2, 0, 3, 1], [6, 4, 7, 5]]  # out[..., k] = u[..., perm[k]]
    per_sample = permute_source_regions(u, torch.stack([perm, torch.arange(4)]))
    assert per_sample[:, 0, :, 0].tolist() == [[2, 0, 3, 1], [4, 5, 6, 7]]


# ---------------------------------------------------------------------------------------- (5)
@pytest.mark.parametrize("decoder", ["cross", "dense", "within"])
def test_batched_bimanual_path_equals_separate_calls(tiny: ModelConfig, layout: HandLayout, decoder: str) -> None:
    model = _model(tiny.replace(decoder=decoder), layout)
    model.set_input_stats(_randn(layout.num_taxels, seed=9), 1.0 + _randn(layout.num_taxels, seed=8).abs())
    left, right = _randn(3, tiny.window, layout.num_taxels, seed=1), _randn(3, tiny.window, layout.num_taxels, seed=2)
    calls = {"encoder": [], "decoder": []}
    hooks = [model.encoder.register_forward_hook(lambda _m, args, _o: calls["encoder"].append(args[0].shape[0])),
             model.decoder.register_forward_hook(lambda _m, args, _o: calls["decoder"].append(args[0].shape[0]))]
    with torch.no_grad():
        r_lr, r_rl = model.features(left, right)
    for h in hooks:
        h.remove()
    assert calls == {"encoder": [6], "decoder": [6]}  # one call each over the 2B windows / directions
    with torch.no_grad():
        u_l = model.encode(model.normalize(left))
        u_r = model.encode(model.normalize(right))
        zeros, ones = torch.zeros(3, dtype=torch.long), torch.ones(3, dtype=torch.long)
        if decoder == "within":
            sep_l, sep_r = model.decode(u_l, None, zeros), model.decode(u_r, None, ones)
        else:
            sep_l, sep_r = model.decode(u_l, u_r, zeros), model.decode(u_r, u_l, ones)
        # pre-normalized inputs give the same result
        n_lr, _ = model.features(model.normalize(left), model.normalize(right), normalized=True)
    torch.testing.assert_close(r_lr, sep_l, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(r_rl, sep_r, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(n_lr, r_lr, rtol=1e-5, atol=1e-5)


def test_directions_depend_on_the_other_hand(tiny: ModelConfig, layout: HandLayout) -> None:
    """R^{L<-R} changes with the right hand; the within-hand R^{L,wh} does not."""
    left, right = _randn(1, tiny.window, layout.num_taxels, seed=1), _randn(1, tiny.window, layout.num_taxels, seed=2)
    other = right + _randn(1, tiny.window, layout.num_taxels, seed=3)
    for decoder, should_change in (("cross", True), ("within", False)):
        model = _model(tiny.replace(decoder=decoder), layout)
        with torch.no_grad():
            a, _ = model.features(left, right)
            b, _ = model.features(left, other)
        changed = bool((a - b).abs().max() > 1e-4)
        assert changed == should_change, decoder


def test_teacher_copy_of_encoder_is_independent_and_equal(tiny: ModelConfig, layout: HandLayout) -> None:
    model = _model(tiny, layout)
    teacher = copy.deepcopy(model.encoder)
    x = _randn(B, tiny.window, layout.num_taxels, seed=1)
    with torch.no_grad():
        assert torch.equal(teacher(x), model.encoder(x))
        next(teacher.parameters()).add_(1.0)
        assert not torch.equal(teacher(x), model.encoder(x))
