"""Shared helpers for the training-tool tests: one tiny real window cache per test session.

``tiny_cache(tmp_path_factory)`` writes the small synthetic corpus as real rosbag2 bags and turns
them into a window cache with ``biview-touch windows`` machinery (stride 30), once per pytest
session (under the session's base temp dir), and returns its path.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

import numpy as np
import pytest

from biview_touch_ros.data.cache_reader import WindowCache
from biview_touch_ros.data.cache_writer import build_cache
from biview_touch_ros.data.corpus.generate import generate_corpus
from biview_touch_ros.data.windows_config import load_windows_config
from biview_touch_ros.train.config import TrainConfig

TINY_STRIDE = 30


def tiny_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Path of the session's tiny window cache (built on first use)."""
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):  # xdist: basetemp is per worker, its parent is the run's
        base = base.parent
    root = base / "biview_tiny"
    root.mkdir(exist_ok=True)
    cache = root / "cache"
    with open(root / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (cache / "meta.json").is_file():
            generate_corpus("corpus_small.yaml", root / "corpus", progress=False)
            build_cache([root / "corpus"], cache, load_windows_config(stride=TINY_STRIDE), overwrite=True)
    return cache


def tiny_train_config(**kw) -> TrainConfig:
    """``config/train_tiny.yaml`` with overrides (one warm-up step unless given)."""
    kw.setdefault("warmup_steps", 1)
    return TrainConfig.load("tiny").replace(**kw)


@pytest.fixture(scope="module")
def cache_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_cache(tmp_path_factory)


def test_tiny_cache_has_every_split_and_labels(cache_path: Path) -> None:
    c = WindowCache(cache_path)
    for split in ("train", "val", "test", "heldout_task"):
        assert c.split_indices(split).size > 0, split
    assert len(c) > 300
    phases = np.concatenate([c.labels["phase_left"], c.labels["phase_right"]])
    assert set(np.unique(phases[phases >= 0]).tolist()) == set(range(6))
