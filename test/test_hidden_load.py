"""The probe-only ``hidden_load`` task: its label function, readouts, probe + evaluate on a tiny real run,
and that the shipped / exported heads do not change because of it."""

from __future__ import annotations

import copy
import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from test_report import TINY_EVAL
from test_train_helpers import tiny_cache
from test_train_probe import pretrain_tiny, tiny_probe_settings

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.data.hidden_load import HiddenLoadError, hidden_load
from biview_touch_ros.model.config import ModelConfig
from biview_touch_ros.model.heads import ALL_TASKS, ReadoutHeads
from biview_touch_ros.serving.checkpoint import load_checkpoint
from biview_touch_ros.train import evaluate as EV
from biview_touch_ros.train import probe as PR
from biview_touch_ros.train.baselines import DualBranchCNN, RawMLP
from biview_touch_ros.train.cachedata import open_cache
from biview_touch_ros.train.claims import CLAIM_IDS
from biview_touch_ros.train.fit import FitSettings, TaskLoss, fit_module
from biview_touch_ros.train.metrics import r2_score
from biview_touch_ros.train.readouts import PROBE_TASKS, BilateralProbeReadout, PerHandReadout, make_readout
from biview_touch_ros.train.scoring import counts, score

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "models" / "biview_small.pt"


# ---------------------------------------------------------------------------------------- label function
def test_hidden_load_is_the_mean_over_the_hidden_taxel_time_cells():
    # T = 4 frames = P 2 patches x L 2; C = 3 taxels in K = 2 regions (taxels 0, 1 -> region 0; 2 -> 1)
    x = np.array([[1, 2, 10], [3, 4, 20], [5, 6, 30], [7, 8, 40]], dtype=np.float32)
    region = np.array([0, 0, 1])
    m = np.zeros((2, 2), dtype=bool)
    m[0, 0] = True  # frames 0-1, taxels 0-1: 1, 2, 3, 4
    assert hidden_load(x, m, region, 2) == pytest.approx(2.5)
    m[1, 1] = True  # + frames 2-3, taxel 2: 30, 40
    assert hidden_load(x, m, region, 2) == pytest.approx((1 + 2 + 3 + 4 + 30 + 40) / 6)
    assert hidden_load(x, np.ones((2, 2), bool), region, 2) == pytest.approx(x.mean())
    assert math.isnan(hidden_load(x, np.zeros((2, 2), bool), region, 2))  # nothing hidden: no target
    # batched = per sample, chunking does not matter
    xs = np.stack([x, 2 * x, x + 1])
    ms = np.stack([m, m, np.ones((2, 2), bool)])
    want = [hidden_load(a, b, region, 2) for a, b in zip(xs, ms, strict=True)]
    np.testing.assert_allclose(hidden_load(xs, ms, region, 2), want)
    np.testing.assert_allclose(hidden_load(xs, ms, region, 2, chunk=1), want)
    assert want[1] == pytest.approx(2 * want[0]) and want[2] == pytest.approx(x.mean() + 1)


def test_hidden_load_rejects_bad_inputs_clearly():
    x = np.zeros((4, 3), np.float32)
    m = np.zeros((2, 2), bool)
    region = np.array([0, 0, 1])
    cases = [
        ((np.zeros(4), m, region, 2), "windows must be"),
        ((x, np.zeros((1, 2, 2), bool), region, 2), "masks must be"),
        ((x, m.astype(int), region, 2), "must be bool"),
        ((x, m, region, 3), "not P=2 patches of patch_len=3"),
        ((x, m, region, 0), "positive integer"),
        ((x, m, np.array([0, 1]), 2), r"region_of_taxel must be \(3,\)"),
        ((x, m, np.array([0, 1, 2]), 2), "ids in"),
        ((np.zeros((2, 4, 3)), np.zeros((3, 2, 2), bool), region, 2), "2 windows but 3 masks"),
        ((np.full((4, 3), np.nan), m, region, 2), "non-finite reading at frame 0, taxel 0"),
        ((x.astype(bool), m, region, 2), "real raw readings"),
    ]
    for args, msg in cases:
        with pytest.raises(HiddenLoadError, match=msg):
            hidden_load(*args)


