"""``delta_source: batch_partner``: the Delta source of a sample is its same-session batch partner's + source.

Real tiny cache, real tiny model: the paired sampler's contract (each window once per epoch, partners
same-session and far enough apart, one direction per pair, a pure function of (seed, step), whole
pairs per DDP rank), the exact equivalence with the 3B path fed the partner's source, and ``bench --train``
with the new sampler next to the old one. Exact resume on this sampler is ``test_train_pretrain.py``'s
exact-resume test, parametrized over the sampler.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import torch
from test_train_helpers import tiny_cache, tiny_train_config

from biview_touch_ros.commands import bench
from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.train import pretrain as P
from biview_touch_ros.train.batches import WindowPairSampler, gather_windows, session_pairs
from biview_touch_ros.train.cachedata import open_cache


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tiny_cache(tmp_path_factory)


def _sampler(view, idx, G, min_shift, seed=3, **kw):
    return WindowPairSampler(idx, view.session_code, view.frame_end, G, seed=seed, min_shift=min_shift,
                             delta_source="batch_partner", **kw)


def _check_batch(view, b, min_shift):
    """Partners are mutual, same-session, >= min_shift apart, same direction; unpaired ones are counted."""
    B = b.index.size
    paired = np.nonzero(b.partner >= 0)[0]
    q = b.partner[paired]
    assert np.array_equal(b.partner[q], paired)  # mutual
    assert np.array_equal(q, paired ^ 1)  # adjacent: positions (2i, 2i + 1)
    assert np.array_equal(b.shifted[paired], b.index[q])
    assert np.array_equal(view.session_code[b.index[paired]], view.session_code[b.index[q]])
    assert (np.abs(view.frame_end[b.index[paired]] - view.frame_end[b.index[q]]) >= min_shift).all()
    assert np.array_equal(b.hand_t[paired], b.hand_t[q])
    assert b.delta_unpaired == B - paired.size
    # unpaired windows: an independently drawn same-session Delta source (or a counted farthest fallback)
    alone = np.nonzero(b.partner < 0)[0]
    assert np.array_equal(view.session_code[b.index[alone]], view.session_code[b.shifted[alone]])
    ok = np.abs(view.frame_end[b.index[alone]] - view.frame_end[b.shifted[alone]]) >= min_shift
    assert ok.sum() + b.delta_fallback == alone.size


@pytest.mark.parametrize("drop", [0, 1])  # an even and an odd number of training windows
def test_paired_sampler_visits_every_window_once_per_epoch_in_same_session_pairs(cache, drop):
    view = open_cache(cache)
    idx = view.split_indices("train")
    idx = idx[:idx.size - drop]
    M, G, shift = idx.size, 8, 20
    s = _sampler(view, idx, G, shift)
    steps = range(0, (2 * M) // G + 2)
    batches = [s.batch(k) for k in steps]
    seq = np.concatenate([b.index for b in batches])
    for e in (0, 1):  # every window exactly once in each of the first two epochs (M odd: parity is kept)
        assert np.array_equal(np.sort(seq[e * M:(e + 1) * M]), np.sort(idx))
    for b in batches:
        _check_batch(view, b, shift)
    # stride-30 windows and a 20-frame shift: every window pairs except one per odd-sized session
    counts = np.unique(view.session_code[idx], return_counts=True)[1]
    order, flag = s.epoch_pairs(0)
    assert (~flag).sum() == (counts % 2).sum()
    assert np.array_equal(np.sort(order), np.sort(idx))
    # both directions, one per pair, alternating over the pairs of a batch
    assert sorted(batches[0].hand_t.tolist()) == [0] * 4 + [1] * 4
    # a pure function of (seed, step): a fresh sampler asked for a late step first agrees
    late = _sampler(view, idx, G, shift).batch(steps[-1])
    for f in ("index", "hand_t", "shifted", "partner"):
        assert np.array_equal(getattr(late, f), getattr(batches[-1], f))
    other = _sampler(view, idx, G, shift, seed=4).batch(0)
    assert not np.array_equal(other.index, batches[0].index)


def test_paired_sampler_leaves_unpairable_windows_to_the_independent_draw(cache):
    view = open_cache(cache)
    idx = view.split_indices("train")
    shift = 600  # 10 s: the middle windows of a session have no partner far enough away
    s = _sampler(view, idx, 8, shift)
    order, flag = s.epoch_pairs(0)
    assert 0 < (~flag).sum() < idx.size
    pairs, single = session_pairs(idx, view.session_code, view.frame_end, shift, np.random.default_rng(0))
    assert pairs.size + single.size == idx.size
    assert (np.abs(view.frame_end[pairs[:, 0]] - view.frame_end[pairs[:, 1]]) >= shift).all()
    # maximal: no two unmatched windows of one session could still be paired
    for sess in np.unique(view.session_code[single]):
        f = view.frame_end[single[view.session_code[single] == sess]]
        assert not (np.abs(f[:, None] - f[None, :]) >= shift).any()
    for k in range(12):
        _check_batch(view, s.batch(k), shift)


def test_ddp_ranks_get_whole_pairs_and_an_odd_rank_batch_is_refused(cache):
    view = open_cache(cache)
    idx = view.split_indices("train")
    one = _sampler(view, idx, 8, 20)
    for step in (0, 5, 40):
        full = one.batch(step)
        r0 = _sampler(view, idx, 8, 20, rank=0, world_size=2).batch(step)
        r1 = _sampler(view, idx, 8, 20, rank=1, world_size=2).batch(step)
        for f in ("index", "hand_t", "shifted"):
            assert np.array_equal(np.concatenate([getattr(r0, f), getattr(r1, f)]), getattr(full, f))
        for r, off in ((r0, 0), (r1, 4)):  # partners are local positions of the same rank's batch
            local = full.partner[off:off + 4]
            assert np.array_equal(r.partner, np.where(local >= 0, local - off, -1))
            assert ((r.partner >= 0) == (local >= 0)).all() and (r.partner < 4).all()
    with pytest.raises(ValueError, match="even batch per rank"):
        _sampler(view, idx, 6, 20, rank=0, world_size=2)
    with pytest.raises(ConfigError, match="must be even with delta_source batch_partner"):
        tiny_train_config(batch_size=5, delta_source="batch_partner")


def test_batch_partner_step_equals_the_3b_step_fed_the_partners_source(cache, tmp_path, monkeypatch):
    """The saved work is exactly the duplicate encoder pass: same loss, same gradients (fp32)."""
    torch.set_num_threads(1)
    cfg = tiny_train_config(steps=40, batch_size=8, delta_source="batch_partner")
    tr = P.Pretrainer(cache, tmp_path / "eq", cfg, progress=False)
    encoded: list[int] = []
    encode = tr.model.encode
    monkeypatch.setattr(tr.model, "encode", lambda x, m=None: (encoded.append(x.shape[0]), encode(x, m))[1])
    seen_extra = seen_paired = False
    for step in range(40):
        b = tr.sampler.batch(step)
        if (b.delta_unpaired and seen_extra) or (not b.delta_unpaired and seen_paired):
            continue
        seen_extra, seen_paired = seen_extra or b.delta_unpaired > 0, seen_paired or b.delta_unpaired == 0
        t = tr._tensors(b)
        masks, perm = tr._draws(step, b.index.size)
        z_t = tr.teacher.targets(t["target"])
        is_left = torch.from_numpy(b.hand_t)[:, None, None] == 0
        sl = torch.from_numpy(gather_windows(tr.view.left, b.shifted))
        sr = torch.from_numpy(gather_windows(tr.view.right, b.shifted))
        shifted = tr.model.normalize(torch.where(is_left, sr, sl))  # the partner's source, explicitly

        def run(source, shifted, t=t, masks=masks, z_t=z_t, perm=perm, **kw):
            tr.step_module.zero_grad(set_to_none=True)
            out = tr.step_module(t["target"], source, shifted, t["hand"], masks.masked, masks.primary, z_t, perm,
                                 **kw)
            out["loss"].backward()
            return out, [p.grad.clone() for p in tr.step_module.parameters() if p.grad is not None]

        encoded.clear()
        new, g_new = run(t["source"], None, delta_index=t["delta_index"])
        old, g_old = run(t["source"][:8], shifted)
        assert encoded == [2 * 8 + b.delta_unpaired, 3 * 8]  # 2B (+ unpaired extras) instead of 3B
        for k in ("loss", "comp", "sync", "layout"):
            assert float(new[k].detach()) == pytest.approx(float(old[k].detach()), rel=1e-6, abs=1e-7), k
        assert len(g_new) == len(g_old)
        for a, c in zip(g_new, g_old, strict=True):
            assert torch.allclose(a, c, rtol=1e-4, atol=1e-5)
        if seen_extra and seen_paired:
            break
    assert seen_extra and seen_paired


def test_state_saved_before_the_delta_source_key_resumes_as_independent(cache, tmp_path):
    cfg = tiny_train_config(steps=4, batch_size=4)
    tr = P.Pretrainer(cache, tmp_path / "old", cfg, progress=False)
    tr.run(stop_after=2)
    path = tmp_path / "old" / P.STATE_FILE
    st = torch.load(path, weights_only=True)
    del st["train_config"]["delta_source"]  # what a state written by the previous version holds
    torch.save(st, path)
    assert P.Pretrainer(cache, tmp_path / "old", cfg, resume=True, progress=False).step == 2


def test_bench_train_runs_batch_partner_candidates_against_a_same_sampler_reference(cache, tmp_path, capsys):
    yaml_path = tmp_path / "bench_partner.yaml"  # extends the shipped bench.yaml
    yaml_path.write_text(
        "extends: bench.yaml\n"
        "train:\n"
        "  batch_size: 4\n"  # fewer, smaller steps than the shipped settings (suite time); 2 pairs per batch
        "  warmup_steps: 1\n"
        "  steps: 2\n"
        "  candidates:\n"
        "    - {name: eager fp32, dtype: float32, threads: 1, ranks: 1, compile: false}\n"
        "    - {name: bf16 partner, dtype: bfloat16, threads: 1, ranks: 1, compile: false,"
        " delta_source: batch_partner}\n"
        "    - {name: fp32 2 ranks partner, dtype: float32, threads: 1, ranks: 2, compile: false,"
        " delta_source: batch_partner}\n")
    out = tmp_path / "train_bench.json"
    args = argparse.Namespace(bench_config=str(yaml_path), configs=None, dtypes=None, batch_sizes=None,
                              max_seconds=None, checkpoint=None, threads=None, json=str(out), train=str(cache),
                              train_config="tiny", rounds=1, candidates=None)
    assert bench.main(args) == 0
    text = capsys.readouterr().out
    ref = "eager fp32 (batch_partner) [loss reference]"
    assert "| bf16 partner |" in text and f"| {ref} |" in text and "batch_partner" in text
    result = json.loads(out.read_text())
    rows = {r["name"]: r for r in result["rows"]}
    assert result["loss_references"] == {"independent": "eager fp32", "batch_partner": ref}
    assert rows[ref]["auto_reference"] and not rows["bf16 partner"]["auto_reference"]
    assert rows["bf16 partner"]["loss_reference"] == rows["fp32 2 ranks partner"]["loss_reference"] == ref
    assert rows["eager fp32"]["loss_reference"] == "eager fp32" and rows["eager fp32"]["ratio"] == pytest.approx(1.0)
    assert all(r["windows_per_s"] > 0 for r in rows.values())
    assert rows["fp32 2 ranks partner"]["loss_rel_diff"] < 1e-4  # whole pairs per rank: same computation
    assert rows["bf16 partner"]["loss_rel_diff"] < 5e-2
    assert rows[ref]["final_loss"] != rows["eager fp32"]["final_loss"]  # other Delta sources, other loss
