"""Probing end to end on the tiny cache with real (briefly pretrained) tiny backbones."""

from __future__ import annotations

import argparse
import copy

import numpy as np
import pytest
import torch
from test_train_helpers import tiny_cache

from biview_touch_ros.commands import probe as PRC
from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.model.config import ModelConfig
from biview_touch_ros.serving.checkpoint import load_checkpoint
from biview_touch_ros.serving.inference import Predictor
from biview_touch_ros.train import probe as PR
from biview_touch_ros.train.baselines import DualBranchCNN, RawMLP
from biview_touch_ros.train.cachedata import open_cache
from biview_touch_ros.train.config import TrainConfig
from biview_touch_ros.train.fit import predict_module
from biview_touch_ros.train.pretrain import Pretrainer
from biview_touch_ros.train.readouts import PerHandReadout

TINY_P = ModelConfig.load("tiny").num_patches  # temporal patches of the tiny backbones

TINY_PROBE = {
    "budgets": [0.25, 0.5], "budget_seed": None, "budget_draws": 2, "head_seeds": [0, 1],
    "tasks": ["phase", "contact", "transition", "wrist", "force"], "eval_splits": ["test", "heldout_task", "nope"],
    "max_eval_windows": 24, "visibilities": ["full", "hand"], "visibility_seed": 0, "val_fraction": 0.3,
    "max_steps": 12, "eval_every": 3, "patience": 2, "lr_grid": [1e-3, 3e-3], "batch_size": 16, "weight_decay": 1e-4,
    "class_weighting": "balanced", "class_weight_cap": 10.0,
    "loss_weights": {"phase": 1.0, "contact": 1.0, "transition": 1.0, "wrist": 1.0, "force": 1.0},
    "feature_dtype": "float16", "feature_batch": 16, "compute_dtype": "float32",
    "readouts": {"cross": ["bilateral"], "dense": ["bilateral"], "within": ["per_hand", "bilateral"]},
    "baselines": {"raw_mlp": {"token_dim": 4}, "dual_cnn": {"channels": [8, 16], "kernel": 5, "fusion_hidden": 32}},
    "random_init": {"enabled": True, "seed": 0},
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
    assert set(record["methods"]) == {"biview", "random_init", "within/per_hand", "within/bilateral", "raw_mlp",
                                      "dual_cnn"}
    assert record["methods"]["random_init"]["control"] is True
    assert set(record["eval_splits"]) == {"test", "heldout_task"}  # the missing split was skipped
    runs = record["runs"]
    cells = len(settings.visibilities) * settings.budget_draws * len(settings.budgets) * len(settings.head_seeds)
    assert len(runs) == 6 * cells
    for vis in settings.visibilities:
        for d in range(settings.budget_draws):
            for b in settings.budgets:
                sizes = {r["train_windows"] for r in runs if (r["visibility"], r["draw"], r["budget"]) == (vis, d, b)}
                assert len(sizes) == 1, f"{vis} d{d} {b}: methods saw different subsets {sizes}"
    view = open_cache(cache)
    train_sessions = {s["session_id"] for s in view.sessions if s["split"] == "train"}
    for d in range(settings.budget_draws):
        small, large = (set(record["budgets"][str(d)][f"{b:g}"]["sessions"]) for b in settings.budgets)
        assert small < large <= train_sessions
        for b in settings.budgets:
            rec = record["budgets"][str(d)][f"{b:g}"]
            assert set(rec["fit_sessions"]) | set(rec["val_sessions"]) == set(rec["sessions"])
            assert not set(rec["fit_sessions"]) & set(rec["val_sessions"]) and rec["val_sessions"]
    assert record["budgets"]["0"]["0.5"]["sessions"] != record["budgets"]["1"]["0.5"]["sessions"]  # draws differ
    for r in runs:  # early stopping / lr choice really ran and is recorded
        assert 1 <= r["steps"] <= settings.fit.max_steps and r["lr"] in settings.lr_grid
        assert r["stopped"] in ("patience", "max_steps") and r["val_predictions"]
    assert any(r["lr_candidates"] for r in runs)
    index_sets = set()
    for r in runs:
        for split, rel in r["predictions"].items():
            with np.load(root / "probe" / rel) as z:
                index_sets.add((split, r["visibility"], z["index"].tobytes()))
                n = z["index"].size
                assert z["phase"].shape == (n, 2, 6) and z["target"].shape == (n,)
                np.testing.assert_allclose(z["phase"].sum(-1), 1.0, atol=1e-4)
                assert z["force"].shape == (n, 2)
                if r["visibility"] == "hand":  # one sample per (window, target hand)
                    assert sorted(set(z["target"].tolist())) == [0, 1]
    assert len(index_sets) == 2 * len(settings.visibilities)  # one sample set per split x visibility, shared


def test_early_stopping_never_reads_test_windows(setup, monkeypatch, tmp_path):
    """Every row a head is fitted or early-stopped on belongs to a labelled train session of its budget."""
    cache, root, backbones, settings, record = setup
    view = open_cache(cache)
    split_of = {s["session_id"]: s["split"] for s in view.sessions}
    seen: list[tuple[np.ndarray, np.ndarray | None]] = []
    real_fit = PR.fit_module

    def spy(module, source, labels, tasks, fit, seed, device="cpu", val=None):
        seen.append((labels["wrist"], None if val is None else val[1]["wrist"]))
        return real_fit(module, source, labels, tasks, fit, seed, device, val)

    monkeypatch.setattr(PR, "fit_module", spy)
    monkeypatch.setattr("biview_touch_ros.train.fit.fit_module", spy)
    rec = PR.run_probe(cache, tmp_path / "p", {"biview": backbones["biview"]}, [], tiny_probe_settings(head_seeds=[0]),
                       progress=False, log=lambda *_: None)
    assert seen
    for d, per in rec["budgets"].items():
        for b, p in per.items():
            used = set(p["fit_sessions"]) | set(p["val_sessions"])
            assert all(split_of[s] == "train" for s in used), (d, b)
    eval_windows = set(view.split_indices("test").tolist()) | set(view.split_indices("heldout_task").tolist())
    labelled = np.concatenate([view.session_index(set(p["fit_sessions"]) | set(p["val_sessions"]))
                               for per in rec["budgets"].values() for p in per.values()])
    assert not eval_windows & set(labelled.tolist())
    total = sum(p["fit_windows"] + p["val_windows"] for per in rec["budgets"].values() for p in per.values())
    # every fit saw exactly its budget's fit + val windows (x1 full visibility, x2 hand-masked samples)
    assert sum(len(a) + (0 if v is None else len(v)) for a, v in seen) >= total


def test_saved_heads_reproduce_their_predictions(setup):
    cache, root, _, _, record = setup
    view = open_cache(cache)
    run = next(r for r in record["runs"] if r["method"] == "within/per_hand" and r["seed"] == 1
               and r["visibility"] == "full")
    head = PR.load_head(root / "probe", run, TINY_P, 11, view.num_taxels)
    assert isinstance(head, PerHandReadout)
    feats = np.load(root / "probe" / "features" / "within" / "test_full.npy", mmap_mode="r")
    got = predict_module(head, PR.feature_source(feats), feats.shape[0])
    with np.load(root / "probe" / run["predictions"]["test"]) as z:
        np.testing.assert_allclose(got["wrist"], z["wrist"], atol=1e-6)
    base = next(r for r in record["runs"] if r["method"] == "dual_cnn")
    assert isinstance(PR.load_head(root / "probe", base, TINY_P, 11, view.num_taxels), DualBranchCNN)


def test_feature_cache_is_reused_until_the_checkpoint_changes(setup):
    cache, root, backbones, settings, _ = setup
    f = root / "probe" / "features" / "biview" / "test_hand.npy"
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
    assert "reused heads/biview/full_d0_b25_s0.pt" in msgs[0]
    assert msgs[1].startswith("export calibration:")
    fresh = PR.export_checkpoint(tmp_path / "fresh.pt", backbones["biview"], root / "probe", open_cache(cache),
                                 settings, layout, {"runs": []}, name="biview", log=msgs.append)
    assert "trained" in msgs[2]
    a, b = (load_checkpoint(p).heads["state_dict"] for p in (path, fresh))
    # retraining the same subset + seed with the same lr choice gives the same heads (and temperatures)
    assert all(torch.equal(a[k], b[k]) for k in a)
    prov = load_checkpoint(path).provenance["calibration"]
    assert set(prov["tasks"]) == {"phase", "contact", "transition", "wrist"}
    assert all(a[f"temperature_{t}"].item() == pytest.approx(c["temperature"]) for t, c in prov["tasks"].items())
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
    with pytest.raises(ConfigError, match=r"budgets\[0\]"):
        tiny_probe_settings(budgets=[0.0])
    with pytest.raises(ConfigError, match="unknown key"):
        PR.ProbeSettings.from_dict({**TINY_PROBE, "epochs": 3}, "x")
    with pytest.raises(PR.ProbeError, match="NAME=CHECKPOINT"):
        PR.parse_backbones(["biview"])
    parser = argparse.ArgumentParser()
    PRC.add_arguments(parser)
    rc = PRC.main(parser.parse_args([str(tmp_path), "--out", str(tmp_path / "p"), "--backbone",
                                    f"x={tmp_path / 'missing.pt'}", "--baselines"]))
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err


def test_probe_shards_merge_into_one_record(setup, tmp_path):
    cache, root, backbones, _, _ = setup
    cheap = tiny_probe_settings(head_seeds=[0], budgets=[0.5], visibilities=["full"], budget_draws=1, lr_grid=[1e-3])
    out = tmp_path / "sharded"
    a = PR.run_probe(cache, out, {"biview": backbones["biview"]}, ["raw_mlp"], cheap, progress=False,
                     log=lambda *_: None, part="a")
    b = PR.run_probe(cache, out, {"within": backbones["within"]}, [], cheap, progress=False, log=lambda *_: None,
                     part="b", random_init=False)
    assert not (out / PR.PROBE_FILE).exists() and "random_init" not in b["methods"]
    merged = PR.merge_parts(out, log=lambda *_: None)
    assert set(merged["methods"]) == set(a["methods"]) | set(b["methods"])
    assert len(merged["runs"]) == len(a["runs"]) + len(b["runs"]) and (out / PR.PROBE_FILE).is_file()
    PR.run_probe(cache, out, {"within": backbones["within"]}, [], cheap, progress=False, log=lambda *_: None,
                 part="c", random_init=False)
    with pytest.raises(PR.ProbeError, match="also trained by another shard"):
        PR.merge_parts(out, log=lambda *_: None)
    with pytest.raises(PR.ProbeError, match="--part"):
        PR.part_file("../x")


def test_a_controls_shard_can_run_before_the_backbones_and_must_share_their_input_stats(setup, tmp_path):
    cache, root, backbones, _, _ = setup
    cheap = tiny_probe_settings(head_seeds=[0], budgets=[0.5], visibilities=["full"], budget_draws=1, lr_grid=[1e-3])
    out = tmp_path / "controls_first"
    ctl = PR.run_probe(cache, out, {}, ["raw_mlp"], cheap, progress=False, log=lambda *_: None, part="controls",
                       random_init_from=backbones["biview"])
    assert set(ctl["methods"]) == {"random_init", "raw_mlp"} and ctl["methods"]["random_init"]["control"]
    PR.run_probe(cache, out, {"biview": backbones["biview"]}, [], cheap, progress=False, log=lambda *_: None,
                 part="backbones", random_init=False)
    merged = PR.merge_parts(out, log=lambda *_: None)
    assert {"random_init", "raw_mlp", "biview"} == set(merged["methods"])
    # statistics equal up to float rounding (a corpus generated on another CPU class) still match the control
    other = pretrain_tiny(cache, tmp_path / "other_stats", "cross")
    ck = torch.load(other, weights_only=True)
    stats = {k: ck["model"][k].clone() for k in ("input_mean", "input_std")}
    ck["model"]["input_mean"] = stats["input_mean"] * (1.0 + 1e-7)
    torch.save(ck, other)
    (out / "probe.part-backbones.json").unlink()
    PR.run_probe(cache, out, {"biview": other}, [], cheap, progress=False, log=lambda *_: None,
                 part="backbones", random_init=False)
    assert "biview" in PR.merge_parts(out, log=lambda *_: None)["methods"]
    # a backbone trained with other input statistics cannot be compared with that control
    ck["model"]["input_std"] = stats["input_std"] * (1.0 + 10 * PR.STATS_RTOL)
    torch.save(ck, other)
    (out / "probe.part-backbones.json").unlink()
    PR.run_probe(cache, out, {"biview": other}, [], cheap, progress=False, log=lambda *_: None,
                 part="backbones", random_init=False)
    with pytest.raises(PR.ProbeError, match="another input_std"):
        PR.merge_parts(out, log=lambda *_: None)
