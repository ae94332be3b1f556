"""Pretraining on a real tiny window cache with the real tiny model (no stand-ins)."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from test_train_helpers import tiny_cache, tiny_train_config

from biview_touch_ros.commands import pretrain as PC
from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.model.losses import ObjectiveConfig
from biview_touch_ros.serving.checkpoint import build_model, load_checkpoint
from biview_touch_ros.train import pretrain as P
from biview_touch_ros.train.batches import WindowPairSampler
from biview_touch_ros.train.cachedata import open_cache
from biview_touch_ros.train.config import TrainConfig
from biview_touch_ros.train.runlog import read_jsonl


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tiny_cache(tmp_path_factory)


tiny = tiny_train_config


@pytest.mark.slow
def test_tiny_pretraining_lowers_the_loss_and_keeps_target_variance(cache, tmp_path):
    torch.set_num_threads(1)
    cfg = tiny(steps=28, batch_size=4, log_every=4, checkpoint_every=100)
    tr = P.Pretrainer(cache, tmp_path / "run", cfg, progress=False)
    before = tr.probe_loss(probe_step=0, batches=3)
    result = tr.run()
    after = tr.probe_loss(probe_step=0, batches=3)
    assert result.finished and result.end_step == 28
    assert after["loss"] < before["loss"] - 0.1, (before, after)
    floor = ObjectiveConfig.load().collapse_std_ratio
    records = [r for r in read_jsonl(tmp_path / "run" / P.METRICS_FILE) if "loss" in r]
    assert [r["step"] for r in records] == list(range(4, 29, 4))
    assert min(r["zt_std_ratio"] for r in records) > floor
    assert after["zt_std_ratio"] > floor
    for r in records:
        assert {"comp", "sync", "layout", "gap_sync", "gap_layout", "lr", "momentum", "windows_per_s"} <= set(r)
    assert (tmp_path / "run" / "loss_curve.png").stat().st_size > 1000
    ck = load_checkpoint(tmp_path / "run" / P.CHECKPOINT_FILE)
    model = build_model(ck, tr.layout)
    assert torch.equal(model.input_std, tr.model.input_std)
    assert ck.provenance["variant"] == "cross" and ck.heads is None


def _states(tr: P.Pretrainer) -> dict[str, torch.Tensor]:
    out = {f"model.{k}": v for k, v in tr.model.state_dict().items()}
    out.update({f"teacher.{k}": v for k, v in tr.teacher.state_dict().items() if isinstance(v, torch.Tensor)})
    for i, st in tr.optimizer.state_dict()["state"].items():
        out.update({f"opt.{i}.{k}": v for k, v in st.items() if isinstance(v, torch.Tensor)})
    return out


@pytest.mark.parametrize(("dtype", "delta_source"),
                         [("float32", "independent"), ("bfloat16", "independent"), ("float32", "batch_partner")])
def test_interrupted_and_resumed_run_equals_the_uninterrupted_run_bit_for_bit(cache, tmp_path, dtype, delta_source):
    torch.set_num_threads(1)
    # batch_partner needs whole same-session pairs: batch 4 = two pairs
    cfg = tiny(steps=8, batch_size=2 if delta_source == "independent" else 4, log_every=1, checkpoint_every=3,
               dtype=dtype, delta_source=delta_source)
    straight = P.Pretrainer(cache, tmp_path / "a", cfg, progress=False)
    straight.run()
    first = P.Pretrainer(cache, tmp_path / "b", cfg, progress=False)
    assert first.run(stop_after=5).end_step == 5
    del first
    resumed = P.Pretrainer(cache, tmp_path / "b", cfg, resume=True, progress=False)
    assert resumed.step == 5
    resumed.run()
    a, b = _states(straight), _states(resumed)
    assert a.keys() == b.keys()
    diff = [k for k in a if not torch.equal(a[k], b[k])]
    assert not diff, diff[:5]
    assert straight.teacher.last_step == resumed.teacher.last_step == 7
    def steps(run):
        return [{k: v for k, v in r.items() if k != "windows_per_s"}
                for r in read_jsonl(tmp_path / run / P.METRICS_FILE) if "loss" in r]

    la, lb = steps("a"), steps("b")
    assert la == lb and len(la) == 8
    assert all(("delta_unpaired" in r) == (delta_source == "batch_partner") for r in la)
    starts = [r["step"] for r in read_jsonl(tmp_path / "b" / P.METRICS_FILE) if r.get("event") == "schedule"]
    assert starts == [0, 5]  # each segment records the run's schedule when it starts
    before = read_jsonl(tmp_path / "b" / P.METRICS_FILE)
    again = P.Pretrainer(cache, tmp_path / "b", cfg, resume=True, progress=False).run()
    assert again.start_step == again.end_step == 8 and again.finished
    assert read_jsonl(tmp_path / "b" / P.METRICS_FILE) == before
    # the Delta sampler is part of the run's identity: resuming with the other one is refused
    other = "independent" if delta_source == "batch_partner" else "batch_partner"
    with pytest.raises(P.PretrainError, match="different train config"):
        P.Pretrainer(cache, tmp_path / "b", cfg.replace(delta_source=other), resume=True, progress=False)


def test_resume_refuses_other_settings_and_missing_state(cache, tmp_path):
    cfg = tiny(steps=4, batch_size=4)
    P.Pretrainer(cache, tmp_path / "r", cfg, progress=False).run(stop_after=2)
    with pytest.raises(P.PretrainError, match="different train config"):
        P.Pretrainer(cache, tmp_path / "r", cfg.replace(batch_size=6), resume=True, progress=False)
    with pytest.raises(P.PretrainError, match="no training state"):
        P.Pretrainer(cache, tmp_path / "empty", cfg, resume=True, progress=False)


def test_auto_dtype_is_resolved_per_cpu_recorded_and_named_on_a_mismatched_resume(cache, tmp_path, monkeypatch):
    """``dtype: auto`` trains bf16 only with native bf16 (AMX / AVX512-BF16 flags); the run records what it used."""
    from biview_touch_ros.serving import runtimes
    from biview_touch_ros.train.precision import choose_dtype

    assert choose_dtype("auto", native=True) == "bfloat16" and choose_dtype("auto", native=False) == "float32"
    assert choose_dtype("float32", native=True) == "float32" and choose_dtype("bfloat16", native=False) == "bfloat16"
    with pytest.raises(ValueError, match="unknown compute dtype 'fp16'"):
        choose_dtype("fp16")
    cfg = tiny(steps=4, batch_size=4, dtype="auto")
    for flags, want in ((frozenset({"avx2", "fma"}), "float32"), (frozenset({"avx512f", "amx_bf16"}), "bfloat16")):
        monkeypatch.setattr(runtimes, "cpu_flags", lambda flags=flags: flags)
        tr = P.Pretrainer(cache, tmp_path / want, cfg, progress=False)
        assert tr.cfg.dtype == want and tr.compute_dtype == getattr(torch, want)
        assert (tr.student_copy is None) == (want == "float32")
        tr.run(stop_after=2)
    # the bf16 run, resumed where auto now picks float32: refused, naming the field and the way on
    monkeypatch.setattr(runtimes, "cpu_flags", lambda: frozenset({"avx2"}))
    with pytest.raises(P.PretrainError, match=r"dtype: saved 'bfloat16', now 'float32' .*--dtype bfloat16"):
        P.Pretrainer(cache, tmp_path / "bfloat16", cfg, resume=True, progress=False)
    resumed = P.Pretrainer(cache, tmp_path / "bfloat16", cfg.replace(dtype="bfloat16"), resume=True, progress=False)
    assert resumed.step == 2 and resumed.run().finished


def test_checkpoints_record_the_caches_frame_rate(cache, tmp_path):
    """The backbone checkpoint carries the rate of the windows it was trained on; the random-init control keeps it."""
    from biview_touch_ros.train.probe import random_init_checkpoint

    rate = float(open_cache(cache).meta["rate_hz"])
    tr = P.Pretrainer(cache, tmp_path / "run", tiny(steps=2, batch_size=2), progress=False)
    assert tr.frame_rate_hz == rate
    tr.save()
    ck = load_checkpoint(tmp_path / "run" / P.CHECKPOINT_FILE)
    assert (ck.frame_rate_hz, ck.frame_rate_recorded) == (rate, True)
    control = load_checkpoint(random_init_checkpoint(tmp_path / "run" / P.CHECKPOINT_FILE, tmp_path / "rand.pt",
                                                     tr.layout, seed=1))
    assert (control.frame_rate_hz, control.frame_rate_recorded) == (rate, True)


def test_random_init_control_is_kept_when_identical(cache, tmp_path):
    """Re-building the control over an identical one leaves the file (and so the cached features' stamp) alone."""
    import os

    from biview_touch_ros.train.probe import random_init_checkpoint

    tr = P.Pretrainer(cache, tmp_path / "run", tiny(steps=2, batch_size=2), progress=False)
    tr.save()
    ref, out = tmp_path / "run" / P.CHECKPOINT_FILE, tmp_path / "controls" / "random_init.pt"
    out.parent.mkdir()
    random_init_checkpoint(ref, out, tr.layout, seed=1)
    os.utime(out, ns=(1_000_000_000, 1_000_000_000))
    random_init_checkpoint(ref, out, tr.layout, seed=1)
    assert out.stat().st_mtime_ns == 1_000_000_000
    random_init_checkpoint(ref, out, tr.layout, seed=2)          # another seed: other weights, rewritten
    assert out.stat().st_mtime_ns != 1_000_000_000
    assert load_checkpoint(out).provenance["init_seed"] == 2
    os.utime(out, ns=(1_000_000_000, 1_000_000_000))
    ck = load_checkpoint(ref)
    tr.model.set_input_stats(ck.model_state["input_mean"] + 1.0, ck.model_state["input_std"])
    tr.save()                                                    # other input statistics: rewritten
    random_init_checkpoint(ref, out, tr.layout, seed=2)
    assert out.stat().st_mtime_ns != 1_000_000_000
    assert torch.equal(load_checkpoint(out).model_state["input_mean"], ck.model_state["input_mean"] + 1.0)


@pytest.mark.parametrize("variant", ["within", "no_sync", "no_layout", "dense"])
def test_variants_use_their_own_objective_terms(cache, tmp_path, variant):
    cfg = tiny(steps=2, batch_size=4, log_every=1, variant=variant)
    tr = P.Pretrainer(cache, tmp_path / variant, cfg, progress=False)
    assert tr.model.cfg.decoder == {"within": "within", "dense": "dense"}.get(variant, "cross")
    m = tr.train_step()
    assert np.isfinite(m["loss"])
    expected = m["comp"] + (m["sync"] if cfg.uses_sync else 0.0) + 0.5 * (m["layout"] if cfg.uses_layout else 0.0)
    assert m["loss"] == pytest.approx(expected, rel=1e-5)
    assert ("gap_sync" in m) == cfg.uses_sync
    assert ("gap_layout" in m) == cfg.uses_layout


def test_bfloat16_compute_copies_train_fp32_masters(cache, tmp_path):
    cfg = tiny(steps=2, batch_size=4, dtype="bfloat16")
    tr = P.Pretrainer(cache, tmp_path / "bf16", cfg, progress=False)
    before = {k: v.clone() for k, v in tr.model.state_dict().items()}
    m = tr.train_step()
    assert np.isfinite(m["loss"])
    assert all(p.dtype == torch.float32 for p in tr.model.parameters())
    assert all(p.dtype == torch.bfloat16 for p in tr.step_module.model.parameters())
    assert tr.step_module.model is not tr.model
    moved = [k for k, v in tr.model.state_dict().items() if v.is_floating_point() and not torch.equal(v, before[k])]
    assert len(moved) > 10  # the optimizer stepped the fp32 masters from the bf16 gradients


def test_collapse_is_reported_in_the_log(cache, tmp_path):
    obj = ObjectiveConfig.load().to_dict()
    obj["collapse_std_ratio"] = 50.0  # unreachable spread: every logged step must warn
    path = tmp_path / "objective.yaml"
    path.write_text(yaml.safe_dump(obj))
    cfg = tiny(steps=2, batch_size=4, log_every=1, objective=str(path))
    result = P.Pretrainer(cache, tmp_path / "c", cfg, progress=False).run()
    events = [r for r in read_jsonl(tmp_path / "c" / P.METRICS_FILE) if r.get("event") == "collapse_warning"]
    assert result.collapse_warnings == 2 and len(events) == 2
    assert "zt_std_ratio" in events[0]["message"]


def test_sampler_is_a_pure_function_of_the_step_and_delta_stays_in_session(cache):
    view = open_cache(cache)
    idx = view.split_indices("train")
    s1 = WindowPairSampler(idx, view.session_code, view.frame_end, 8, seed=3, min_shift=20)
    s2 = WindowPairSampler(idx, view.session_code, view.frame_end, 8, seed=3, min_shift=20)
    for step in (0, 7, 123):
        b1, b2 = s1.batch(step), s2.batch(step)
        assert np.array_equal(b1.index, b2.index) and np.array_equal(b1.shifted, b2.shifted)
        assert np.array_equal(view.session_code[b1.index], view.session_code[b1.shifted])
        ok = np.abs(view.frame_end[b1.index] - view.frame_end[b1.shifted]) >= 20
        assert ok.sum() + b1.delta_fallback == 8
        assert sorted(b1.hand_t.tolist()) == [0] * 4 + [1] * 4
    # one epoch visits every training window exactly once
    M = len(s1)
    seen = np.concatenate([s1.global_indices(k) for k in range(M // 8)])
    assert np.unique(seen).size == seen.size
    # two DDP ranks split the same global batch
    r0 = WindowPairSampler(idx, view.session_code, view.frame_end, 8, 3, 20, rank=0, world_size=2).batch(5)
    r1 = WindowPairSampler(idx, view.session_code, view.frame_end, 8, 3, 20, rank=1, world_size=2).batch(5)
    assert np.array_equal(np.concatenate([r0.index, r1.index]), s1.batch(5).index)


def test_train_settings_errors_name_the_field(tmp_path):
    doc = TrainConfig.load("tiny").to_dict()
    doc["lr"] = -1
    with pytest.raises(ConfigError, match=r"x.yaml: lr: value -1.0 out of bounds"):
        TrainConfig.from_dict(doc, "x.yaml")
    doc = TrainConfig.load("tiny").to_dict()
    doc["epoch"] = 3
    with pytest.raises(ConfigError, match="unknown key.*epoch"):
        TrainConfig.from_dict(doc, "x.yaml")
    doc = TrainConfig.load("tiny").to_dict()
    doc["variant"] = "crossattn"
    with pytest.raises(ConfigError, match="x.yaml: variant: expected one of"):
        TrainConfig.from_dict(doc, "x.yaml")


def test_cli_reports_bad_input_without_a_traceback(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    PC.add_arguments(parser)
    rc = PC.main(parser.parse_args([str(tmp_path / "nope"), "--out", str(tmp_path / "o"), "--config", "tiny"]))
    err = capsys.readouterr().err
    assert rc == 2 and "not a window cache" in err and "Traceback" not in err
    rc = PC.main(parser.parse_args([str(tmp_path), "--out", str(tmp_path / "o"), "--config", str(tmp_path / "x.yaml")]))
    assert rc == 2 and "settings file not found" in capsys.readouterr().err


def test_lr_schedule_warms_up_then_decays_to_the_floor():
    cfg = tiny(steps=20, warmup_steps=4, lr=1e-3, min_lr_ratio=0.1)
    lrs = [P.lr_at(s, cfg, cfg.steps) for s in range(20)]
    assert lrs[0] == pytest.approx(1e-3 / 5) and lrs[3] == pytest.approx(1e-3 * 4 / 5)
    assert lrs[4] == pytest.approx(1e-3) and lrs[-1] == pytest.approx(1e-4)
    assert all(a >= b for a, b in zip(lrs[4:], lrs[5:], strict=False))


def test_input_stats_floor_dead_taxels(cache):
    view = open_cache(cache)
    mean, std = P.input_stats(view, view.split_indices("train"), 32, 0, 0.01)
    assert mean.shape == std.shape == (view.num_taxels,)
    assert (std >= 0.01 * np.median(std) - 1e-9).all() and np.isfinite(mean).all()


def test_ddp_glue_single_process_is_plain():
    from biview_touch_ros.train import distributed as D

    ctx = D.init_distributed("cpu")
    assert ctx.world_size == 1 and ctx.is_main and not ctx.distributed
    m = torch.nn.Linear(2, 2)
    assert D.wrap_ddp(m, ctx) is m
    assert D.all_reduce_mean({"a": 1.5}, ctx) == {"a": 1.5}
    assert Path(P.__file__).exists()
