"""Readout heads over unpooled [R^{L<-R}; R^{R<-L}]: shapes, parameter budgets, no pooling, probabilities."""

from __future__ import annotations

import pytest
import torch

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.model.biview import BiViewTouch
from biview_touch_ros.model.config import ModelConfig
from biview_touch_ros.model.heads import (
    ALL_TASKS,
    PHASE_CLASSES,
    WRIST_CLASSES,
    ReadoutHeads,
    factorized_head_params,
    probabilities,
    solve_hidden_width,
    token_dim_for,
)

K = 11


def _inputs(cfg: ModelConfig, B: int = 3, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    P = cfg.num_patches
    return torch.randn(B, P, K, cfg.d_d, generator=g), torch.randn(B, P, K, cfg.d_d, generator=g)


def test_class_constants() -> None:
    assert PHASE_CLASSES == ("no_contact", "stable_contact", "onset", "loading", "unloading", "release")
    assert WRIST_CLASSES == ("stationary", "left_only", "right_only", "bilateral")
    assert ALL_TASKS == ("phase", "contact", "transition", "wrist", "force")


def test_output_shapes(tiny: ModelConfig) -> None:
    heads = ReadoutHeads(tiny, tiny.num_patches, K, seed=0)
    assert heads.task_names == ALL_TASKS
    H = len(tiny.heads.horizons_ms)
    out = heads(*_inputs(tiny, B=3))
    assert set(out) == set(ALL_TASKS)
    assert out["phase"].shape == (3, 2, 6)
    assert out["contact"].shape == (3, 2)
    assert out["transition"].shape == (3, 2, H)
    assert out["wrist"].shape == (3, 4)
    assert out["force"].shape == (3, 2)
    for t in ALL_TASKS:
        assert out[t].shape[1:] == heads.output_shape(t)
        assert bool(torch.isfinite(out[t]).all())


@pytest.mark.parametrize("name", ["tiny", "small", "paper"])
def test_parameter_count_matches_the_budget(name: str) -> None:
    cfg = ModelConfig.load(name)
    heads = ReadoutHeads(cfg, cfg.num_patches, K)
    counts = heads.param_counts()
    budget = cfg.heads.param_budget
    tol = 0.15 if name != "paper" else 0.02
    for task, n in counts.items():
        assert abs(n - budget) <= tol * budget, (name, task, n, budget)
        # the closed form used to solve the hidden width is the exact count
        out_dim = int(torch.Size(heads.output_shape(task)).numel())
        assert n == factorized_head_params(cfg.d_d, heads.token_dim, 2 * cfg.num_patches * K,
                                           heads.hidden_widths[task], out_dim)
    assert sum(counts.values()) == sum(p.numel() for p in heads.parameters())
    if name == "paper":
        assert budget == 193000
        assert all(190_000 <= n <= 196_000 for n in counts.values())  # "~193K per task"


def test_hidden_width_is_the_closest_to_the_budget() -> None:
    d_d, h, N, out = 128, token_dim_for(128), 264, 12
    m = solve_hidden_width(193000, d_d, h, N, out)
    best = min(range(1, 400), key=lambda w: abs(factorized_head_params(d_d, h, N, w, out) - 193000))
    assert m == best
    assert token_dim_for(128) == 8 and token_dim_for(48) == 3 and token_dim_for(16) == 1 and token_dim_for(4) == 1


def test_too_small_budget_is_a_clear_error(tiny: ModelConfig) -> None:
    cfg = tiny.replace(heads={**tiny.heads.to_dict(), "param_budget": 100})
    with pytest.raises(ValueError, match="param_budget=100 is too small.*smallest head has"):
        ReadoutHeads(cfg, cfg.num_patches, K)


def test_no_pooling_every_token_matters_and_position_is_kept(tiny: ModelConfig) -> None:
    heads = ReadoutHeads(tiny, tiny.num_patches, K, seed=1)
    r_lr, r_rl = _inputs(tiny, B=2)
    r_lr.requires_grad_(True)
    r_rl.requires_grad_(True)
    out = heads(r_lr, r_rl)
    out["phase"].sum().backward()
    for g in (r_lr.grad, r_rl.grad):
        assert bool((g.abs().sum(dim=-1) > 0).all())  # every (p, k) token of both directions is read
    with torch.no_grad():
        base = heads(r_lr, r_rl)["wrist"]
        # swapping two patches (a pooled head would not notice) changes the output
        swapped = r_lr[:, [1, 0, *range(2, tiny.num_patches)]]
        assert not torch.allclose(heads(swapped, r_rl)["wrist"], base, atol=1e-6)
        # swapping the two directions changes the output too
        assert not torch.allclose(heads(r_rl, r_lr)["wrist"], base, atol=1e-6)


def test_task_subsets_and_bad_tasks(tiny: ModelConfig) -> None:
    heads = ReadoutHeads(tiny, tiny.num_patches, K, tasks=("contact", "wrist"))
    assert heads.task_names == ("contact", "wrist")
    assert set(heads(*_inputs(tiny))) == {"contact", "wrist"}
    with pytest.raises(ValueError, match="unknown readout task"):
        ReadoutHeads(tiny, tiny.num_patches, K, tasks=("phase", "grasp"))
    with pytest.raises(ValueError, match="listed twice"):
        ReadoutHeads(tiny, tiny.num_patches, K, tasks=("phase", "phase"))
    with pytest.raises(ValueError, match="at least one task"):
        ReadoutHeads(tiny, tiny.num_patches, K, tasks=())


def test_bad_input_shapes(tiny: ModelConfig) -> None:
    heads = ReadoutHeads(tiny, tiny.num_patches, K)
    r_lr, r_rl = _inputs(tiny, B=2)
    with pytest.raises(ValueError, match=rf"r_rl must be \(B, {tiny.num_patches}, 11, 16\)"):
        heads(r_lr, r_rl[..., :8])
    with pytest.raises(ValueError, match="batch"):
        heads(r_lr, r_rl[:1])
    with pytest.raises(ValueError, match="r_lr must be"):
        heads(r_lr[0], r_rl[0])


def test_seeded_init_is_reproducible_and_leaves_the_global_rng_alone(tiny: ModelConfig) -> None:
    torch.manual_seed(123)
    state = torch.get_rng_state()
    a = ReadoutHeads(tiny, tiny.num_patches, K, seed=7)
    assert torch.equal(torch.get_rng_state(), state)
    b = ReadoutHeads(tiny, tiny.num_patches, K, seed=7)
    c = ReadoutHeads(tiny, tiny.num_patches, K, seed=8)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)


