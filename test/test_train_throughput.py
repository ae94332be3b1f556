"""The optimised pretraining paths, the run-length / EMA accounting, the online probe and bench --train.

Real tiny caches, the real tiny model, real subprocesses and a real 2-rank gloo DDP run.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest
import torch
from test_train_helpers import tiny_cache, tiny_train_config

from biview_touch_ros.commands import bench
from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.model.teacher import EMATeacher
from biview_touch_ros.train import pretrain as P
from biview_touch_ros.train.bench_settings import TrainBenchSettings
from biview_touch_ros.train.cachedata import open_cache
from biview_touch_ros.train.config import TrainConfig
from biview_touch_ros.train.online_probe import OnlineProbe, probe_indices
from biview_touch_ros.train.runlog import read_jsonl


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tiny_cache(tmp_path_factory)


tiny = tiny_train_config


def _losses(cache, tmp_path, name, steps=6, compile=False, **kw):
    torch.set_num_threads(1)
    tr = P.Pretrainer(cache, tmp_path / name, tiny(steps=steps, batch_size=4, **kw), progress=False, compile=compile)
    return [tr.train_step()["loss"] for _ in range(steps)]


def test_bf16_copies_follow_the_fp32_loss_curve(cache, tmp_path):
    fp32 = _losses(cache, tmp_path, "fp32")
    bf16 = _losses(cache, tmp_path, "bf16", dtype="bfloat16")
    assert fp32[0] == pytest.approx(bf16[0], rel=2e-2)  # same weights, same batch: rounding only
    assert np.allclose(fp32, bf16, rtol=5e-2), (fp32, bf16)
    assert fp32[-1] < fp32[0] and bf16[-1] < bf16[0]


@pytest.mark.slow
def test_compiled_and_eager_steps_give_the_same_loss(cache, tmp_path):
    eager = _losses(cache, tmp_path, "eager", steps=2)
    compiled = _losses(cache, tmp_path, "compiled", steps=2, compile=True)
    assert np.allclose(eager, compiled, rtol=1e-4, atol=1e-5), (eager, compiled)


def test_momentum_product_is_exact_on_a_three_step_schedule():
    student = torch.nn.Linear(3, 2)
    teacher = EMATeacher(student, 2, 2, momentum_start=0.9, momentum_end=1.0, total_steps=3)
    w0 = teacher.encoder.weight.detach().clone()
    with torch.no_grad():
        student.weight.fill_(5.0)  # a fixed student: teacher = p * w0 + (1 - p) * 5 after the updates
    for s in range(3):
        teacher.update(student, s)
    # m(0) = 0.9, m(1) = 1 - 0.1 * 0.75 = 0.925, m(2) = 1 - 0.1 * 0.25 = 0.975
    expected = 0.9 * 0.925 * 0.975
    assert P.momentum_product(teacher, 3) == pytest.approx(expected, rel=1e-12)
    assert P.momentum_product(teacher, 0) == 1.0
    assert torch.allclose(teacher.encoder.weight, expected * w0 + (1 - expected) * 5.0, atol=1e-6)


def test_run_length_in_epochs_and_the_logged_teacher_init_fraction(cache, tmp_path):
    view = open_cache(cache)
    n = int(view.split_indices("train").size)
    cfg = tiny(epochs=0.1, batch_size=4, log_every=1)
    assert cfg.steps is None
    tr = P.Pretrainer(cache, tmp_path / "e", cfg, progress=False)
    assert tr.total_steps == math.ceil(0.1 * n / 4)
    tr.run(stop_after=3)
    recs = [r for r in read_jsonl(tmp_path / "e" / P.METRICS_FILE) if "loss" in r]
    for r in recs:
        assert r["teacher_init_fraction"] == pytest.approx(P.momentum_product(tr.teacher, r["step"]), rel=1e-9)
    sched = [r for r in read_jsonl(tmp_path / "e" / P.METRICS_FILE) if r.get("event") == "schedule"][0]
    assert sched["total_steps"] == tr.total_steps and sched["too_short"]  # a few steps leave most of the init
    warn = [r for r in read_jsonl(tmp_path / "e" / P.METRICS_FILE) if r.get("event") == "schedule_warning"]
    assert warn and "too short for its EMA schedule" in warn[0]["message"]
    with pytest.raises(ConfigError, match="disagree"):
        cfg.replace(steps=tr.total_steps + 1, epochs=0.1).total_steps(n)
    with pytest.raises(ConfigError, match="both are null"):
        TrainConfig.from_dict({**cfg.to_dict(), "epochs": None, "steps": None})


def test_wall_time_budget_stops_resumably(cache, tmp_path):
    cfg = tiny(steps=6, batch_size=2, log_every=1)
    first = P.Pretrainer(cache, tmp_path / "b", cfg, progress=False).run(budget_s=0.0)
    assert first.end_step == 1 and first.stop_reason == "wall-time budget" and not first.finished
    stops = [r for r in read_jsonl(tmp_path / "b" / P.METRICS_FILE) if r.get("event") == "stop"]
    assert stops[0]["reason"] == "wall-time budget"
    rest = P.Pretrainer(cache, tmp_path / "b", cfg, resume=True, progress=False).run()
    assert rest.start_step == 1 and rest.finished


def test_online_probe_logs_against_its_random_init_control_and_survives_resume(cache, tmp_path):
    cfg = tiny(steps=4, batch_size=2, log_every=1, probe_every=2, probe_windows=24, snapshot_every=2,
                probe_split="train")  # the tiny cache has one val session
    tr = P.Pretrainer(cache, tmp_path / "p", cfg, progress=False)
    tr.run(stop_after=2)
    tr2 = P.Pretrainer(cache, tmp_path / "p", cfg, resume=True, progress=False)
    assert [r["step"] for r in tr2.probe_history] == [0, 2]
    tr2.run()
    events = [r for r in read_jsonl(tmp_path / "p" / P.METRICS_FILE) if r.get("event") == "online_probe"]
    assert [e["step"] for e in events] == [0, 2, 4]
    for e in events:
        for task in ("phase", "contact"):
            assert 0.0 <= e[f"probe_{task}"] <= 1.0 and 0.0 <= e[f"probe_{task}_random_init"] <= 1.0
    assert len({e["probe_phase_random_init"] for e in events}) == 1  # one fixed control
    assert sorted(p.name for p in (tmp_path / "p" / "snapshots").iterdir()) == ["step_000002.pt", "step_000004.pt"]
    assert (tmp_path / "p" / "convergence.png").stat().st_size > 5000
    run = json.loads((tmp_path / "p" / "run.json").read_text())
    assert [r["step"] for r in run["online_probe"]] == [0, 2, 4]


def test_plateau_rule_stops_after_patience_probes_without_a_better_phase_score(cache, tmp_path, monkeypatch):
    cfg = tiny(steps=20, batch_size=2, log_every=1, probe_every=1, probe_windows=16, plateau_patience=2,
               probe_split="train")
    tr = P.Pretrainer(cache, tmp_path / "pl", cfg, progress=False)
    scores = iter([0.3, 0.5, 0.6, 0.55, 0.6, 0.9])  # step 0, 1, 2, then two probes not above 0.6
    monkeypatch.setattr(tr.online_probe, "score", lambda model: {"phase": next(scores), "contact": 0.5})
    result = tr.run()
    assert result.stop_reason == "plateau" and result.end_step == 4


def test_online_probe_scores_by_session_halves(cache):
    view = open_cache(cache)
    idx = probe_indices(view, "train", 40)
    probe = OnlineProbe(view, idx)
    sessions = np.concatenate([view.session_code[idx]] * 2)
    for fold in probe.folds:
        assert not set(sessions[fold.fit]) & set(sessions[fold.score])
    with pytest.raises(ValueError, match="no windows"):
        probe_indices(view, "no_such_split", 10)


def test_bench_train_runs_every_path_side_by_side_on_the_tiny_config(cache, tmp_path, capsys):
    out = tmp_path / "train_bench.json"
    yaml_path = tmp_path / "bench_small_steps.yaml"  # the shipped bench.yaml with fewer, smaller steps (suite time)
    yaml_path.write_text("extends: bench.yaml\ntrain:\n  batch_size: 4\n  warmup_steps: 1\n  steps: 2\n")
    args = argparse.Namespace(bench_config=str(yaml_path), configs=None, dtypes=None, batch_sizes=None,
                              max_seconds=None, checkpoint=None, threads=None, json=str(out), train=str(cache),
                              train_config="tiny", rounds=1,
                              candidates=["eager fp32", "bf16 copies", "fp32 2 ranks (gloo DDP)"])
    assert bench.main(args) == 0
    text = capsys.readouterr().out
    assert "| eager fp32 |" in text and "| fp32 2 ranks (gloo DDP) |" in text
    result = json.loads(out.read_text())
    rows = {r["name"]: r for r in result["rows"]}
    assert rows["eager fp32"]["ratio"] == pytest.approx(1.0)
    assert all(r["windows_per_s"] > 0 for r in rows.values())
    assert rows["fp32 2 ranks (gloo DDP)"]["loss_rel_diff"] < 1e-4  # same global batches, reduction order only
    assert rows["bf16 copies"]["loss_rel_diff"] < 5e-2
    from biview_touch_ros.serving.runtimes import (
        native_bf16,  # the CPU facts that decide the winner are recorded, printed
    )
    assert result["cpu"]["native_bf16"] == native_bf16("torch") and "native bf16: " in text
    args.candidates = ["nope"]
    assert bench.main(args) == 2
    assert "unknown ['nope']" in capsys.readouterr().err


def test_bench_train_settings_are_validated():
    good = {"config": "tiny", "batch_size": 4, "warmup_steps": 1, "steps": 2, "rounds": 1, "timeout_s": 60,
            "candidates": [{"name": "a", "dtype": "float32", "threads": 1, "ranks": 1, "compile": False}]}
    assert TrainBenchSettings.from_dict(good).candidates[0].name == "a"
    bad_dtype = {**good, "candidates": [{**good["candidates"][0], "dtype": "float16"}]}
    with pytest.raises(ConfigError, match=r"candidates\[0\]\.dtype: expected one of"):
        TrainBenchSettings.from_dict(bad_dtype)
    with pytest.raises(ConfigError, match="unknown key"):
        TrainBenchSettings.from_dict({**good, "stepz": 3})
