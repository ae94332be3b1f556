"""``biview-touch replay``: the node's pipeline and Predictor over a bag (no ROS transport), labels as the cache."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.data.cache_reader import WindowCache
from biview_touch_ros.data.cache_writer import build_cache
from biview_touch_ros.data.corpus.generate import generate_corpus
from biview_touch_ros.data.windows_config import load_windows_config
from biview_touch_ros.model import BiViewTouch, ModelConfig
from biview_touch_ros.model.heads import ReadoutHeads
from biview_touch_ros.serving.checkpoint import save_checkpoint
from biview_touch_ros.serving.inference import Predictor, prediction_names
from biview_touch_ros.stream.settings import StreamSettings
from biview_touch_ros.train.cachedata import CacheView
from biview_touch_ros.train.replay import ReplayError, replay_bag
from biview_touch_ros.train.scoring import score

C, T, S = 290, 60, 5


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    layout = HandLayout.default()
    torch.manual_seed(5)
    cfg = ModelConfig.load("tiny")
    model = BiViewTouch(cfg, layout)
    model.set_input_stats(torch.full((C,), 0.3), torch.full((C,), 0.2))
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny_replay.pt", model, layout,
                           ReadoutHeads(cfg, cfg.num_patches, layout.num_regions))


@pytest.fixture(scope="module")
def corpus_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("corpus")
    res = generate_corpus("corpus_small.yaml", out, tasks=["bar_lift"], progress=False)
    return out / res.manifest["sessions"][0]["bag"]


# ----------------------------------------------------------------------------- replay


def test_replay_writes_predictions_labels_and_metrics_like_the_window_cache(
        corpus_bag: Path, tiny_ckpt: Path, tmp_path: Path) -> None:
    pred = Predictor.from_checkpoint(tiny_ckpt)
    res = replay_bag(corpus_bag, tmp_path / "out", pred, StreamSettings.from_node_config())
    names = prediction_names(pred.horizons_ms)
    with open(tmp_path / "out" / "predictions.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["window", "generation", "stamp_ns", *names]
    assert len(rows) - 1 == res.windows > 100
    npz = np.load(tmp_path / "out" / "predictions.npz")
    assert npz["values"].shape == (res.windows, len(names)) and list(npz["names"]) == names
    np.testing.assert_allclose(np.array(rows[1][3:], float), npz["values"][0], rtol=1e-7)
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["left"]["phase.n"] == res.windows and 0.0 <= metrics["left"]["phase.acc"] <= 1.0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["session"]["task"] == "bar_lift" and summary["model_id"] == pred.model_id

    # the window cache (same sync slop, stride and gap) holds the same windows with the same labels
    wcfg = load_windows_config(stride=S)
    build_cache([corpus_bag], tmp_path / "cache", wcfg)
    cache = WindowCache(tmp_path / "cache")
    at = {int(s): i for i, s in enumerate(cache.end_stamp_ns)}
    assert sorted(at) == sorted(int(s) for s in res.stamps_ns)
    idx = np.array([at[int(s)] for s in res.stamps_ns])
    for key in ("phase_left", "contact_right", "transition_left", "wrist", "force_right"):
        np.testing.assert_array_equal(npz[f"label_{key}"], np.asarray(cache.labels[key])[idx], err_msg=key)
    want = pred.predict_batch(np.asarray(cache.left[idx[:8]]), np.asarray(cache.right[idx[:8]]))
    np.testing.assert_allclose(npz["phase_probs"][:8], want.phase_probs, rtol=1e-5, atol=1e-6)


def test_replay_metrics_are_the_scorer_s_on_the_same_windows(corpus_bag: Path, tiny_ckpt: Path, tmp_path: Path) -> None:
    """metrics.json = train/scoring.py's score() on the same windows (cache labels, the model's outputs)."""
    pred = Predictor.from_checkpoint(tiny_ckpt)
    res = replay_bag(corpus_bag, tmp_path / "out", pred, StreamSettings.from_node_config())
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert res.metrics == metrics and set(metrics) == {"both", "left", "right"}
    build_cache([corpus_bag], tmp_path / "cache", load_windows_config(stride=S))
    view = CacheView(WindowCache(tmp_path / "cache"))
    at = {int(s): i for i, s in enumerate(view.cache.end_stamp_ns)}
    idx = np.array([at[int(s)] for s in res.stamps_ns])
    out = pred.predict_batch(np.asarray(view.left[idx]), np.asarray(view.right[idx]))
    preds = {"phase": out.phase_probs, "contact": out.contact_prob, "transition": out.transition_probs,
             "force": out.force, "wrist": out.wrist_motion_probs}
    labels = view.labels(idx)
    for group, hands in (("both", (0, 1)), ("left", (0,)), ("right", (1,))):
        want = score(preds, labels, pred.horizons_ms, hands)
        got = metrics[group]
        assert set(want) <= set(got), group
        for key, value in want.items():
            if np.isnan(value):
                assert got[key] is None, (group, key)
            else:
                assert got[key] == pytest.approx(value, rel=1e-4, abs=1e-5), (group, key)
    assert metrics["both"]["phase.n"] == int((labels["phase"] >= 0).sum())
    assert metrics["left"]["transition.500ms.n"] == int((labels["transition"][:, 0, 2] >= 0).sum())
    assert "phase.bacc" in metrics["both"] and "force.mae" in metrics["right"]


def test_replay_is_deterministic(corpus_bag: Path, tiny_ckpt: Path, tmp_path: Path) -> None:
    pred = Predictor.from_checkpoint(tiny_ckpt)
    cfg = StreamSettings.from_node_config(stride=20)
    replay_bag(corpus_bag, tmp_path / "a", pred, cfg)
    replay_bag(corpus_bag, tmp_path / "b", pred, cfg)
    c = replay_bag(corpus_bag, tmp_path / "c", pred, cfg, batch_size=7)
    a = (tmp_path / "a" / "predictions.csv").read_bytes()
    assert a == (tmp_path / "b" / "predictions.csv").read_bytes()
    # another batch size changes the float reduction order only
    np.testing.assert_allclose(c.values, np.load(tmp_path / "a" / "predictions.npz")["values"], rtol=1e-5, atol=1e-6)
    assert a.count(b"\n") - 1 == len(range(T - 1, json.loads((tmp_path / "a" / "summary.json").read_text())["pairs"],
                                           20))


def test_replay_refuses_a_window_mismatch(corpus_bag: Path, tiny_ckpt: Path, tmp_path: Path) -> None:
    with pytest.raises(ReplayError, match="window"):
        replay_bag(corpus_bag, tmp_path, Predictor.from_checkpoint(tiny_ckpt),
                   StreamSettings.from_node_config(window=30))


def test_replay_cli(corpus_bag: Path, tiny_ckpt: Path, tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "biview_touch_ros.cli", "replay"]
    ok = subprocess.run([*cmd, str(corpus_bag), "--out", str(tmp_path / "o"), "--model", str(tiny_ckpt),
                         "--stride", "30"], capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    assert "windows from" in ok.stdout and "metrics ->" in ok.stdout
    bad = subprocess.run([*cmd, str(tmp_path / "nope"), "--out", str(tmp_path / "o2"), "--model", str(tiny_ckpt)],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "bag not found" in bad.stderr