def test_force_normalization_and_strict_state_dict_round_trip(tiny: ModelConfig) -> None:
    heads = ReadoutHeads(tiny, tiny.num_patches, K, seed=0)
    x = _inputs(tiny)
    with torch.no_grad():
        raw = heads(*x)["force"]
        heads.set_force_normalization(10.0, 2.0)
        assert torch.allclose(heads(*x)["force"], 10.0 + 2.0 * raw)
    with pytest.raises(ValueError, match="std > 0"):
        heads.set_force_normalization(0.0, 0.0)
    clone = ReadoutHeads(tiny, tiny.num_patches, K, seed=99)
    clone.load_state_dict(heads.state_dict(), strict=True)
    with torch.no_grad():
        for t, y in heads(*x).items():
            assert torch.equal(clone(*x)[t], y)
    spec = heads.spec()
    assert spec["param_counts"] == heads.param_counts() and spec["force_units"] == "N"
    assert spec["output_shapes"]["transition"] == [2, len(tiny.heads.horizons_ms)]


def test_probabilities(tiny: ModelConfig) -> None:
    heads = ReadoutHeads(tiny, tiny.num_patches, K, seed=0)
    with torch.no_grad():
        out = heads(*_inputs(tiny))
    pr = probabilities(out)
    assert torch.allclose(pr["phase"].sum(-1), torch.ones(3, 2), atol=1e-6)
    assert torch.allclose(pr["wrist"].sum(-1), torch.ones(3), atol=1e-6)
    assert torch.allclose(pr["contact"], torch.sigmoid(out["contact"]))
    assert torch.allclose(pr["transition"], torch.sigmoid(out["transition"]))
    assert torch.equal(pr["force"], out["force"])  # regression passes through (newtons)
    with pytest.raises(ValueError, match="unknown task output 'grip'"):
        probabilities({"grip": torch.zeros(1)})


def test_heads_on_real_tiny_backbone_features_and_learn(tiny: ModelConfig) -> None:
    torch.manual_seed(0)
    model = BiViewTouch(tiny, HandLayout.default()).eval()
    g = torch.Generator().manual_seed(0)
    left, right = torch.randn(4, 60, 290, generator=g), torch.randn(4, 60, 290, generator=g)
    with torch.no_grad():
        r_lr, r_rl = model.features(left, right)
    heads = ReadoutHeads(tiny, model.num_patches, model.num_regions, seed=0)
    out = heads(r_lr, r_rl)
    assert out["phase"].shape == (4, 2, 6) and out["wrist"].shape == (4, 4)
    # a few optimizer steps on fixed labels reduce the phase loss: the heads are trainable end to end
    labels = torch.tensor([[0, 2], [3, 1], [4, 5], [1, 0]])
    opt = torch.optim.Adam(heads.parameters(), lr=1e-2)
    losses = []
    for _ in range(60):  # the P = 6 features sit near ln 4 for ~30 steps before the 8 labels are fitted
        loss = torch.nn.functional.cross_entropy(heads(r_lr, r_rl)["phase"].reshape(-1, 6), labels.reshape(-1))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.5 * losses[0]
