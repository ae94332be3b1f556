"""``torchrun --nproc-per-node 2`` on CPU (gloo): DDP pretraining keeps both ranks identical."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from test_train_helpers import tiny_cache

from biview_touch_ros.train import pretrain as P
from biview_touch_ros.train.config import TrainConfig

RANK_SCRIPT = textwrap.dedent(
    """
    import sys, torch
    from biview_touch_ros.train import distributed as D
    from biview_touch_ros.train.config import TrainConfig
    from biview_touch_ros.train.pretrain import Pretrainer

    cache, out, dtype = sys.argv[1], sys.argv[2], sys.argv[3]
    budget = None if sys.argv[4] == "none" else float(sys.argv[4])
    torch.set_num_threads(1)
    ctx = D.init_distributed("cpu")
    cfg = TrainConfig.load("tiny").replace(steps=3, batch_size=4, warmup_steps=1, log_every=1, dtype=dtype,
                                           probe_every=1 if budget is not None else None, probe_split="train",
                                           probe_windows=16)
    tr = Pretrainer(cache, out, cfg, ctx=ctx, progress=False)
    result = tr.run(budget_s=budget)
    torch.save({"model": tr.model.state_dict(), "teacher": tr.teacher.encoder.state_dict(),
                "world": ctx.world_size, "end_step": result.end_step}, f"{out}/rank{ctx.rank}.pt")
    D.shutdown(ctx)
    """
)


def _torchrun() -> str:
    exe = Path(sys.executable).with_name("torchrun")
    if exe.exists():
        return str(exe)
    found = shutil.which("torchrun")
    if not found:
        pytest.skip("torchrun is not installed next to this Python")
    return found


def _run_ranks(tmp_path: Path, cache: Path, name: str, dtype: str, budget: str) -> tuple[dict, dict, Path]:
    script = tmp_path / "rank_job.py"
    script.write_text(RANK_SCRIPT)
    out = tmp_path / name
    out.mkdir()
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(
        [_torchrun(), "--standalone", "--nproc-per-node", "2", str(script), str(cache), str(out), dtype, budget],
        capture_output=True, text=True, timeout=180, env=env,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return torch.load(out / "rank0.pt", weights_only=True), torch.load(out / "rank1.pt", weights_only=True), out


@pytest.mark.slow
def test_bf16_ranks_stop_together_on_a_wall_time_budget_with_rank0_probing(tmp_path_factory, tmp_path):
    cache = tiny_cache(tmp_path_factory)
    r0, r1, out = _run_ranks(tmp_path, cache, "bf16", "bfloat16", "0")
    assert r0["end_step"] == r1["end_step"] == 1  # rank 1 did not run on (or hang) while rank 0 stopped
    for part in ("model", "teacher"):
        diff = [k for k in r0[part] if not torch.equal(r0[part][k], r1[part][k])]
        assert not diff, f"{part} differs between ranks: {diff[:5]}"
    assert all(v.dtype == torch.float32 for v in r0["model"].values() if v.is_floating_point())


@pytest.mark.slow
def test_torchrun_two_cpu_ranks_end_with_identical_weights(tmp_path_factory, tmp_path):
    cache = tiny_cache(tmp_path_factory)
    r0, r1, out = _run_ranks(tmp_path, cache, "ddp", "float32", "none")
    assert r0["world"] == r1["world"] == 2
    for part in ("model", "teacher"):
        diff = [k for k in r0[part] if not torch.equal(r0[part][k], r1[part][k])]
        assert not diff, f"{part} differs between ranks: {diff[:5]}"
    # rank 0 alone wrote the run files
    assert (out / P.CHECKPOINT_FILE).is_file() and (out / P.METRICS_FILE).is_file()

    # the 2 x 2-window ranks reproduce the single-process 4-window run (up to reduction order)
    torch.set_num_threads(1)
    cfg = TrainConfig.load("tiny").replace(steps=3, batch_size=4, warmup_steps=1, log_every=1)
    single = P.Pretrainer(cache, tmp_path / "single", cfg, progress=False)
    single.run()
    ref = single.model.state_dict()
    worst = max(float((ref[k].float() - r0["model"][k].float()).abs().max()) for k in ref)
    assert worst < 1e-3, worst
    moved = max(float((ref[k].float() - P.Pretrainer(cache, tmp_path / "fresh", cfg, progress=False)
                       .model.state_dict()[k].float()).abs().max()) for k in ref)
    print(f"DDP vs single-process max |diff| {worst:.2e}; training moved weights by up to {moved:.2e}")
    assert moved > 10 * worst  # training moved the weights far more than the DDP/single gap
