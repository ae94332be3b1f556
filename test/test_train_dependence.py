"""Region dependence maps: the adjustment algebra by hand, and the completion-error map on a real model."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_train_helpers import tiny_cache

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.model.biview import BiViewTouch
from biview_touch_ros.model.config import ModelConfig
from biview_touch_ros.model.teacher import EMATeacher
from biview_touch_ros.train.cachedata import open_cache
from biview_touch_ros.train.dependence import (
    adjust_map,
    completion_increase,
    dependence_map,
    double_center,
    split_half_reproducibility,
)


def test_double_centering_removes_additive_row_and_column_effects():
    rng = np.random.default_rng(0)
    core = double_center(rng.normal(size=(4, 4)))
    rows, cols = rng.normal(size=(4, 1)), rng.normal(size=(1, 4))
    np.testing.assert_allclose(double_center(core + rows + cols + 7.0), core, atol=1e-12)
    np.testing.assert_allclose(core.mean(axis=0), 0, atol=1e-12)
    np.testing.assert_allclose(core.mean(axis=1), 0, atol=1e-12)


def test_adjustment_normalizes_by_source_size_and_removes_what_controls_explain():
    rng = np.random.default_rng(1)
    sizes = np.array([2.0, 4.0, 8.0])
    signal = double_center(rng.normal(size=(3, 3)))
    control = double_center(rng.normal(size=(3, 3)))
    # make the signal orthogonal to the control so the residual is exactly the signal
    signal -= (signal * control).sum() / (control * control).sum() * control
    D = (signal + 2.5 * control + rng.normal(size=(3, 1)) + rng.normal(size=(1, 3))) * sizes[None, :]
    C = control * sizes[None, :]
    np.testing.assert_allclose(adjust_map(D, [C], sizes), signal, atol=1e-10)
    # without controls only normalization + centering happen
    np.testing.assert_allclose(adjust_map(D, [], sizes), double_center(D / sizes[None, :]), atol=1e-12)


def test_split_half_reproducibility_of_a_stable_map_is_one():
    rng = np.random.default_rng(2)
    pattern = rng.normal(size=(4, 4))
    per_window = np.repeat(pattern[None], 8, axis=0) + 1e-6 * rng.normal(size=(8, 4, 4))
    session = np.repeat(np.arange(4), 2)
    r = split_half_reproducibility(per_window, [], session, np.ones(4), repeats=6, seed=0)
    assert r["mode"] == "sessions" and r["repeats"] == 6 and r["mean"] > 0.99
    noise = rng.normal(size=(8, 4, 4))
    r2 = split_half_reproducibility(noise, [], np.zeros(8), np.ones(4), repeats=6, seed=0)
    assert r2["mode"] == "windows" and r2["mean"] < 0.9


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    view = open_cache(tiny_cache(tmp_path_factory))
    torch.manual_seed(0)
    model = BiViewTouch(ModelConfig.load("tiny"), HandLayout.default()).eval()
    teacher = EMATeacher(model.encoder, model.cfg.d_e, model.cfg.d_d, total_steps=10)
    return view, model, teacher


@torch.no_grad()
def test_completion_increase_matches_a_direct_computation(parts):
    view, model, teacher = parts
    from biview_touch_ros.model.losses import branch_error

    idx = view.split_indices("train")[:2]
    D = completion_increase(model, teacher, view.left, view.right, idx, target_hand=1, batch_size=2)
    assert D.shape == (2, 11, 11) and np.isfinite(D).all()
    # entry (i=3, j=5) by hand: target right with region 3 hidden, source left region 5 set to E(0)
    x_t = model.normalize(torch.from_numpy(np.array(view.right[idx])))
    x_s = model.normalize(torch.from_numpy(np.array(view.left[idx])))
    mask = torch.zeros(2, model.num_patches, 11, dtype=torch.bool)
    mask[:, :, 3] = True
    u_t, u_s = model.encode(x_t, mask), model.encode(x_s)
    u_cut = u_s.clone()
    u_cut[:, :, 5] = model.encode(torch.zeros(1, 60, 290))[:, :, 5]
    hand = torch.ones(2, dtype=torch.long)
    z_t = teacher.targets(x_t)
    e_full = branch_error(model.predict_latent(model.decode(u_t, u_s, hand, mask=mask)), z_t, mask)
    e_cut = branch_error(model.predict_latent(model.decode(u_t, u_cut, hand, mask=mask)), z_t, mask)
    np.testing.assert_allclose(D[:, 3, 5], (e_cut - e_full).numpy(), atol=1e-5)


def test_dependence_map_compares_with_the_ground_truth(parts):
    view, model, teacher = parts
    groups = view.coupling_groups()
    key = next(k for k, g in groups.items() if g["coupled"])
    g = groups[key]
    idx = view.cache.session_indices(g["sessions"])[:3]
    maps = dependence_map(model, teacher, view, HandLayout.default(), key, idx, g, controls=1, repeats=3, seed=0,
                          batch_size=3)
    assert [m.direction for m in maps] == ["L<-R", "R<-L"]
    for m in maps:
        assert m.adjusted.shape == (11, 11) and np.isfinite(m.adjusted).all()
        assert np.array_equal(m.truth, np.asarray(g[m.direction]))
        assert -1 <= m.rho <= 1 and m.windows == 3
    within = BiViewTouch(ModelConfig.load("tiny").replace(decoder="within"), HandLayout.default())
    with pytest.raises(ValueError, match="cross-hand decoder"):
        completion_increase(within, teacher, view.left, view.right, idx, 0)
