"""``biview-touch bench``: the runtime axis on the tiny config (real torch, real OpenVINO), one run."""

from __future__ import annotations

import argparse
import importlib.util
import json

import pytest

from biview_touch_ros.commands import bench
from biview_touch_ros.serving.bench_settings import RUNTIMES, BenchSettings
from biview_touch_ros.serving.runtime_settings import RUNTIME_NAMES

HAVE_OPENVINO = importlib.util.find_spec("openvino") is not None


def _args(tmp_path, **kw) -> argparse.Namespace:
    base = dict(bench_config=None, configs=["tiny"], runtimes=None, dtypes=None, batch_sizes=[1, 2],
                max_seconds=0.2, checkpoint=None, threads=[1], json=str(tmp_path / "bench.json"), train=None,
                train_config=None, rounds=2, candidates=None, cache_dir=str(tmp_path / "cache"))
    base.update(kw)
    return argparse.Namespace(**base)


def test_bench_settings_know_every_runtime_and_refuse_repeated_cells():
    assert RUNTIMES == RUNTIME_NAMES
    s = BenchSettings.load(None)
    assert s.cells[0].runtime == "torch" and s.cells[0].dtype == "float32"
    doc = s.to_dict()
    doc["cells"] = [doc["cells"][0], doc["cells"][0]]
    with pytest.raises(Exception, match=r"cells\[1\].*repeated"):
        BenchSettings.from_dict(doc, "bench.yaml")


@pytest.mark.skipif(not HAVE_OPENVINO, reason="openvino is not installed in this venv")
def test_bench_measures_every_runtime_cell_side_by_side_with_diffs_and_ratios(tmp_path, capsys):
    args = _args(tmp_path, runtimes=["torch", "openvino"])
    assert bench.main(args) == 0
    text = capsys.readouterr().out
    result = json.loads((tmp_path / "bench.json").read_text())
    rows = {(r["runtime"], r["dtype"], r["batch"]): r for r in result["rows"]}
    # torch fp32 / bf16, openvino fp32 / bf16 (bench.yaml cells of these runtimes) x batches 1, 2
    assert set(rows) == {(rt, dt, b) for rt in ("torch", "openvino") for dt in ("float32", "bfloat16") for b in (1, 2)}
    for b in (1, 2):
        base = rows[("torch", "float32", b)]
        assert base["speedup_vs_eager_fp32"] == pytest.approx(1.0)
        assert base["max_abs_diff_prob"] == 0.0 and base["max_abs_diff_force"] == 0.0
        ov = rows[("openvino", "float32", b)]
        assert ov["max_abs_diff_prob"] < 1e-4 and ov["check_passed"]
        assert ov["speedup_vs_eager_fp32"] == pytest.approx(base["p50_ms"] / ov["p50_ms"])
    for r in result["rows"]:
        assert r["iters"] >= 2 and r["p99_ms"] >= r["p50_ms"] > 0
        assert r["gflop_per_window"] > 0 and 0 < r["roofline_frac"]
        assert r["windows_per_s"] == pytest.approx(r["batch"] / (r["p50_ms"] / 1e3))
    assert rows[("openvino", "float32", 1)]["build_seconds"] > 0
    assert "| tiny | openvino | float32 | 1 | 1 |" in text and "interleaved timing rounds" in text
    # a second run on the same cache loads the IR instead of converting
    assert bench.main(_args(tmp_path, runtimes=["openvino"], dtypes=["float32"], batch_sizes=[1])) == 0
    again = json.loads((tmp_path / "bench.json").read_text())["rows"][0]
    assert again["runtime"] == "openvino" and again["check_passed"]


def test_bench_refuses_a_selection_that_matches_no_cell(tmp_path, capsys):
    bad = tmp_path / "torch_only.yaml"
    bad.write_text("extends: bench.yaml\ncells: [{runtime: torch, dtype: float32}]\n")
    assert bench.main(_args(tmp_path, bench_config=str(bad), runtimes=["openvino"])) == 2
    assert "no bench.yaml cell matches" in capsys.readouterr().err
