"""Each source-context intervention changes only what it claims to change (real tiny model and cache)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_train_helpers import tiny_cache

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.model.biview import BiViewTouch
from biview_touch_ros.model.config import ModelConfig
from biview_touch_ros.model.heads import ReadoutHeads
from biview_touch_ros.train.cachedata import open_cache
from biview_touch_ros.train.features import bimanual_features, source_pathway_disabled
from biview_touch_ros.train.interventions import (
    INTERVENTIONS,
    intervened_outputs,
    plan_intervention,
    visibility_mask,
)


@pytest.fixture(scope="module")
def view(tmp_path_factory):
    return open_cache(tiny_cache(tmp_path_factory))


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return BiViewTouch(ModelConfig.load("tiny"), HandLayout.default()).eval()


def _plan(view, name, hand=0, n=24):
    pool = view.split_indices("test")
    index = pool[np.linspace(0, pool.size - 1, n).round().astype(int)]
    return plan_intervention(view, index, hand, name, pool, seed=0, num_regions=11, same_task=True,
                             shift_frames=120), pool


@pytest.mark.parametrize("name", INTERVENTIONS)
def test_plans_touch_only_their_own_knob(view, name):
    plan, pool = _plan(view, name)
    knobs = {
        "source": not np.array_equal(plan.source_index, plan.index),
        "perm": plan.perm is not None,
        "zero": plan.zero_source,
        "no_cross": not plan.cross_attention,
    }
    claimed = {"paired": set(), "temporal_shift": {"source"}, "region_permutation": {"perm"},
               "zero_source": {"zero"}, "no_cross_attention": {"no_cross"}}.get(name, {"source"})
    assert {k for k, v in knobs.items() if v} == claimed


def test_cross_session_donors_match_or_mismatch_the_source_label(view):
    labels = view.labels(np.arange(len(view)))
    for name, key in (("cross_session_matched_phase", labels["phase"][:, 1]),
                      ("cross_session_mismatched_phase", labels["phase"][:, 1]),
                      ("cross_session_matched_motion", labels["wrist"]),
                      ("cross_session_mismatched_motion", labels["wrist"])):
        plan, pool = _plan(view, name, hand=0)
        ok = plan.donor_found
        assert ok.mean() > 0.5, name
        assert np.isin(plan.source_index, pool).all()
        assert (view.session_code[plan.source_index] != view.session_code[plan.index]).all()
        same = key[plan.source_index[ok]] == key[plan.index[ok]]
        assert same.all() if "_matched_" in name else (~same).all(), name
        assert np.array_equal(plan.same_task, view.task_code[plan.source_index] == view.task_code[plan.index])
        # a same-task donor is used whenever one obeying the rule exists in another session
        for i, d, st in zip(plan.index, plan.source_index, plan.same_task, strict=True):
            cands = pool[(view.session_code[pool] != view.session_code[i]) & (view.task_code[pool] == view.task_code[i])
                         & (key[pool] >= 0) & ((key[pool] == key[i]) == ("_matched_" in name)) & (key[i] >= 0)]
            assert st == (cands.size > 0 or view.task_code[d] == view.task_code[i]), name


def test_temporal_shift_stays_in_session_and_shifts(view):
    plan, _ = _plan(view, "temporal_shift")
    assert (view.session_code[plan.source_index] == view.session_code[plan.index]).all()
    d = np.abs(view.frame_end[plan.source_index] - view.frame_end[plan.index])
    assert np.array_equal(d, plan.shift_frames)
    assert (d[plan.donor_found] >= 60).all() and plan.donor_found.mean() > 0.5


def test_region_permutations_are_derangements(view):
    plan, _ = _plan(view, "region_permutation")
    assert (np.sort(plan.perm, axis=1) == np.arange(11)).all()
    assert (plan.perm != np.arange(11)).all()


def _pair(view, model, n=3):
    idx = view.split_indices("test")[:n]
    l = model.normalize(torch.from_numpy(np.asarray(view.left[idx])))
    r = model.normalize(torch.from_numpy(np.asarray(view.right[idx])))
    return l, r


@torch.no_grad()
def test_unedited_features_equal_the_model_features(view, model):
    l, r = _pair(view, model)
    ref = model.features(l, r, normalized=True)
    for hand in (None, 0, 1):
        got = bimanual_features(model, l, r, target_hand=hand)
        for a, b in zip(got, ref, strict=True):
            torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


@torch.no_grad()
def test_decoder_level_edits_change_only_the_target_direction(view, model):
    l, r = _pair(view, model)
    base = bimanual_features(model, l, r, target_hand=0)
    perm = torch.roll(torch.arange(11), 1)
    permuted = bimanual_features(model, l, r, target_hand=0, source_perm=perm)
    no_cross = bimanual_features(model, l, r, target_hand=0, cross_attention=False)
    for edited in (permuted, no_cross):
        assert torch.equal(edited[1], base[1])  # R^{R<-L}: right is not the target, untouched
        assert not torch.allclose(edited[0], base[0])
    # without the source pathway the target direction cannot depend on the source input at all
    r_other = r + torch.randn_like(r)
    cut = bimanual_features(model, l, r_other, target_hand=0, cross_attention=False)
    torch.testing.assert_close(cut[0], no_cross[0], atol=1e-6, rtol=0)
    assert all(b.source is not None for b in model.decoder.blocks)


@torch.no_grad()
def test_masked_target_content_reaches_neither_direction(view, model):
    l, r = _pair(view, model)
    mask = visibility_mask("hand", HandLayout.default(), l.shape[0], model.num_patches, 0)
    a = bimanual_features(model, l, r, target_hand=1, target_mask=mask)
    b = bimanual_features(model, l, r + 3 * torch.randn_like(r), target_hand=1, target_mask=mask)
    torch.testing.assert_close(a[0], b[0], atol=1e-6, rtol=0)
    torch.testing.assert_close(a[1], b[1], atol=1e-6, rtol=0)
    region = visibility_mask("region", HandLayout.default(), l.shape[0], model.num_patches, 0)
    assert region.any(dim=(1, 2)).all() and not region.all(dim=(1, 2)).any()


def test_source_pathway_is_restored_after_an_error(model):
    with pytest.raises(RuntimeError), source_pathway_disabled(model):
        assert all(b.source is None for b in model.decoder.blocks)
        raise RuntimeError("boom")
    assert all(b.source is not None for b in model.decoder.blocks)


@torch.no_grad()
def test_paired_outputs_equal_the_plain_readout_and_zero_source_differs(view, model):
    cfg = model.cfg
    heads = [ReadoutHeads(cfg, cfg.num_patches, 11, seed=s).eval() for s in (0, 1)]
    plan, _ = _plan(view, "paired", hand=1, n=6)
    outs = intervened_outputs(model, heads, view, plan, None, batch_size=4)
    l = torch.from_numpy(np.asarray(view.left[plan.index]))
    r = torch.from_numpy(np.asarray(view.right[plan.index]))
    r_lr, r_rl = model.features(l, r)
    ref = torch.softmax(heads[1](r_lr, r_rl)["phase"], -1).numpy()
    np.testing.assert_allclose(outs[1]["phase"], ref, atol=1e-5)
    zplan, _ = _plan(view, "zero_source", hand=1, n=6)
    zout = intervened_outputs(model, heads, view, zplan, None, batch_size=4)
    assert not np.allclose(zout[0]["phase"][:, 1], outs[0]["phase"][:, 1])