def test_r2_is_relative_to_the_scored_targets_own_variance():
    y = np.array([1.0, 2.0, 3.0, np.nan])
    assert r2_score(y, np.array([1.0, 2.0, 3.0, 9.0])) == pytest.approx(1.0)
    assert r2_score(y, np.full(4, 2.0)) == pytest.approx(0.0)  # the set's own mean
    assert r2_score(y, np.array([3.0, 2.0, 1.0, 0.0])) == pytest.approx(1 - 8 / 2)
    assert math.isnan(r2_score(np.array([1.0, 1.0]), np.array([1.0, 2.0])))  # no variance
    preds = {"hidden_load": np.array([[1.0, 5.0], [9.0, 2.0], [7.0, 3.0]])}
    labels = {"hidden_load": np.array([[1.0, np.nan], [np.nan, 2.0], [np.nan, 3.0]])}
    rec = score(preds, labels, ())
    assert rec["hidden_load.r2"] == pytest.approx(1.0) and rec["hidden_load.mae"] == 0.0
    assert counts(labels, ())["hidden_load.n"] == 3
    assert "hidden_load.r2" not in score(preds, {}, ())  # no labels (e.g. full visibility): not scored


# ---------------------------------------------------------------------------------------- readouts
def test_every_readout_regresses_hidden_load_per_hand_and_shipped_heads_are_unchanged():
    cfg = ModelConfig.load("tiny")
    P, K, C = cfg.num_patches, 11, 290
    r = torch.randn(3, P, K, cfg.d_d), torch.randn(3, P, K, cfg.d_d)
    x = torch.randn(3, cfg.window, C), torch.randn(3, cfg.window, C)
    mods = {"bilateral": (make_readout("bilateral", cfg, P, K, ["phase", "hidden_load"], 0), r),
            "per_hand": (make_readout("per_hand", cfg, P, K, ["phase", "hidden_load"], 0), r),
            "raw_mlp": (RawMLP(cfg, C, 4, ["phase", "hidden_load"], 0), x),
            "dual_cnn": (DualBranchCNN(cfg, C, [4, 8], 5, 16, ["phase", "hidden_load"], 0), x),
            "only": (make_readout("bilateral", cfg, P, K, ["hidden_load"], 0), r)}
    assert isinstance(mods["bilateral"][0], BilateralProbeReadout)
    assert isinstance(mods["per_hand"][0], PerHandReadout)
    for name, (mod, inp) in mods.items():
        mod.eval()
        out = mod(*inp)
        assert out["hidden_load"].shape == (3, 2), name
        base = out["hidden_load"].detach().clone()
        from biview_touch_ros.train.readouts import set_regression_normalization

        set_regression_normalization(mod, "hidden_load", 2.0, 3.0)  # output = mean + std * raw
        torch.testing.assert_close(mod(*inp)["hidden_load"], 2.0 + 3.0 * base)
        assert "hidden_load_mean" in dict(mod.named_buffers()), name
    # the bilateral probe readout's phase head is exactly the ReadoutHeads a phase-only probe builds
    plain = ReadoutHeads(cfg, P, K, tasks=["phase"], seed=0).eval()
    torch.testing.assert_close(mods["bilateral"][0](*r)["phase"], plain(*r)["phase"])
    # without a probe-only task nothing changes: the same class and state-dict keys as before
    shipped = make_readout("bilateral", cfg, P, K, ALL_TASKS, 0)
    assert type(shipped) is ReadoutHeads
    assert not any("hidden_load" in k for k in shipped.state_dict())
    assert not any("hidden_load" in k for k in PerHandReadout(cfg, P, K, seed=0).state_dict())
    assert not any("hidden_load" in k for k in RawMLP(cfg, C, 4, seed=0).state_dict())
    with pytest.raises(ValueError, match="unknown readout task"):
        ReadoutHeads(cfg, P, K, tasks=["hidden_load"])  # the shipped heads do not know it
    assert PROBE_TASKS == (*ALL_TASKS, "hidden_load")


