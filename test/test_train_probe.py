"""Probing end to end on the tiny cache with real (briefly pretrained) tiny backbones."""

from __future__ import annotations

import argparse
import copy

import numpy as np
import pytest
import torch
from test_train_helpers import tiny_cache

from biview_touch_ros.inference import Predictor
from biview_touch_ros.layout import HandLayout
from biview_touch_ros.model.checkpoint import load_checkpoint
from biview_touch_ros.model.config import ModelConfig
from biview_touch_ros.train import probe as PR
from biview_touch_ros.train.baselines import DualBranchCNN, RawMLP
from biview_touch_ros.train.cachedata import open_cache
from biview_touch_ros.train.config import SettingsError, TrainConfig
from biview_touch_ros.train.fit import predict_module
from biview_touch_ros.train.pretrain import Pretrainer
from biview_touch_ros.train.readouts import PerHandReadout

TINY_PROBE = {
    "budgets": [0.25, 0.5], "budget_seed": None, "head_seeds": [0, 1],
    "tasks": ["phase", "contact", "transition", "wrist", "force"], "eval_splits": ["test", "heldout_task", "nope"],
    "max_eval_windows": 24, "steps": 12, "batch_size": 16, "lr": 1e-3, "weight_decay": 1e-4,
    "class_weighting": "balanced", "class_weight_cap": 10.0,
    "loss_weights": {"phase": 1.0, "contact": 1.0, "transition": 1.0, "wrist": 1.0, "force": 1.0},
    "feature_dtype": "float16", "feature_batch": 16, "compute_dtype": "float32",
    "readouts": {"cross": ["bilateral"], "dense": ["bilateral"], "within": ["per_hand", "bilateral"]},
    "baselines": {"raw_mlp": {"token_dim": 4}, "dual_cnn": {"channels": [8, 16], "kernel": 5, "fusion_hidden": 32}},
    "export": {"budget": 0.25, "seed": 0},
}


def tiny_probe_settings(**kw) -> PR.ProbeSettings:
    doc = copy.deepcopy(TINY_PROBE)
    doc.update(kw)
    return PR.ProbeSettings.from_dict(doc, "tiny probe settings")


def pretrain_tiny(cache, out, variant: str, steps: int = 2):
    torch.set_num_threads(1)
    cfg = TrainConfig.load("tiny").replace(steps=steps, batch_size=4, warmup_steps=1, variant=variant)
    Pretrainer(cache, out, cfg, progress=False).run()
    return out / "checkpoint.pt"


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    cache = tiny_cache(tmp_path_factory)
    root = tmp_path_factory.mktemp("probe")
    backbones = {"biview": pretrain_tiny(cache, root / "cross", "cross"),
                 "within": pretrain_tiny(cache, root / "within", "within")}
    settings = tiny_probe_settings()
    record = PR.run_probe(cache, root / "probe", backbones, ["raw_mlp", "dual_cnn"], settings, progress=False,
                          log=lambda *_: None)
    return cache, root, backbones, settings, record


def test_every_method_is_trained_and_scored_on_identical_subsets(setup):
    cache, root, _, settings, record = setup
    assert set(record["methods"]) == {"biview", "within/per_hand", "within/bilateral", "raw_mlp", "dual_cnn"}
    assert set(record["eval_splits"]) == {"test", "heldout_task"}  # the missing split was skipped
    runs = record["runs"]
    assert len(runs) == 5 * 2 * 2
    for b in settings.budgets:
        sizes = {r["train_windows"] for r in runs if r["budget"] == b}
        assert len(sizes) == 1, f"budget {b}: methods saw different subsets {sizes}"
    small, large = (set(record["budgets"][str(b)]["sessions"]) for b in settings.budgets)
    assert small < large
    view = open_cache(cache)
    train_sessions = {s["session_id"] for s in view.sessions if s["split"] == "train"}
    assert large <= train_sessions
    index_sets = set()
    for r in runs:
        for split, rel in r["predictions"].items():
            with np.load(root / "probe" / rel) as z:
                index_sets.add((split, z["index"].tobytes()))
                assert z["phase"].shape == (z["index"].size, 2, 6)
                np.testing.assert_allclose(z["phase"].sum(-1), 1.0, atol=1e-4)
                assert z["force"].shape == (z["index"].size, 2)
    assert len(index_sets) == 2  # one window set per eval split, shared by all methods and seeds


