"""evaluate + report on a tiny real run: every stage runs, tables carry the run's own numbers."""

from __future__ import annotations

import argparse
import copy
import json

import pytest
from test_train_helpers import tiny_cache
from test_train_probe import pretrain_tiny, tiny_probe_settings

from biview_touch_ros.commands import evaluate as EVC
from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.train import evaluate as EV
from biview_touch_ros.train import probe as PR
from biview_touch_ros.train import report as RP

TINY_EVAL = {
    "main_method": "biview", "reference_methods": ["within/per_hand", "within/bilateral"],
    "sync_ablation": {"with": "biview", "without": "no_sync"},
    "layout_ablation": {"with": "biview", "without": "no_layout"},
    "compute_dtype": "float32", "batch_size": 8,
    "interventions": {"methods": ["biview"], "split": "test", "budget": 0.25, "max_windows": 4,
                      "visibilities": ["full", "region", "hand"],
                      "names": ["paired", "cross_session_matched_phase", "temporal_shift", "region_permutation",
                                "zero_source", "no_cross_attention"],
                      "same_task": True, "shift_frames": 120, "seed": 0},
    "transitions": {"split": "heldout_task", "names": ["paired", "zero_source", "no_cross_attention"]},
    "force": {"split": "test", "visibilities": ["region", "hand"]},
    "dependence": {"methods": ["biview"], "tasks": ["block_handover"], "windows_per_group": 2, "controls": 1,
                   "repeats": 3, "batch_size": 2, "seed": 0},
    "calibration": {"split": "test", "budget": 0.25, "methods": []},
    "claims": {"split": "test", "visibility": "hand", "budget": 0.25, "random_init": "random_init",
               "coupling_metric": "phase.bacc", "no_gain_margin": 2.0,
               "calibration_tasks": ["phase", "contact", "transition", "wrist"]},
}


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    cache = tiny_cache(tmp_path_factory)
    root = tmp_path_factory.mktemp("report")
    backbones = {name: pretrain_tiny(cache, root / name, variant)
                 for name, variant in (("biview", "cross"), ("no_sync", "no_sync"), ("within", "within"))}
    probe = tiny_probe_settings(eval_splits=["test", "heldout_task"], budgets=[0.25], max_eval_windows=12, max_steps=6)
    PR.run_probe(cache, root / "probe", backbones, ["raw_mlp"], probe, progress=False, log=lambda *_: None)
    settings = EV.EvaluateSettings.from_dict(copy.deepcopy(TINY_EVAL), "tiny eval")
    res = EV.run_evaluate(root / "probe", root / "eval", settings, report_dir=root / "report", log=lambda *_: None)
    print("stage seconds", res["timing_s"])
    return root, res


