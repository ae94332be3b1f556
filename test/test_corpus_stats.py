"""Corpus statistics, wrist trace, contact-free coupling and test-split coverage.

A tiny corpus (three tasks of corpus_small.yaml: one coupled, two uncoupled; ~9 sessions each)
is written as real bags once per module; its statistics are computed both during generation
(from the in-memory recordings) and from the bags read back.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.data.corpus import config as corpus_config
from biview_touch_ros.data.corpus.generate import generate_corpus
from biview_touch_ros.data.corpus.motion import Move, WristModel, rotate
from biview_touch_ros.data.corpus.physics import PatternSampler, apply_holding_load, couple, holding_load
from biview_touch_ros.data.corpus.plan import plan_corpus
from biview_touch_ros.data.corpus.stats import STATS_FILE, corpus_stats, load_corpus_signals, written_config
from biview_touch_ros.data.corpus.tasks import parse_tasks

LAYOUT = HandLayout.default()
C, K = LAYOUT.num_taxels, LAYOUT.num_regions
REGION = {n: i for i, n in enumerate(LAYOUT.region_names)}
TASKS = ["supported_box", "asymmetric_motion", "dual_inserts"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> dict:
    out = tmp_path_factory.mktemp("corpus_stats")
    res = generate_corpus("corpus_small.yaml", out, overrides={"hours": 0.45}, tasks=TASKS, progress=False)
    return {"out": out, "res": res, "stats": json.loads((out / STATS_FILE).read_text()),
            "manifest": json.loads((out / "corpus.json").read_text())}


def test_stats_file_states_what_was_measured_and_matches_the_bags(tiny: dict) -> None:
    st = tiny["stats"]
    assert set(st["tasks"]) == set(TASKS)
    m = st["measured"]
    assert "taxel readings" in m["signal"] and "force topic" in m["holding_mask"]
    assert "ridge" in m["completion"] and "alternate sessions" in m["completion"]
    assert m["settings"]["ridge_alpha"] == tiny["manifest"]["config"]["stats"]["ridge_alpha"]
    for t in st["tasks"].values():
        assert t["sessions"] >= 6
    # recomputed from the bags read back: the same numbers as from the in-memory recordings
    man, signals = load_corpus_signals(tiny["out"])
    again = corpus_stats(signals, man["tasks"], written_config(man), K)
    assert json.loads(json.dumps(again["tasks"])) == st["tasks"]


def test_coupled_task_shows_coupling_uncoupled_tasks_none(tiny: dict) -> None:
    st = tiny["stats"]["tasks"]
    box = st["supported_box"]
    assert box["coupled"]
    assert box["xcorr"]["r"] > 0.5 and 0 < box["xcorr"]["lag_s"] <= 0.3, box["xcorr"]  # support follows
    tg = box["completion"]["targets"]
    assert tg["gain"] > 0.1 and tg["r2_own_other"] > tg["r2_own"], tg
    assert box["completion"]["all"]["gain"] > 0.0
    for name in ("asymmetric_motion", "dual_inserts"):
        t = st[name]
        assert not t["coupled"] and t["completion"]["targets"] is None
        assert abs(t["completion"]["all"]["gain"]) < 0.05, (name, t["completion"]["all"])
        assert abs(t["xcorr"]["r"]) < 0.25, (name, t["xcorr"])


def test_wrist_trace_while_holding_and_none_for_an_empty_hand(tiny: dict) -> None:
    wt = tiny["stats"]["tasks"]["asymmetric_motion"]["wrist_trace"]  # active holds a block, support mimics empty
    assert wt["holding"]["frames"] > 1000 and wt["empty"]["frames"] > 1000
    assert wt["holding"]["corr"] > 0.3, wt
    assert abs(wt["empty"]["corr"]) < 0.1, wt


def test_contact_free_reaction_loads_a_region_without_own_contact(tiny: dict) -> None:
    """supported_box: the support hand holds the box with its palm; ring and little carry no own
    contact, yet the box pressed by the active hand pushes into them (needs_contact: false)."""
    man = tiny["manifest"]
    task = man["tasks"]["supported_box"]
    free = np.asarray(task["coupling_free"]["support<-active"])
    targets = np.flatnonzero(free.any(axis=1))
    assert {REGION["ring"], REGION["little"]} <= set(targets.tolist())
    np.testing.assert_array_less(-1e-12, free)
    assert (np.abs(free) <= np.abs(np.asarray(task["coupling"]["support<-active"])) + 1e-9).all()
    shares = man["config"]["tasks"][[t["name"] for t in man["config"]["tasks"]].index("supported_box")]
    assert not {"ring", "little"} & set(shares["params"]["hold_grasp"])  # no own contact there
    from rosbags.rosbag2 import Reader

    seen = 0
    for s in man["sessions"]:
        if s["task"] != "supported_box":
            continue
        sup = s["roles"]["support"]
        with Reader(tiny["out"] / s["bag"]) as r:
            conns = [c for c in r.connections if c.topic == s["topics"][sup]["force"]]
            f = np.stack([np.frombuffer(bytes(raw), "<f4", C, len(raw) - 4 * C) for _, _, raw in r.messages(conns)])
        ring = f[:, LAYOUT.region_of_taxel == REGION["ring"]].sum(1)
        assert ring.max() > 0.3, ring.max()  # newtons on a region the support hand never touched with
        assert (ring == 0).mean() > 0.3  # only while the active hand presses
        seen += 1
    assert seen >= 4


def test_couple_contact_free_blocks_follow_the_equation() -> None:
    rng = np.random.default_rng(2)
    T = 40
    own_R = np.zeros((T, K))
    own_R[:, 6] = np.linspace(0.0, 3.0, T)
    pat = np.zeros(C)
    idx6 = LAYOUT.taxels_of_region(6)
    pat[idx6] = 1.0 / len(idx6)
    own_F = own_R[:, 6:7] * pat[None, :]
    src = rng.random((T, K)) * 4
    M, Mf = np.zeros((K, K)), np.zeros((K, K))
    M[6, 0] = -0.5  # gated load sharing
    M[3, [1, 2]] = 0.3  # region 3 has no contact: only the free part reaches it
    Mf[3, [1, 2]] = 0.3
    P = np.zeros((K, C))
    P[3] = PatternSampler(LAYOUT, (0.006, 0.01), 0.05, 0.002).sample(np.eye(K)[3], rng)[0]
    F, R = couple(own_F, own_R, src, M, 0.3, LAYOUT.region_of_taxel, M_free=Mf, free_pattern=P)
    gate = np.clip(own_R[:, 6] / 0.3, 0, 1)
    np.testing.assert_allclose(R[:, 6], np.maximum(own_R[:, 6] - gate * 0.5 * src[:, 0], 0))
    np.testing.assert_allclose(R[:, 3], 0.3 * (src[:, 1] + src[:, 2]))
    idx3 = LAYOUT.taxels_of_region(3)
    np.testing.assert_allclose(F[:, idx3].sum(1), R[:, 3])
    np.testing.assert_allclose(F.sum(1), R.sum(1))
    assert F.min() >= 0
    # without M_free the same matrix is gated: region 3 (no contact) gets nothing
    _, Rg = couple(own_F, own_R, src, M, 0.3, LAYOUT.region_of_taxel)
    assert not Rg[:, 3].any()
    with pytest.raises(ValueError, match="free_pattern"):
        couple(own_F, own_R, src, M, 0.3, LAYOUT.region_of_taxel, M_free=Mf)


def test_holding_load_follows_wrist_acceleration_and_tilt_only_through_contact() -> None:
    t = np.arange(0, 3, 1 / 60)
    lift = Move(t0=0.5, duration_s=0.8, dpos=np.array([0.0, 0.0, 0.15]), drot=np.zeros(3))
    tilt = Move(t0=1.6, duration_s=0.6, dpos=np.zeros(3), drot=np.array([0.0, 0.4, 0.0]))
    w = WristModel("right", np.zeros(3), np.array([0, 0, 0, 1.0]), [lift, tilt], 0, 0, np.ones((2, 3, 1)),
                   np.zeros((2, 3, 1)))
    fine = np.arange(0, 3, 1 / 2000)
    pos, _ = w.displacement(fine)
    np.testing.assert_allclose(w.kinematics(fine)[0][2:-2], np.gradient(np.gradient(pos, fine, axis=0), fine,
                                                                        axis=0)[2:-2], atol=0.01)
    acc, rot = w.kinematics(t)
    n0 = np.array([0.0, 0.0, 1.0])
    load = holding_load(acc, rotate(n0, rot), n0, 0.4, 9.81)
    during = (t > lift.t0) & (t < lift.end)
    np.testing.assert_allclose(load[during], 0.4 * acc[during, 2], atol=1e-9)  # m a_n while upright
    end = t > tilt.end + 0.05
    np.testing.assert_allclose(load[end], 0.4 * 9.81 * (np.cos(0.4) - 1.0), rtol=1e-6)  # m g delta cos(theta)
    # through contact only: a hand holding with two regions vs an empty hand
    R = np.zeros((len(t), K))
    R[:, [0, 1]] = 2.0
    Fx = np.zeros((len(t), C))
    Fx[:, LAYOUT.region_of_taxel == 0] = 2.0 / (LAYOUT.region_of_taxel == 0).sum()
    Fx[:, LAYOUT.region_of_taxel == 1] = 2.0 / (LAYOUT.region_of_taxel == 1).sum()
    F2, R2 = apply_holding_load(Fx, R, R, load, 0.3, LAYOUT.region_of_taxel)
    np.testing.assert_allclose(R2.sum(1), 4.0 + load)
    np.testing.assert_allclose(F2.sum(1), R2.sum(1))
    assert not R2[:, 2:].any()
    F0, R0 = apply_holding_load(np.zeros_like(Fx), np.zeros_like(R), np.zeros_like(R), load, 0.3,
                                LAYOUT.region_of_taxel)
    assert not F0.any() and not R0.any()  # an empty hand feels nothing of its wrist
    _, Rn = apply_holding_load(Fx, R, R, -10 * np.abs(load) - 5, 0.3, LAYOUT.region_of_taxel)
    assert Rn.min() >= 0  # never negative


def test_train_plan_covers_every_task_and_role_in_test() -> None:
    cfg = corpus_config.load_corpus_config("corpus_train.yaml")
    tasks = parse_tasks(cfg.tasks, LAYOUT)
    plans, parts = plan_corpus(cfg, tasks)
    held = cfg.splits.heldout_task
    by = {s: [p for p in plans if p.split == s] for s in ("train", "val", "test", "heldout_task")}
    assert len(plans) >= 200 and 0.05 * len(by["train"]) >= 10, {k: len(v) for k, v in by.items()}
    names = {t.name for t in tasks} - {held}
    assert {(p.task.name, p.active) for p in by["test"]} == {(n, s) for n in names for s in ("left", "right")}
    assert {p.task.name for p in by["val"]} == names
    assert {(p.task.name, p.active) for p in by["train"]} == {(n, s) for n in names for s in ("left", "right")}
    assert {p.task.name for p in by["heldout_task"]} == {held}
    assert not {p.task.name for k in ("train", "val", "test") for p in by[k]} & {held}
    counts = np.bincount([parts.index(p.participant) for p in plans])
    assert counts.max() - counts.min() <= 2  # participants carry equal shares
    small = corpus_config.load_corpus_config("corpus_small.yaml")
    sp, _ = plan_corpus(small, parse_tasks(small.tasks, LAYOUT))
    assert {p.task.name for p in sp if p.split == "test"} == names
    assert all(any(p.split == s for p in sp) for s in ("train", "val", "test", "heldout_task"))


def test_new_config_keys_are_validated() -> None:
    doc = corpus_config.load_raw("corpus_small.yaml")
    doc["stats"]["ridge_lag_s"] = [0.1, 0.3]
    with pytest.raises(ConfigError, match=r"stats\.ridge_lag_s: .* must include 0"):
        corpus_config.CorpusSettings.from_dict(doc)
    doc = corpus_config.load_raw("corpus_small.yaml")
    doc["wrist_load"]["normal"] = [0.0, 0.5, 0.5]
    with pytest.raises(ConfigError, match=r"wrist_load\.normal: .* unit vector"):
        corpus_config.CorpusSettings.from_dict(doc)
    doc = corpus_config.load_raw("corpus_small.yaml")
    doc["splits"]["test_coverage"] = "all"
    with pytest.raises(ConfigError, match=r"splits\.test_coverage: expected one of"):
        corpus_config.CorpusSettings.from_dict(doc)
    doc = corpus_config.load_raw("corpus_small.yaml")
    box = next(t for t in doc["tasks"] if t["name"] == "supported_box")
    box["coupling"]["support<-active"][0].update(gain=-0.3, needs_contact=False)
    cfg = corpus_config.CorpusSettings.from_dict(doc)
    with pytest.raises(ConfigError, match=r"\(supported_box\)\.coupling\.support<-active\[0\]\.needs_contact"):
        parse_tasks(cfg.tasks, LAYOUT)
    doc = corpus_config.load_raw("corpus_small.yaml")
    doc["tasks"][0]["wrist_load"] = {"roles": ["both"]}
    cfg = corpus_config.CorpusSettings.from_dict(doc)
    with pytest.raises(ConfigError, match=r"tasks\[0\]\.wrist_load\.roles\[0\]: expected one of"):
        parse_tasks(cfg.tasks, LAYOUT)


def test_stats_settings_do_not_change_the_bag_digest(tmp_path: Path) -> None:
    a = corpus_config.load_corpus_config("corpus_small.yaml")
    b = a.to_dict()
    b["stats"]["ridge_alpha"] = 5.0
    assert corpus_config.config_digest(a) == corpus_config.config_digest(b)
    b["wrist_load"]["gravity_m_s2"] = 9.0
    assert corpus_config.config_digest(a) != corpus_config.config_digest(b)


#: Regression pin, measured with the pre-refactor loader (data/corpus/config.py + data/corpus/schema.py of
#: commit a4f0c83, before the corpus config became CorpusSettings): config_digest of each shipped config alone,
#: and of {config, layout fingerprint, generator version} as recorded in every bag and corpus.json. Written
#: corpora are matched (--resume) by the second one, so neither may change with the loader.
PRE_REFACTOR_DIGESTS = {
    "corpus_small.yaml": ("292aa8d0583b7386", "b282f7d920272c3b"),
    "corpus_train.yaml": ("09bfc34b7e884e25", "a9eafc22fbd57c3e"),
}


@pytest.mark.parametrize("name", sorted(PRE_REFACTOR_DIGESTS))
def test_shipped_config_digests_match_the_pre_refactor_loader(name: str) -> None:
    from biview_touch_ros.data.corpus.generate import GENERATOR_VERSION

    cfg = corpus_config.load_corpus_config(name)
    layout = corpus_config.corpus_layout(cfg.corpus.layout)
    recorded = corpus_config.config_digest({"config": cfg, "layout": layout.fingerprint(),
                                            "generator": GENERATOR_VERSION})
    assert (corpus_config.config_digest(cfg), recorded) == PRE_REFACTOR_DIGESTS[name]
    assert corpus_config.config_digest(cfg.to_dict()) == corpus_config.config_digest(cfg)


def test_mask_incentive_draws_pretraining_masks_and_measures_the_other_hands_gain(tiny: dict) -> None:
    from biview_touch_ros.data.corpus.mask_stats import format_markdown, masking_incentive, sample_masks

    groups = LAYOUT.group_region_mask()
    rng = np.random.default_rng(0)
    masks = sample_masks(groups, 0.5, 400, rng)
    for primary, hidden in masks:
        assert primary.any() and (hidden >= primary).all() and not hidden.all()
        assert any((primary == g).all() for g in groups)
    extra = np.mean([(h & ~p).sum() / (~p).sum() for p, h in masks])
    assert 0.45 < extra < 0.55  # distractors at p = 0.5 outside the primary group
    assert all(h.sum() == K - 1 for _, h in sample_masks(groups, 1.0, 20, rng))  # one region kept visible
    res = masking_incentive(tiny["out"], [0.0, 1.0], draws=6, log=lambda *_: None)
    assert set(res["per_task"]) == set(TASKS)
    coupled = res["per_task"]["supported_box"]
    assert coupled["coupled"] and coupled["1"]["n"] > 0
    # the less of its own hand stays visible, the more the other hand adds on the coupled task
    assert coupled["1"]["gain"] > coupled["0"]["gain"]
    assert coupled["1"]["r2_own"] < coupled["0"]["r2_own"]
    assert "| supported_box | yes |" in format_markdown(res)