def test_force_standardization_is_unchanged_and_hidden_load_is_fitted_on_its_own():
    cfg = ModelConfig.load("tiny")
    P, K = cfg.num_patches, 11
    n = 32
    g = np.random.default_rng(0)
    labels = {"phase": g.integers(0, 6, (n, 2)), "contact": g.integers(0, 2, (n, 2)),
              "transition": g.integers(0, 2, (n, 2, 4)), "wrist": g.integers(0, 4, n),
              "force": g.uniform(0, 5, (n, 2)).astype(np.float32)}
    labels["force"][0, 0] = -1.0
    hl = np.full((n, 2), np.nan, np.float32)
    hl[: n // 2, 0] = g.uniform(0.1, 0.3, n // 2)
    hl[n // 2:, 1] = g.uniform(0.1, 0.3, n // 2)
    labels["hidden_load"] = hl
    fs = FitSettings(max_steps=30, batch_size=8, lr=3e-3, weight_decay=0.0, class_weighting="none",
                     class_weight_cap=10.0, loss_weights={})
    loss = TaskLoss(labels, ["force", "hidden_load"], fs)
    f = labels["force"][labels["force"] >= 0]
    assert (loss.force_mean, loss.force_std) == (float(f.mean()), float(f.std()))  # the old rule, same dtype
    h = hl[np.isfinite(hl)]
    assert loss.regression_stats["hidden_load"] == pytest.approx((h.mean(), h.std()))
    feats = torch.randn(n, 2, P, K, cfg.d_d)
    mod = make_readout("bilateral", cfg, P, K, ["phase", "hidden_load"], 0)
    info = fit_module(mod, lambda rows: (feats[rows, 0], feats[rows, 1]), labels, ["phase", "hidden_load"], fs, 0)
    assert "hidden_load" in info["final_terms"] and math.isfinite(info["final_terms"]["hidden_load"])
    assert float(mod.hidden_load_mean) == pytest.approx(h.mean(), rel=1e-5)
    with pytest.raises(ValueError, match="no 'hidden_load' entry"):
        TaskLoss({k: v for k, v in labels.items() if k != "hidden_load"}, ["hidden_load"], fs)


def test_settings_refuse_hidden_load_without_a_masked_visibility():
    with pytest.raises(ConfigError, match="masked target visibility"):
        tiny_probe_settings(tasks=["phase", "hidden_load"], visibilities=["full"])
    s = tiny_probe_settings(tasks=["phase", "hidden_load"], visibilities=["full", "region"])
    assert s.tasks_at("full") == ("phase",) and s.tasks_at("region") == ("phase", "hidden_load")
    assert PR.ProbeSettings.load(str(ROOT / "config" / "probe_hidden_load.yaml")).tasks == ("phase", "hidden_load")


def test_the_shipped_checkpoint_still_loads_with_its_five_heads():
    ckpt = load_checkpoint(SHIPPED)
    assert tuple(ckpt.heads["tasks"]) == ALL_TASKS
    keys = set(ckpt.heads["state_dict"])
    assert not any("hidden_load" in k for k in keys)
    fresh = ReadoutHeads(ckpt.config, ckpt.config.num_patches, 11, tasks=ALL_TASKS, seed=0)
    assert set(fresh.state_dict()) == keys  # the exported head set is still exactly these keys


# ---------------------------------------------------------------------------------------- probe + evaluate
@pytest.fixture(scope="module")
def hidden_run(tmp_path_factory):
    cache = tiny_cache(tmp_path_factory)
    root = tmp_path_factory.mktemp("hidden_load")
    backbones = {"biview": pretrain_tiny(cache, root / "cross", "cross"),
                 "within": pretrain_tiny(cache, root / "within", "within")}
    settings = tiny_probe_settings(tasks=["phase", "hidden_load"], visibilities=["region", "hand"], budgets=[0.5],
                                   eval_splits=["test"], max_eval_windows=40, max_steps=9, head_seeds=[0, 1])
    record = PR.run_probe(cache, root / "probe", backbones, ["raw_mlp"], settings, progress=False,
                          log=lambda *_: None)
    doc = copy.deepcopy(TINY_EVAL)
    doc["claims"].update(visibility="region", budget=0.5)
    doc["interventions"].update(budget=0.5, visibilities=["region", "hand"],
                                names=["paired", "temporal_shift", "zero_source"])
    doc["dependence"].update(methods=[])  # independent of the probe tasks (test_report covers it)
    eset = EV.EvaluateSettings.from_dict(doc, "tiny hidden-load eval")
    res = EV.run_evaluate(root / "probe", root / "eval", eset, report_dir=root / "report", log=lambda *_: None)
    print("stage seconds", res["timing_s"])
    return cache, root, backbones, record, res


def test_probe_fits_hidden_load_for_every_method_under_masked_visibilities(hidden_run):
    cache, root, _, record, _ = hidden_run
    assert set(record["methods"]) == {"biview", "random_init", "within/per_hand", "within/bilateral", "raw_mlp"}
    spec = record["targets"]["hidden_load"]
    assert spec["patch_len"] * spec["num_patches"] == 60 and spec["visibilities"] == ["region", "hand"]
    assert {r["visibility"] for r in record["runs"]} == {"region", "hand"}
    view = open_cache(cache)
    layout = HandLayout.default()
    masks = PR.VisibilityMasks(layout, len(view), spec["num_patches"], spec["visibility_seed"])
    for r in record["runs"]:
        with np.load(root / "probe" / r["predictions"]["test"]) as z:
            assert z["hidden_load"].shape == (z["index"].size, 2) and np.isfinite(z["hidden_load"]).all()
            idx, tgt = z["index"], z["target"]
        blob = torch.load(root / "probe" / r["heads"], weights_only=True)
        assert blob["tasks"] == ["phase", "hidden_load"]
    # the labels evaluate recomputes are the probe's own: one sample by hand, from the raw window
    j = 3
    side = view.left if tgt[j] == 0 else view.right
    mask = masks.mask_of(idx[j:j + 1], tgt[j:j + 1], "region")[0]
    want = hidden_load(np.asarray(side[idx[j]]), mask, layout.region_of_taxel, spec["patch_len"])
    got = PR.HiddenLoadTargets(view, layout, record).labels(idx, tgt, "region")
    assert got[j, tgt[j]] == pytest.approx(want, rel=1e-5) and np.isnan(got[j, 1 - tgt[j]])
    assert mask.any() and not mask.all()


def test_evaluate_scores_hidden_load_with_cis_and_makes_the_claims(hidden_run):
    _, root, _, _, res = hidden_run
    byv = res["label_efficiency_by_visibility"]
    for m in ("biview", "random_init", "within/per_hand", "within/bilateral", "raw_mlp"):
        for v in ("region", "hand"):
            for k in ("hidden_load.r2", "hidden_load.mae"):
                st = byv[m]["test"][v]["0.5"][k]
                assert math.isfinite(st["mean"]) and math.isfinite(st["ci_low"]) and st["ci_low"] <= st["ci_high"]
        groups = res["label_efficiency_by_task"][m]["test"]["region"]["0.5"]
        assert {"coupled", "uncoupled"} <= set(groups)
        assert math.isfinite(groups["coupled"]["hidden_load.r2"]["mean"])
    assert res["label_efficiency"] == {}  # no full visibility was probed
    claims = {c["id"]: c for c in res["claims"] if "hidden_load" in c["id"]
              and c["id"] != "hidden_load_needs_synchronized_source"}  # its own test below
    assert set(claims) == {"cross_completes_hidden_load_on_coupled", "pretrained_completes_hidden_load",
                           "no_hidden_load_gain_on_uncoupled"} <= set(CLAIM_IDS)
    for c in claims.values():
        assert c["holds"] in (True, False) and math.isfinite(c["ci_low"]) and math.isfinite(c["ci_high"])
        assert c["metric"].startswith("hidden_load.r2 difference (R²)")
    assert claims["pretrained_completes_hidden_load"]["reference"] == "random_init"
    assert claims["no_hidden_load_gain_on_uncoupled"]["margin"] == 0.02
    # the interventions score hidden_load under their own masks; stages needing full / other tasks are skipped
    iv = res["interventions"]["biview"]["test"]
    assert math.isfinite(iv["paired"]["region"]["metrics"]["hidden_load.r2"]["mean"])
    notes = " ".join(res["notes"])
    assert "transitions: skipped" in notes and "force: skipped" in notes and "calibration: no full" in notes
    assert res["force"] == {} and "transitions" not in res
    report = (root / "report" / "REPORT.md").read_text()
    assert "## Hidden-region load" in report and "cross_completes_hidden_load_on_coupled" in report
    assert (root / "report" / "hidden_load_r2.png").is_file()
    on_disk = {c["id"]: c for c in json.loads((root / "eval" / EV.EVAL_FILE).read_text())["claims"]}
    assert all(on_disk[k]["value"] == pytest.approx(c["value"]) for k, c in claims.items())


def test_hidden_load_claims_are_made_once_per_listed_visibility(hidden_run):
    _, _, _, _, res = hidden_run
    from biview_touch_ros.train.claims import build_claims

    doc = copy.deepcopy(TINY_EVAL)
    doc["claims"].update(visibility="region", budget=0.5, hidden_load_visibilities=["hand", "region"])
    eset = EV.EvaluateSettings.from_dict(doc, "tiny hidden-load eval, two claim visibilities")
    made = [c for c in build_claims(res, eset) if "hidden_load" in c["id"]
            and c["id"] != "hidden_load_needs_synchronized_source"]
    assert [c["id"] for c in made] == ["cross_completes_hidden_load_on_coupled", "pretrained_completes_hidden_load",
                                       "no_hidden_load_gain_on_uncoupled"] * 2
    assert [", hand," in c["metric"] for c in made] == [True] * 3 + [False] * 3
    assert all(", region," in c["metric"] for c in made[3:])
    # the region entries are the ones the default settings (region only) made
    by_default = {c["id"]: c for c in res["claims"] if "hidden_load" in c["id"]}
    for c in made[3:]:
        assert c["value"] == pytest.approx(by_default[c["id"]]["value"])
    # the hand entries are computed from the hand-visibility runs, not copies of the region ones
    assert any(c["value"] != pytest.approx(d["value"]) for c, d in zip(made[:3], made[3:], strict=True))
    doc["claims"]["hidden_load_visibilities"] = ["full"]
    with pytest.raises(ConfigError, match="hidden_load_visibilities"):
        EV.EvaluateSettings.from_dict(doc, "bad claim visibility")


def test_source_claim_is_the_paired_drop_of_the_intervention_heads(hidden_run):
    """hidden_load_needs_synchronized_source: R²(paired) - R²(intervention) per head, one entry per
    (visibility, listed intervention); an intervention outside the evaluated grid is reported as n/a."""
    _, _, _, _, res = hidden_run
    from biview_touch_ros.train.claims import build_claims
    from biview_touch_ros.train.metrics import mean_ci

    doc = copy.deepcopy(TINY_EVAL)
    names = ["temporal_shift", "zero_source", "cross_session_mismatched_motion"]  # the last is not evaluated
    doc["claims"].update(visibility="region", budget=0.5, hidden_load_visibilities=["hand", "region"],
                         hidden_load_source_interventions=names)
    doc["interventions"].update(budget=0.5)
    eset = EV.EvaluateSettings.from_dict(doc, "tiny hidden-load eval, source claims")
    made = [c for c in build_claims(res, eset) if c["id"] == "hidden_load_needs_synchronized_source"]
    assert [(c["reference"], c["metric"].split(", ")[2]) for c in made] == [
        (name, vis) for vis in ("hand", "region") for name in names]
    iv = res["interventions"]["biview"]["test"]
    for c in made:
        vis = c["metric"].split(", ")[2]
        if c["reference"] == names[-1]:
            assert c["holds"] is None and not math.isfinite(c["value"]) and c["detail"]
            continue
        paired = iv["paired"][vis]["values"]["hidden_load.r2"]
        other = iv[c["reference"]][vis]["values"]["hidden_load.r2"]
        assert len(paired) == len(other) == 4  # draws x head seeds of the interventions budget
        want = mean_ci([a - b for a, b in zip(paired, other, strict=True)], iv["paired"][vis]["draws"])
        assert c["value"] == pytest.approx(want["mean"]) and c["ci_low"] == pytest.approx(want["ci_low"])
        assert c["holds"] == (want["ci_low"] > 0) and c["rule"] == "greater" and c["n"] == 4
        assert c["method"] == "biview" and "(R²)" in c["metric"] and "budget 0.5" in c["metric"]
    # the evaluation's own default list (temporal_shift, cross_session_matched_phase): the second is not in the grid
    default = [c for c in res["claims"] if c["id"] == "hidden_load_needs_synchronized_source"]
    assert [c["reference"] for c in default] == ["temporal_shift", "cross_session_matched_phase"]
    assert math.isfinite(default[0]["value"]) and default[1]["holds"] is None
    doc["claims"]["hidden_load_source_interventions"] = ["paired"]
    with pytest.raises(ConfigError, match="hidden_load_source_interventions"):
        EV.EvaluateSettings.from_dict(doc, "the paired condition is not an intervention")


def test_export_of_a_hidden_load_probe_writes_only_the_shipped_heads(hidden_run, tmp_path):
    cache, root, backbones, record, _ = hidden_run
    settings = tiny_probe_settings(tasks=["phase", "hidden_load"], visibilities=["region", "hand"], budgets=[0.5],
                                   max_steps=3)
    path = PR.export_checkpoint(tmp_path / "x.pt", backbones["biview"], root / "probe", open_cache(cache), settings,
                                HandLayout.default(), record, name="biview", log=lambda *_: None)
    heads, cfg = load_checkpoint(path).heads, load_checkpoint(path).config
    assert not any("hidden_load" in k for k in heads["state_dict"])
    assert set(heads["state_dict"]) == set(ReadoutHeads(cfg, cfg.num_patches, 11).state_dict())


def test_shipped_checkpoint_file_is_untouched():
    """models/biview_small.pt is byte-identical to the committed file (git's blob hash)."""
    import subprocess

    try:
        committed = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD:models/biview_small.pt"],
                                   capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    data = SHIPPED.read_bytes()
    blob = hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()
    assert blob == committed