@pytest.mark.slow
def test_every_stage_produces_results(evaluated):
    root, res = evaluated
    on_disk = json.loads((root / "eval" / EV.EVAL_FILE).read_text())
    methods = {"biview", "no_sync", "within/per_hand", "within/bilateral", "raw_mlp", "random_init"}
    assert set(on_disk["label_efficiency"]) == methods
    for m in methods:  # every method at every probed visibility, with CIs over draws x seeds
        for vis in ("full", "hand"):
            stat = on_disk["label_efficiency_by_visibility"][m]["test"][vis]["0.25"]["phase.bacc"]
            assert stat["n"] == 4 and stat["ci_low"] <= stat["mean"] <= stat["ci_high"], (m, vis)
        groups = set(on_disk["label_efficiency_by_task"][m]["test"]["full"]["0.25"])
        assert {"coupled", "uncoupled"} <= groups or "coupled" in groups
    claims = json.loads((root / "eval" / EV.CLAIMS_FILE).read_text())["claims"]
    from biview_touch_ros.train.claims import CLAIM_IDS
    assert {c["id"] for c in claims} == set(CLAIM_IDS)
    for c in claims:
        assert set(c) >= {"id", "question", "method", "reference", "metric", "value", "ci_low", "ci_high", "holds"}
        if c["holds"] is not None:  # holds follows from the interval, never typed
            assert c["holds"] == {"greater": c["ci_low"] > 0, "less": c["ci_high"] < 0,
                                  "no_gain": c["ci_high"] < c["margin"]}[c["rule"]]
    rirc = next(c for c in claims if c["id"] == "pretrained_beats_random_init")
    assert rirc["reference"] == "random_init" and rirc["n"] == 4
    # interventions use every draw x seed of the heads trained at their visibility, CIs clustered by draw
    paired = on_disk["interventions"]["biview"]["test"]["paired"]
    assert all(paired[v]["draws"] == [0, 0, 1, 1] for v in ("full", "region", "hand"))
    assert "hand visibility" in paired["hand"]["heads"] and "full visibility" in paired["region"]["heads"]
    sync = next(c for c in claims if c["id"] == "l_sync_gives_shift_sensitivity")
    assert sync["n"] == 4 and "2 draw means" in sync["ci_method"]
    cal = on_disk["calibration"]["biview"]
    assert set(cal) <= {"phase", "contact", "transition", "wrist"} and cal
    assert all(st["runs"] == 4 and st["temperature"]["mean"] > 0 for st in cal.values())
    grid = on_disk["interventions"]["biview"]["test"]
    assert set(grid) == set(TINY_EVAL["interventions"]["names"])
    assert set(grid["paired"]) == {"full", "region", "hand"}
    assert set(on_disk["interventions"]["no_sync"]["test"]) == {"paired", "temporal_shift"}
    assert set(on_disk["transitions"]["biview"]["heldout_task"]) == {"paired", "zero_source", "no_cross_attention"}
    assert set(on_disk["force"]) == {"biview", "no_sync", "within/per_hand", "within/bilateral", "random_init"}
    deps = on_disk["dependence"]["biview"]
    assert {d["direction"] for d in deps} == {"L<-R", "R<-L"} and all(d["task"] == "block_handover" for d in deps)
    assert any("teacher = EMA teacher" in n for n in on_disk["notes"])


def test_report_tables_show_the_runs_numbers(evaluated):
    root, res = evaluated
    text = (root / "report" / RP.REPORT_FILE).read_text()
    for heading in ("## Label efficiency", "## Synchronization-loss ablation", "## Source-context interventions",
                    "## Future contact transitions", "## Force regression", "## Region dependence maps",
                    "## Findings", "## Label efficiency by target visibility", "## Phase bAcc by task",
                    "## Probe fitting as run", "## Calibration"):
        assert heading in text
    stat = res["label_efficiency"]["biview"]["test"]["0.25"]["phase.bacc"]
    assert RP._ms(stat) in text
    for png in ("label_efficiency.png", "confusion_phase.png", "intervention_drops.png", "loss_biview.png"):
        assert (root / "report" / png).stat().st_size > 1000, png
        assert f"({png})" in text
    # change a number in the record: the rendered table follows it (nothing is typed in)
    edited = copy.deepcopy(res)
    edited["label_efficiency"]["biview"]["test"]["0.25"]["phase.bacc"] = {
        "mean": 0.98765, "std": 0.0, "n": 2, "min": 0, "max": 1, "ci_low": 0.97654, "ci_high": 0.99876}
    assert "98.77 [97.65, 99.88]" in RP.render_markdown(edited)
    assert "98.77 [97.65, 99.88]" not in text
    edited["claims"][0] = {**edited["claims"][0], "value": 12.3456, "ci_low": 1.0, "ci_high": 20.0, "holds": True}
    assert "+12.346 [+1.000, +20.000]" in RP.render_markdown(edited)


def test_evaluate_errors_are_clear(tmp_path, capsys):
    with pytest.raises(ConfigError, match=r"interventions\.names\[1\]: expected one of"):
        bad = copy.deepcopy(TINY_EVAL)
        bad["interventions"]["names"] = ["paired", "swap_everything"]
        EV.EvaluateSettings.from_dict(bad, "x")
    parser = argparse.ArgumentParser()
    EVC.add_arguments(parser)
    rc = EVC.main(parser.parse_args([str(tmp_path)]))
    err = capsys.readouterr().err
    assert rc == 2 and "not a probe run" in err and "Traceback" not in err
    assert EV.EvaluateSettings.load().main_method == "biview"
