"""The frame -> window pipeline shared by node and replay, and ``biview-touch replay`` (no ROS transport)."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from biview_touch_ros.data.corpus.generate import generate_corpus
from biview_touch_ros.data.windows import WindowCache, build_cache, load_windows_config
from biview_touch_ros.inference import Predictor, prediction_names
from biview_touch_ros.layout import HandLayout
from biview_touch_ros.model import BiViewTouch, ModelConfig
from biview_touch_ros.model.checkpoint import save_checkpoint
from biview_touch_ros.model.heads import ReadoutHeads
from biview_touch_ros.replay import ReplayConfig, ReplayError, StreamPipeline, merged_frames, replay_bag

C, T, S = 290, 60, 5
DT = 16_666_667
T0 = 1_000_000_000_000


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


def pipeline(**kw) -> StreamPipeline:
    args = {"num_taxels": C, "window": T, "stride": S, "slop_ns": 8_000_000, "stale_gap_ns": 500_000_000}
    args.update(kw)
    return StreamPipeline(**args)


def feed(p: StreamPipeline, left: np.ndarray, right: np.ndarray, stamps: np.ndarray) -> list:
    jobs = []
    for i, s in enumerate(stamps):
        jobs += p.add("left", int(s), left[i])
        jobs += p.add("right", int(s), right[i])
    return jobs


def frames(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.random((n, C), dtype=np.float32), rng.random((n, C), dtype=np.float32)


# ----------------------------------------------------------------------------- pipeline


def test_windows_are_due_every_stride_with_their_frames_and_stamps() -> None:
    n = T + 3 * S + 2
    left, right = frames(n, 0)
    stamps = T0 + DT * np.arange(n, dtype=np.int64)
    jobs = feed(pipeline(), left, right, stamps)
    ends = list(range(T - 1, n, S))
    assert [j.stamp_ns for j in jobs] == [int(stamps[e]) for e in ends]
    for j, e in zip(jobs, ends, strict=True):
        np.testing.assert_array_equal(j.left, left[e - T + 1:e + 1])
        np.testing.assert_array_equal(j.right, right[e - T + 1:e + 1])
        np.testing.assert_array_equal(j.left_stamps, stamps[e - T + 1:e + 1])
        np.testing.assert_array_equal(j.pair_index, np.arange(e - T + 1, e + 1))
        assert j.generation == 0 and j.stale == (False, False)
    assert not np.shares_memory(jobs[0].left, jobs[1].left)  # jobs own their data


def test_regression_starts_a_new_generation_with_only_new_frames() -> None:
    left, right = frames(2 * T, 1)
    first = T0 + DT * np.arange(T, dtype=np.int64)
    second = T0 - 5_000_000_000 + DT * np.arange(T, dtype=np.int64)
    p = pipeline()
    jobs = feed(p, left[:T], right[:T], first) + feed(p, left[T:], right[T:], second)
    assert [j.generation for j in jobs] == [0, 1]
    np.testing.assert_array_equal(jobs[1].left, left[T:])
    assert p.sync_resets == 1 and "regression" in p.last_reset_reason


def test_stamp_gap_restarts_the_windows() -> None:
    left, right = frames(T + T // 2 + T, 2)
    stamps = T0 + DT * np.arange(len(left), dtype=np.int64)
    stamps[T + T // 2:] += 2_000_000_000  # a 2 s stall (> the 0.5 s stale gap)
    jobs = feed(pipeline(stride=1000), left, right, stamps)
    assert [j.stamp_ns for j in jobs] == [int(stamps[T - 1]), int(stamps[-1])]
    np.testing.assert_array_equal(jobs[1].left, left[T + T // 2:])


def test_held_pairs_flag_the_stale_side_and_reuse_its_last_frame() -> None:
    left, right = frames(2 * T, 3)
    stamps = T0 + DT * np.arange(2 * T, dtype=np.int64)
    p = pipeline(stride=1000)
    feed(p, left[:1], right[:1], stamps[:1])
    jobs = []
    for i in range(1, T + 1):
        jobs += p.add_held("left", int(stamps[i]), left[i])
    assert len(jobs) == 1 and jobs[0].stale == (False, True)
    np.testing.assert_array_equal(jobs[0].right[-1], right[0])
    np.testing.assert_array_equal(jobs[0].left, left[:T])  # the first pair (synchronized) + T - 1 held ones


def test_merged_frames_keep_each_stream_order() -> None:
    order = list(merged_frames(np.array([1, 3, 3, 2]), np.array([2, 3])))
    assert order == [("left", 0), ("right", 0), ("left", 1), ("left", 2), ("left", 3), ("right", 1)]


# ----------------------------------------------------------------------------- replay


def test_replay_writes_predictions_labels_and_metrics_like_the_window_cache(
        corpus_bag: Path, tiny_ckpt: Path, tmp_path: Path) -> None:
    pred = Predictor.from_checkpoint(tiny_ckpt)
    res = replay_bag(corpus_bag, tmp_path / "out", pred, ReplayConfig.from_node_config())
    names = prediction_names(pred.horizons_ms)
    with open(tmp_path / "out" / "predictions.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["window", "generation", "stamp_ns", *names]
    assert len(rows) - 1 == res.windows > 100
    npz = np.load(tmp_path / "out" / "predictions.npz")
    assert npz["values"].shape == (res.windows, len(names)) and list(npz["names"]) == names
    np.testing.assert_allclose(np.array(rows[1][3:], float), npz["values"][0], rtol=1e-7)
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["left"]["phase"]["n"] == res.windows and 0.0 <= metrics["left"]["phase"]["accuracy"] <= 1.0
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


def test_replay_is_deterministic(corpus_bag: Path, tiny_ckpt: Path, tmp_path: Path) -> None:
    pred = Predictor.from_checkpoint(tiny_ckpt)
    cfg = ReplayConfig.from_node_config(stride=20)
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
        replay_bag(corpus_bag, tmp_path, Predictor.from_checkpoint(tiny_ckpt), ReplayConfig.from_node_config(window=30))


def test_replay_cli(corpus_bag: Path, tiny_ckpt: Path, tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "biview_touch_ros.cli", "replay"]
    ok = subprocess.run([*cmd, str(corpus_bag), "--out", str(tmp_path / "o"), "--model", str(tiny_ckpt),
                         "--stride", "30"], capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    assert "windows from" in ok.stdout and "metrics ->" in ok.stdout
    bad = subprocess.run([*cmd, str(tmp_path / "nope"), "--out", str(tmp_path / "o2"), "--model", str(tiny_ckpt)],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "bag not found" in bad.stderr
