"""Shapes, dtypes, config validation and input validation of the BiView-Touch model core (real torch)."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import time

import pytest
import torch

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.model import (
    BiViewTouch,
    ConfigError,
    DenseFusionDecoder,
    HeadsConfig,
    InteractionDecoder,
    ModelConfig,
    TactileEncoder,
    WithinHandDecoder,
    count_inference_flops,
)

B = 2


def _window(cfg: ModelConfig, layout: HandLayout, batch: int = B, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch, cfg.window, layout.num_taxels, generator=g)


def _mask(cfg: ModelConfig, layout: HandLayout, batch: int = B) -> torch.Tensor:
    mask = torch.zeros(batch, cfg.num_patches, layout.num_regions, dtype=torch.bool)
    mask[:, :, 1:3] = True  # index + middle fingers, whole window
    mask[0, 4, 7] = True  # a distractor region-patch
    return mask


# ---------------------------------------------------------------------------------------- shapes
@pytest.mark.parametrize("cross_taxel", ["full", "router"])
def test_encoder_shapes(tiny: ModelConfig, layout: HandLayout, cross_taxel: str) -> None:
    cfg = tiny.replace(cross_taxel=cross_taxel)
    torch.manual_seed(0)
    enc = TactileEncoder(cfg, layout).eval()
    x, mask = _window(cfg, layout), _mask(cfg, layout)
    with torch.no_grad():
        s = enc.taxel_tokens(x, mask)
        u = enc(x, mask)
        a = enc.region_encoder.aggregate(s)
    P, C, K = cfg.num_patches, layout.num_taxels, layout.num_regions
    assert s.shape == (B, P, C, cfg.d_e)
    assert a.shape == (B, P, K, cfg.d_e)
    assert u.shape == (B, P, K, cfg.d_e)
    assert torch.isfinite(u).all()
    # the cross-taxel stage really is the selected variant
    stage = type(enc.taxel_encoder.blocks[0].cross_taxel).__name__
    assert stage == {"full": "FullCrossTaxel", "router": "RouterCrossTaxel"}[cross_taxel]


@pytest.mark.parametrize(("decoder", "cls"), [("cross", InteractionDecoder), ("dense", DenseFusionDecoder),
                                              ("within", WithinHandDecoder)])
@pytest.mark.parametrize("cross_taxel", ["full", "router"])
def test_decoder_and_predictor_shapes(tiny: ModelConfig, layout: HandLayout, decoder: str, cls: type,
                                      cross_taxel: str) -> None:
    cfg = tiny.replace(decoder=decoder, cross_taxel=cross_taxel)
    torch.manual_seed(0)
    model = BiViewTouch(cfg, layout).eval()
    assert isinstance(model.decoder, cls)
    P, K = cfg.num_patches, layout.num_regions
    x_t, x_s, mask = _window(cfg, layout, seed=1), _window(cfg, layout, seed=2), _mask(cfg, layout)
    hand = torch.tensor([0, 1])
    with torch.no_grad():
        u_t = model.encode(x_t, mask)
        u_s = None if decoder == "within" else model.encode(x_s)
        r = model.decode(u_t, u_s, hand, mask=mask)
        z = model.predict_latent(r)
    assert r.shape == (B, P, K, cfg.d_d)
    assert z.shape == (B, P, K, cfg.d_d)
    assert z.dtype == torch.float32
    torch.testing.assert_close(z.norm(dim=-1), torch.ones(B, P, K))


@pytest.mark.parametrize("decoder", ["cross", "dense", "within"])
def test_features_returns_both_directions(tiny: ModelConfig, layout: HandLayout, decoder: str) -> None:
    cfg = tiny.replace(decoder=decoder)
    torch.manual_seed(0)
    model = BiViewTouch(cfg, layout).eval()
    left, right = _window(cfg, layout, 3, seed=1), _window(cfg, layout, 3, seed=2)
    with torch.no_grad():
        out = model.features(left, right)
        again = model(left, right)
    assert isinstance(out, tuple) and len(out) == 2
    for r in out:
        assert r.shape == (3, cfg.num_patches, layout.num_regions, cfg.d_d)
        assert torch.isfinite(r).all()
    assert not torch.allclose(out[0], out[1])  # the two directions are different representations
    torch.testing.assert_close(again[0], out[0])
    torch.testing.assert_close(again[1], out[1])


def test_paper_config_forward_and_size(layout: HandLayout) -> None:
    cfg = ModelConfig.load("paper")
    torch.manual_seed(0)
    model = BiViewTouch(cfg, layout).eval()
    n = model.num_parameters()
    assert 3.8e6 < n < 5.2e6, n  # seed: ~4.7 M (this implementation: ~4.1 M, heads excluded)
    x = _window(cfg, layout, 1)
    t0 = time.perf_counter()
    with torch.no_grad():
        r_lr, r_rl = model.features(x, x)
    assert time.perf_counter() - t0 < 30.0
    assert r_lr.shape == r_rl.shape == (1, 12, layout.num_regions, 128)
    assert torch.isfinite(r_lr).all() and torch.isfinite(r_rl).all()


def test_flop_count_scales_with_batch(tiny: ModelConfig, layout: HandLayout) -> None:
    model = BiViewTouch(tiny, layout).eval()
    f1, f2 = count_inference_flops(model, 1), count_inference_flops(model, 2)
    assert f1 > 0
    assert f2 == pytest.approx(2 * f1, rel=0.02)
    # attention is counted: full cross-taxel attention (C x C per patch) costs more than the router
    # variant even though the router variant has more projection matmuls
    full = BiViewTouch(tiny.replace(cross_taxel="full"), layout).eval()
    assert count_inference_flops(full, 1) > f1


# ---------------------------------------------------------------------------------------- bf16
@pytest.mark.parametrize("decoder", ["cross", "dense", "within"])
def test_bf16_autocast_forward_and_backward_are_finite(tiny: ModelConfig, layout: HandLayout, decoder: str) -> None:
    cfg = tiny.replace(decoder=decoder)
    torch.manual_seed(0)
    model = BiViewTouch(cfg, layout)
    x_t, x_s, mask = _window(cfg, layout, seed=1), _window(cfg, layout, seed=2), _mask(cfg, layout)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        r_l, r_r = model.features(x_t, x_s)
        u_t = model.encode(model.normalize(x_t), mask)
        u_s = None if decoder == "within" else model.encode(model.normalize(x_s))
        z = model.predict_latent(model.decode(u_t, u_s, torch.tensor([1, 0]), mask=mask))
    assert r_l.dtype == torch.bfloat16  # matmuls really ran in bf16
    assert torch.isfinite(r_l.float()).all() and torch.isfinite(r_r.float()).all()
    assert z.dtype == torch.float32 and torch.isfinite(z).all()
    z.sum().backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


@pytest.mark.parametrize("decoder", ["cross", "dense", "within"])
@pytest.mark.parametrize("cross_taxel", ["full", "router"])
def test_every_parameter_receives_gradient(tiny: ModelConfig, layout: HandLayout, decoder: str,
                                           cross_taxel: str) -> None:
    cfg = tiny.replace(decoder=decoder, cross_taxel=cross_taxel)
    torch.manual_seed(0)
    model = BiViewTouch(cfg, layout)
    x_t, x_s, mask = _window(cfg, layout, seed=1), _window(cfg, layout, seed=2), _mask(cfg, layout)
    u_t = model.encode(x_t, mask)
    u_s = None if decoder == "within" else model.encode(x_s)
    z = model.predict_latent(model.decode(u_t, u_s, torch.tensor([0, 1]), mask=mask))
    (z * torch.randn_like(z)).sum().backward()
    dead = [n for n, p in model.named_parameters() if p.grad is None or not bool(p.grad.abs().sum() > 0)]
    assert not dead, f"parameters without gradient: {dead}"


def test_state_dict_round_trip(tiny: ModelConfig, layout: HandLayout) -> None:
    torch.manual_seed(0)
    a = BiViewTouch(tiny, layout).eval()
    a.set_input_stats(torch.full((layout.num_taxels,), 0.5), torch.full((layout.num_taxels,), 2.0))
    torch.manual_seed(1)
    b = BiViewTouch(tiny, layout).eval()
    b.load_state_dict(a.state_dict(), strict=True)
    x = _window(tiny, layout)
    with torch.no_grad():
        ra, rb = a.features(x, x), b.features(x, x)
    assert torch.equal(ra[0], rb[0]) and torch.equal(ra[1], rb[1])
    assert b.layout_fingerprint == layout.fingerprint()


# ---------------------------------------------------------------------------------------- normalization
def test_normalize_and_input_stats(tiny: ModelConfig, layout: HandLayout) -> None:
    model = BiViewTouch(tiny, layout)
    C = layout.num_taxels
    assert model.input_mean.shape == (C,) and model.input_std.shape == (C,)
    x = _window(tiny, layout)
    torch.testing.assert_close(model.normalize(x), x)  # defaults 0 / 1
    mean, std = torch.linspace(-1, 1, C), torch.linspace(0.5, 2, C)
    model.set_input_stats(mean, std)
    torch.testing.assert_close(model.normalize(x), (x - mean) / std)
    with pytest.raises(ValueError, match="std must be > 0"):
        model.set_input_stats(mean, torch.zeros(C))
    with pytest.raises(ValueError, match=r"mean must have shape \(C=290,\)"):
        model.set_input_stats(torch.zeros(C - 1), std)
    with pytest.raises(ValueError, match="NaN or inf"):
        model.set_input_stats(torch.full((C,), float("nan")), std)


# ---------------------------------------------------------------------------------------- config
def test_config_round_trip_and_replace(tiny: ModelConfig, tmp_path) -> None:
    assert tiny.num_patches == tiny.window // tiny.patch_len == 6
    assert isinstance(tiny.heads, HeadsConfig) and tiny.heads.horizons_ms == (100, 250, 500, 1000)
    assert ModelConfig.from_dict(tiny.to_dict()) == tiny
    wide = tiny.replace(d_e=32, decoder="dense")
    assert wide.d_e == 32 and wide.decoder == "dense" and wide.d_d == tiny.d_d
    import yaml

    path = tmp_path / "model_custom.yaml"
    path.write_text(yaml.safe_dump(wide.to_dict()))
    assert ModelConfig.load(path) == wide
    assert ModelConfig.load(str(path)) == wide
    for name in ("paper", "small", "tiny"):
        assert ModelConfig.load(name).name == name


@pytest.mark.parametrize(
    ("change", "pattern"),
    [
        ({"decoder": "transformer"}, r"decoder: expected one of \['cross', 'dense', 'within'\], got 'transformer'"),
        ({"window": 62}, r"window: 62 is not divisible by patch_len=10"),
        ({"cross_taxel": "sparse"}, r"cross_taxel: expected one of"),
        ({"d_e": 15}, r"d_e: 15 is not divisible by enc_heads=2"),
        ({"tsa_blocks": 0}, r"tsa_blocks: value 0 out of bounds, expected a value in \[1, inf\)"),
        ({"routers": True}, r"routers: expected an integer in \[1, inf\), got True"),
        ({"dropout": 1.0}, r"dropout: value 1.0 out of bounds, expected a value in \[0, 1\)"),
        ({"mlp_ratio": "4"}, r"mlp_ratio: expected a finite number"),
        ({"fourier_extent": -0.2}, r"fourier_extent: value -0.2 out of bounds, expected a value in \(0, inf\)"),
        ({"name": ""}, r"name: expected a non-empty string"),
    ],
)
def test_config_validation_names_the_field(tiny: ModelConfig, change: dict, pattern: str) -> None:
    d = tiny.to_dict()
    d.update(change)
    with pytest.raises(ConfigError, match=pattern):
        ModelConfig.from_dict(d)


def test_config_rejects_unknown_and_missing_keys(tiny: ModelConfig) -> None:
    d = tiny.to_dict()
    d["d_model"] = 64
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['d_model'\]"):
        ModelConfig.from_dict(d)
    d = tiny.to_dict()
    del d["routers"]
    with pytest.raises(ConfigError, match=r"routers: missing required key"):
        ModelConfig.from_dict(d)
    d = tiny.to_dict()
    d["heads"]["horizon"] = [1]
    with pytest.raises(ConfigError, match=r"heads: unknown key\(s\) \['horizon'\]"):
        ModelConfig.from_dict(d)
    d = tiny.to_dict()
    d["heads"]["horizons_ms"] = [250, 100]
    with pytest.raises(ConfigError, match=r"heads.horizons_ms: \[250, 100\] is not strictly increasing"):
        ModelConfig.from_dict(d)
    with pytest.raises(ConfigError, match=r"replace\(\): unknown key\(s\) \['width'\]"):
        tiny.replace(width=3)
    with pytest.raises(ConfigError, match="unknown model config 'huge'"):
        ModelConfig.load("huge")


def test_direct_construction_is_validated_too(tiny: ModelConfig) -> None:
    with pytest.raises(ConfigError, match=r"ModelConfig\(\.\.\.\): decoder: expected one of"):
        dataclasses.replace(tiny, decoder="mlp")
    with pytest.raises(ConfigError, match=r"heads: expected a HeadsConfig"):
        dataclasses.replace(tiny, heads={"param_budget": 1})
    with pytest.raises(ConfigError, match=r"param_budget: value 0 out of bounds, expected a value in \[1, inf\)"):
        HeadsConfig(param_budget=0, horizons_ms=(100,), rate_hz=60.0)
    assert HeadsConfig(param_budget=5, horizons_ms=[100, 200], rate_hz=30.0).horizons_ms == (100, 200)


# ---------------------------------------------------------------------------------------- input errors
def test_bad_inputs_raise_specific_errors(tiny: ModelConfig, layout: HandLayout) -> None:
    model = BiViewTouch(tiny, layout).eval()
    x, P = _window(tiny, layout), tiny.num_patches
    with pytest.raises(ValueError, match=r"x_n must have shape \(B, T=60, C=290\), got \(2, 59, 290\)"):
        model.encode(x[:, 1:])
    with pytest.raises(ValueError, match=r"right must have shape \(B, T=60, C=290\), got \(2, 60, 289\)"):
        model.features(x, x[:, :, 1:])
    with pytest.raises(ValueError, match="left and right must have the same shape"):
        model.features(x, x[:1])
    with pytest.raises(ValueError, match="must be a floating-point tensor"):
        model.encode(x.long())
    with pytest.raises(ValueError, match=rf"mask must have shape \(B=2, P={P}, K=11\), got \(2, {P}, 10\)"):
        model.encode(x, torch.zeros(2, P, 10, dtype=torch.bool))
    with pytest.raises(ValueError, match="mask must be a bool tensor"):
        model.encode(x, torch.zeros(2, P, 11))
    u = model.encode(x)
    with pytest.raises(ValueError, match=r"hand_t values must be 0 \(left\) or 1 \(right\)"):
        model.decode(u, u, torch.tensor([0, 2]))
    with pytest.raises(ValueError, match=r"hand_t must have shape \(B=2,\)"):
        model.decode(u, u, torch.tensor([0]))
    with pytest.raises(ValueError, match="needs the source encoding u_s"):
        model.decode(u, None, torch.tensor([0, 1]))
    with pytest.raises(ValueError, match=rf"u_s must have shape \(B, P={P}, K=11, d_e=16\)"):
        model.decode(u, u[..., :8], torch.tensor([0, 1]))
    with pytest.raises(ValueError, match="source_perm rows must each be a permutation"):
        model.decode(u, u, torch.tensor([0, 1]), source_perm=torch.zeros(11, dtype=torch.long))
    with pytest.raises(ValueError, match=r"source_perm must have shape \(K=11,\) or \(B=2, K=11\)"):
        model.decode(u, u, torch.tensor([0, 1]), source_perm=torch.arange(10))
    within = BiViewTouch(tiny.replace(decoder="within"), layout)
    with pytest.raises(ValueError, match="within-hand decoder takes no source"):
        within.decode(u, u, torch.tensor([0, 1]))


def test_model_core_imports_no_ros() -> None:
    code = ("import sys, biview_touch_ros.model; "
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('rclpy', 'rosidl_runtime_py', 'rosbag2_py'));"
            "print(bad); sys.exit(1 if bad else 0)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr
