"""Counterfactual correspondence objective: eq. 4 / eq. 5 against hand computations, config, collapse stats."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
import yaml

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.model.losses import ObjectiveConfig, biview_objective, branch_error, collapse_stats
from biview_touch_ros.model.masking import sample_functional_mask


def _f(t: torch.Tensor) -> float:
    return float(t.detach())


def _hand_example() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """2 samples, P=1, K=2 tokens, d=2."""
    z_hat = torch.tensor(
        [
            [[[1.0, 0.0], [0.0, 1.0]]],  # sample 0
            [[[0.6, 0.8], [-1.0, 0.0]]],  # sample 1
        ]
    )
    z_t = torch.tensor(
        [
            [[[1.0, 0.0], [1.0, 0.0]]],
            [[[0.8, 0.6], [1.0, 0.0]]],
        ]
    )
    primary = torch.tensor([[[True, True]], [[True, False]]])
    return z_hat, z_t, primary


# ----------------------------------------------------------------------------- eq. 4
def test_branch_error_by_hand() -> None:
    z_hat, z_t, primary = _hand_example()
    e = branch_error(z_hat, z_t, primary)
    # sample 0: tokens (2 - 2*1) = 0 and (2 - 2*0) = 2, mean 1.0
    # sample 1: token 0: 2 - 2*(0.48 + 0.48) = 0.08; token 1 (error 4) is not primary
    assert e.shape == (2,)
    assert torch.allclose(e, torch.tensor([1.0, 0.08]), atol=1e-6)
    # for unit vectors E equals the squared distance
    sq = ((z_hat - z_t) ** 2).sum(-1)
    assert torch.allclose(e, torch.stack([sq[0].mean(), sq[1, 0, 0]]), atol=1e-6)


def test_branch_error_gradients_reach_z_hat_only() -> None:
    z_hat, z_t, primary = _hand_example()
    z_hat.requires_grad_(True)
    z_t.requires_grad_(True)
    branch_error(z_hat, z_t, primary).sum().backward()
    assert z_t.grad is None
    # dE_b/dz_hat_i = -2 z_t_i / |Omega_b| on primary tokens, 0 elsewhere
    expected = torch.tensor([[[[-1.0, 0.0], [-1.0, 0.0]]], [[[-1.6, -1.2], [0.0, 0.0]]]])
    assert torch.allclose(z_hat.grad, expected, atol=1e-6)


def test_only_primary_tokens_are_scored() -> None:
    lay = HandLayout.default()
    fm = sample_functional_mask(lay, 6, 12, torch.Generator().manual_seed(0), p_distractor=0.5)
    assert bool(fm.distractor.any())
    g = torch.Generator().manual_seed(1)
    z_hat = F.normalize(torch.randn(6, 12, 11, 8, generator=g), dim=-1)
    z_t = F.normalize(torch.randn(6, 12, 11, 8, generator=g), dim=-1)
    e = branch_error(z_hat, z_t, fm.primary)
    # changing distractor and visible tokens leaves E unchanged; changing a primary token does not
    scrambled = torch.where(fm.primary[..., None], z_hat, -z_hat)
    assert torch.allclose(branch_error(scrambled, z_t, fm.primary), e)
    flipped = torch.where(fm.primary[..., None], -z_hat, z_hat)
    assert not torch.allclose(branch_error(flipped, z_t, fm.primary), e)
    assert torch.allclose(branch_error(z_t, z_t, fm.primary), torch.zeros(6), atol=1e-6)


def test_branch_error_rejects_bad_input() -> None:
    z_hat, z_t, primary = _hand_example()
    with pytest.raises(ValueError, match="no primary masked token"):
        branch_error(z_hat, z_t, torch.tensor([[[True, True]], [[False, False]]]))
    with pytest.raises(ValueError, match="z_hat and z_t"):
        branch_error(z_hat, z_t[..., :1], primary)
    with pytest.raises(ValueError, match=r"primary must be \(B, P, K\)"):
        branch_error(z_hat, z_t, primary[:, 0])
    with pytest.raises(ValueError, match="bool"):
        branch_error(z_hat, z_t, primary.float())


# ----------------------------------------------------------------------------- eq. 5
E_PLUS = [1.0, 0.08]
E_DELTA = [1.5, 0.10]  # sync hinge: 0.1 + 1.0 - 1.5 = -0.4 -> 0 (inactive); 0.1 + 0.08 - 0.10 = 0.08 (active)
E_PI = [1.02, 0.5]  # layout hinge: 0.05 + 1.0 - 1.02 = 0.03 (active); 0.05 + 0.08 - 0.5 = -0.37 -> 0


def test_objective_by_hand_with_active_and_inactive_hinges() -> None:
    e_plus = torch.tensor(E_PLUS, requires_grad=True)
    e_delta = torch.tensor(E_DELTA, requires_grad=True)
    e_pi = torch.tensor(E_PI, requires_grad=True)
    out = biview_objective(e_plus, e_delta, e_pi)
    assert _f(out["comp"]) == pytest.approx(0.54)  # (1.0 + 0.08) / 2
    assert _f(out["sync"]) == pytest.approx(0.04)  # (0 + 0.08) / 2
    assert _f(out["layout"]) == pytest.approx(0.015)  # (0.03 + 0) / 2
    assert _f(out["loss"]) == pytest.approx(0.54 + 1.0 * 0.04 + 0.5 * 0.015)  # 0.5875
    assert _f(out["gap_sync"]) == pytest.approx(0.26)  # mean(0.5, 0.02)
    assert _f(out["gap_layout"]) == pytest.approx(0.22)  # mean(0.02, 0.42)
    assert _f(out["active_sync"]) == 0.5 and _f(out["active_layout"]) == 0.5
    out["loss"].backward()
    # d/d e_plus: 1/2 (comp) + 1/2 on sample 1 (sync active) + 0.5 * 1/2 on sample 0 (layout active)
    assert torch.allclose(e_plus.grad, torch.tensor([0.75, 1.0]))
    assert torch.allclose(e_delta.grad, torch.tensor([0.0, -0.5]))
    assert torch.allclose(e_pi.grad, torch.tensor([-0.25, 0.0]))


def test_objective_all_hinges_inactive() -> None:
    out = biview_objective(torch.tensor(E_PLUS), torch.tensor([2.0, 2.0]), torch.tensor([2.0, 2.0]))
    assert _f(out["sync"]) == 0.0 and _f(out["layout"]) == 0.0
    assert _f(out["loss"]) == pytest.approx(0.54)
    assert _f(out["active_sync"]) == 0.0


def test_objective_margins_and_weights_are_used() -> None:
    out = biview_objective(
        torch.tensor(E_PLUS), torch.tensor(E_DELTA), torch.tensor(E_PI),
        mu_sync=0.5, mu_layout=0.0, lambda_sync=2.0, lambda_layout=1.0,
    )
    # sync: [0.5 + 1.0 - 1.5]_+ = 0, [0.5 + 0.08 - 0.10]_+ = 0.48 -> 0.24 ; layout: [-0.02]_+ = 0, [-0.42]_+ = 0
    assert _f(out["sync"]) == pytest.approx(0.24)
    assert _f(out["layout"]) == pytest.approx(0.0)
    assert _f(out["loss"]) == pytest.approx(0.54 + 2.0 * 0.24)


def test_objective_ablations() -> None:
    e_plus = torch.tensor(E_PLUS)
    no_sync = biview_objective(e_plus, None, torch.tensor(E_PI), use_sync=False)
    assert _f(no_sync["sync"]) == 0.0 and "gap_sync" not in no_sync
    assert _f(no_sync["loss"]) == pytest.approx(0.54 + 0.5 * 0.015)
    no_layout = biview_objective(e_plus, torch.tensor(E_DELTA), None, use_layout=False)
    assert _f(no_layout["loss"]) == pytest.approx(0.54 + 0.04)
    comp_only = biview_objective(e_plus, None, None, use_sync=False, use_layout=False)
    assert _f(comp_only["loss"]) == pytest.approx(0.54)
    # an ablated branch that is still given is reported (detached) but not optimised
    e_delta = torch.tensor(E_DELTA, requires_grad=True)
    monitored = biview_objective(e_plus, e_delta, None, use_sync=False, use_layout=False)
    assert _f(monitored["sync"]) == pytest.approx(0.04)
    assert _f(monitored["loss"]) == pytest.approx(0.54)
    assert not monitored["sync"].requires_grad


def test_objective_rejects_missing_or_misshapen_branches() -> None:
    e_plus = torch.tensor(E_PLUS)
    with pytest.raises(ValueError, match="use_sync=True needs e_delta"):
        biview_objective(e_plus, None, torch.tensor(E_PI))
    with pytest.raises(ValueError, match="use_layout=True needs e_pi"):
        biview_objective(e_plus, torch.tensor(E_DELTA), None)
    with pytest.raises(ValueError, match="e_delta must have shape"):
        biview_objective(e_plus, torch.tensor([1.0, 2.0, 3.0]), torch.tensor(E_PI))
    with pytest.raises(ValueError, match="non-empty"):
        biview_objective(torch.zeros(2, 2), None, None, use_sync=False, use_layout=False)


# ----------------------------------------------------------------------------- config
def test_objective_config_defaults_are_the_seed_values() -> None:
    cfg = ObjectiveConfig.load()
    assert (cfg.mu_sync, cfg.mu_layout, cfg.lambda_sync, cfg.lambda_layout) == (0.1, 0.05, 1.0, 0.5)
    assert cfg.use_sync and cfg.use_layout
    assert cfg.p_distractor == 0.25
    assert (cfg.momentum_start, cfg.momentum_end) == (0.996, 1.0)
    kw = cfg.objective_kwargs()
    out = biview_objective(torch.tensor(E_PLUS), torch.tensor(E_DELTA), torch.tensor(E_PI), **kw)
    assert _f(out["loss"]) == pytest.approx(0.5875)
    ablated = cfg.replace(use_sync=False)
    assert not ablated.use_sync and ablated.mu_sync == 0.1
    assert ObjectiveConfig.from_dict(cfg.to_dict()) == cfg


def test_objective_config_errors(tmp_path: Path) -> None:
    good = ObjectiveConfig.load().to_dict()
    bad_key = tmp_path / "typo.yaml"
    bad_key.write_text(yaml.safe_dump({**good, "mu_synk": 0.1}))
    with pytest.raises(ConfigError, match=r"typo.yaml: top level: unknown key\(s\) \['mu_synk'\]"):
        ObjectiveConfig.load(bad_key)
    missing = {k: v for k, v in good.items() if k != "lambda_layout"}
    with pytest.raises(ConfigError, match="lambda_layout: missing required key"):
        ObjectiveConfig.from_dict(missing)
    with pytest.raises(ConfigError, match="use_sync: expected true or false, got 'yes'"):
        ObjectiveConfig.from_dict({**good, "use_sync": "yes"})
    with pytest.raises(ConfigError, match=r"p_distractor: value 1.2 out of bounds, expected a value in \[0, 1\]"):
        ObjectiveConfig.from_dict({**good, "p_distractor": 1.2})
    with pytest.raises(ConfigError, match="momentum_start <= momentum_end"):
        ObjectiveConfig.from_dict({**good, "momentum_start": 1.0, "momentum_end": 0.9})
    with pytest.raises(ConfigError, match=r"mu_sync: value -0.1 out of bounds, expected a value in \[0, inf\)"):
        ObjectiveConfig.from_dict({**good, "mu_sync": -0.1})
    with pytest.raises(ConfigError, match="projection_seed: expected an integer, got 0.5"):
        ObjectiveConfig.from_dict({**good, "projection_seed": 0.5})
    with pytest.raises(FileNotFoundError):
        ObjectiveConfig.load(tmp_path / "absent.yaml")


# ----------------------------------------------------------------------------- collapse
def test_collapse_stats_spread_vs_collapsed() -> None:
    g = torch.Generator().manual_seed(0)
    spread = F.normalize(torch.randn(512, 3, 16, generator=g), dim=-1)
    s = collapse_stats(spread)
    assert 0.9 < s["batch_std_ratio"] < 1.1 and 0.9 < s["token_std_ratio"] < 1.1
    assert s["mean_norm"] < 0.1
    assert s["norm_mean"] == pytest.approx(1.0, abs=1e-5)
    one = F.normalize(torch.randn(16, generator=g), dim=0)
    collapsed = collapse_stats(one.expand(64, 3, 16))
    assert collapsed["batch_std"] == pytest.approx(0.0, abs=1e-6) and collapsed["batch_std_ratio"] < 1e-5
    assert collapsed["mean_norm"] == pytest.approx(1.0, abs=1e-5)


def test_collapse_stats_sees_position_constant_collapse() -> None:
    """Every window gives the same latent per position, but positions differ: batch std is 0."""
    g = torch.Generator().manual_seed(1)
    per_position = F.normalize(torch.randn(12, 11, 16, generator=g), dim=-1)
    z = per_position.expand(32, 12, 11, 16)
    s = collapse_stats(z)
    assert s["batch_std_ratio"] < 1e-5
    assert s["token_std_ratio"] > 0.5


def test_collapse_stats_needs_two_samples() -> None:
    with pytest.raises(ValueError, match="B>=2"):
        collapse_stats(torch.ones(1, 4))


# ----------------------------------------------------------------------------- with the real model
def test_one_pretraining_step_on_the_real_tiny_model() -> None:
    """Masking + EMA targets + three source branches + objective + EMA update compose on BiViewTouch."""
    from biview_touch_ros.model.biview import BiViewTouch
    from biview_touch_ros.model.config import ModelConfig
    from biview_touch_ros.model.teacher import EMATeacher

    cfg, lay, obj = ModelConfig.load("tiny"), HandLayout.default(), ObjectiveConfig.load()
    torch.manual_seed(0)
    model = BiViewTouch(cfg, lay)
    teacher = EMATeacher(model.encoder, cfg.d_e, cfg.d_d, obj.momentum_start, obj.momentum_end, total_steps=4)
    g = torch.Generator().manual_seed(0)
    B = 2
    x_t = model.normalize(torch.randn(B, 60, 290, generator=g))  # target hand (left)
    x_s = model.normalize(torch.randn(B, 60, 290, generator=g))  # synchronized source (right)
    x_shift = torch.roll(x_s, shifts=30, dims=1)  # a stand-in temporally shifted source
    fm = sample_functional_mask(lay, B, cfg.num_patches, g, p_distractor=obj.p_distractor)
    hand_t = torch.zeros(B, dtype=torch.long)
    perm = torch.stack([torch.randperm(lay.num_regions, generator=g) for _ in range(B)])

    z_t = teacher.targets(x_t)
    u_t = model.encode(x_t, fm.masked)
    u_s, u_shift = model.encode(x_s), model.encode(x_shift)
    errors = {}
    for name, src, p in (("plus", u_s, None), ("delta", u_shift, None), ("pi", u_s, perm)):
        r = model.decode(u_t, src, hand_t, mask=fm.masked, source_perm=p)
        errors[name] = branch_error(model.predict_latent(r), z_t, fm.primary)
    out = biview_objective(errors["plus"], errors["delta"], errors["pi"], **obj.objective_kwargs())
    assert torch.isfinite(out["loss"]) and 0.0 < _f(out["comp"]) <= 4.0
    expected = out["comp"] + obj.lambda_sync * out["sync"] + obj.lambda_layout * out["layout"]
    assert torch.allclose(out["loss"], expected)
    out["loss"].backward()
    assert all(p.grad is None for p in teacher.parameters())
    # the student learns, through the masked encoding, the decoder and the predictor
    for part in (model.encoder, model.decoder, model.predictor):
        assert any(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in part.parameters())
    before = [p.clone() for p in teacher.encoder.parameters()]
    with torch.no_grad():
        for p in model.parameters():
            if p.grad is not None:
                p.sub_(0.1 * p.grad)
    teacher.update(model.encoder, step=0)
    moved = [not torch.equal(a, b) for a, b in zip(before, teacher.encoder.parameters(), strict=True)]
    assert any(moved)


def test_collapse_threshold_separates_a_fresh_model_from_constant_targets() -> None:
    """A fresh tiny model's targets of distinct windows pass; input-independent targets are flagged."""
    from biview_touch_ros.model.config import ModelConfig
    from biview_touch_ros.model.encoder import TactileEncoder
    from biview_touch_ros.model.teacher import EMATeacher

    lay, obj = HandLayout.default(), ObjectiveConfig.load()
    torch.manual_seed(0)
    teacher = EMATeacher(TactileEncoder(ModelConfig.load("tiny"), lay), 16, 16, total_steps=4)
    g = torch.Generator().manual_seed(0)
    region = torch.as_tensor(lay.region_of_taxel)
    amplitude = 3.0 * torch.rand(8, 1, lay.num_regions, generator=g)  # per-window, per-region load
    ramp = torch.linspace(0.0, 1.0, 60)[None, :, None]
    x = amplitude[:, :, region] * ramp + 0.1 * torch.randn(8, 60, 290, generator=g)
    assert collapse_stats(teacher.targets(x))["batch_std_ratio"] > obj.collapse_std_ratio
    constant = collapse_stats(teacher.targets(torch.zeros(8, 60, 290)))
    assert constant["batch_std_ratio"] < obj.collapse_std_ratio and constant["mean_norm"] > 0.99