def test_saved_heads_reproduce_their_predictions(setup):
    cache, root, _, _, record = setup
    view = open_cache(cache)
    run = next(r for r in record["runs"] if r["method"] == "within/per_hand" and r["seed"] == 1)
    head = PR.load_head(root / "probe", run, 12, 11, view.num_taxels)
    assert isinstance(head, PerHandReadout)
    feats = np.load(root / "probe" / "features" / "within" / "test.npy", mmap_mode="r")
    got = predict_module(head, PR.feature_source(feats), feats.shape[0])
    with np.load(root / "probe" / run["predictions"]["test"]) as z:
        np.testing.assert_allclose(got["wrist"], z["wrist"], atol=1e-6)
    base = next(r for r in record["runs"] if r["method"] == "dual_cnn")
    assert isinstance(PR.load_head(root / "probe", base, 12, 11, view.num_taxels), DualBranchCNN)


def test_feature_cache_is_reused_until_the_checkpoint_changes(setup):
    cache, root, backbones, settings, _ = setup
    f = root / "probe" / "features" / "biview" / "test.npy"
    before = f.stat().st_mtime_ns
    PR.run_probe(cache, root / "probe", {"biview": backbones["biview"]}, [], tiny_probe_settings(head_seeds=[0]),
                 progress=False, log=lambda *_: None)
    assert f.stat().st_mtime_ns == before


def test_export_writes_a_predictor_checkpoint(setup, tmp_path):
    cache, root, backbones, settings, record = setup
    layout = HandLayout.default()
    msgs = []
    path = PR.export_checkpoint(tmp_path / "exported.pt", backbones["biview"], root / "probe", open_cache(cache),
                                settings, layout, record, name="biview", log=msgs.append)
    assert "reused heads/biview/b25_s0.pt" in msgs[0]
    fresh = PR.export_checkpoint(tmp_path / "fresh.pt", backbones["biview"], root / "probe", open_cache(cache),
                                 settings, layout, {"runs": []}, name="biview", log=msgs.append)
    assert "trained" in msgs[1]
    a, b = (load_checkpoint(p).heads["state_dict"] for p in (path, fresh))
    assert all(torch.equal(a[k], b[k]) for k in a)  # retraining the same subset + seed gives the same heads
    pred = Predictor.from_checkpoint(path)
    x = np.array(open_cache(cache).left[0])
    out = pred.predict(x, x)
    assert out.left.phase_probs.shape == (6,) and np.isfinite(out.values()).all()
    with pytest.raises(PR.ProbeError, match="within-hand"):
        PR.export_checkpoint(tmp_path / "w.pt", backbones["within"], root / "probe", open_cache(cache), settings,
                             layout, record, log=lambda *_: None)


def test_per_hand_readout_sees_only_its_own_hand():
    cfg = ModelConfig.load("tiny")
    head = PerHandReadout(cfg, 12, 11, seed=0).eval()
    r_l, r_r = torch.randn(2, 12, 11, cfg.d_d), torch.randn(2, 12, 11, cfg.d_d)
    a, b = head(r_l, r_r), head(r_l, r_r + 1.0)
    assert torch.equal(a["phase"][:, 0], b["phase"][:, 0]) and not torch.equal(a["phase"][:, 1], b["phase"][:, 1])
    assert torch.equal(a["force"][:, 0], b["force"][:, 0]) and not torch.equal(a["wrist"], b["wrist"])
    total = head.param_counts()["phase"]
    assert abs(total - cfg.heads.param_budget) / cfg.heads.param_budget < 0.15


def test_raw_mlp_is_capacity_matched_to_the_heads():
    for name in ("tiny", "small"):
        cfg = ModelConfig.load(name)
        counts = RawMLP(cfg, 290, token_dim=8 if name == "small" else 4).param_counts()
        for task, n in counts.items():
            assert abs(n - cfg.heads.param_budget) / cfg.heads.param_budget < 0.15, (name, task, n)


def test_settings_and_cli_errors_are_specific(tmp_path, capsys):
    with pytest.raises(SettingsError, match="'budgets'"):
        tiny_probe_settings(budgets=[0.0])
    with pytest.raises(SettingsError, match="unknown key"):
        PR.ProbeSettings.from_dict({**TINY_PROBE, "epochs": 3}, "x")
    with pytest.raises(PR.ProbeError, match="NAME=CHECKPOINT"):
        PR.parse_backbones(["biview"])
    parser = argparse.ArgumentParser()
    PR.add_arguments(parser)
    rc = PR.main(parser.parse_args([str(tmp_path), "--out", str(tmp_path / "p"), "--backbone",
                                    f"x={tmp_path / 'missing.pt'}", "--baselines"]))
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
