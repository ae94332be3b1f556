"""Synthetic corpus generator: real rosbag2 bags written, read back and checked.

The small corpus (config/corpus_small.yaml: 20 sessions, ~6 min) is written once per module
through the ``biview-touch corpus`` CLI and read back with ``rosbags.rosbag2.Reader``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.rosbag2 import Reader

from biview_touch_ros import cli
from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.data import labels
from biview_touch_ros.data.corpus import config as corpus_config
from biview_touch_ros.data.corpus.cdr import ImageCdr, PoseStampedCdr
from biview_touch_ros.data.corpus.generate import GENERATOR_VERSION, generate_corpus
from biview_touch_ros.data.corpus.physics import Contact, PatternSampler, couple, envelope
from biview_touch_ros.data.corpus.sensor import GloveSensor, crosstalk_weights, sample_clock
from biview_touch_ros.data.corpus.writer import SESSION_KEY, typestore

LAYOUT = HandLayout.default()
C, K = LAYOUT.num_taxels, LAYOUT.num_regions
SMALL = corpus_config.load_corpus_config("corpus_small.yaml")
RATE = SMALL.glove.rate_hz
TRACKER_RATE = SMALL.tracker.rate_hz
GLOVE_TOPICS = {f"/glove/{s}/{k}" for s in ("left", "right") for k in ("taxels", "force")}
POSE_TOPICS = {"/wrist/left/pose", "/wrist/right/pose"}
IMAGE, POSE = "sensor_msgs/msg/Image", "geometry_msgs/msg/PoseStamped"
SESSION_KEYS = {"session_id", "task", "task_family", "participant", "roles", "split", "generator_version", "seed",
                "rate_hz", "layout_fingerprint", "coupling"}
UNCOUPLED = {"asymmetric_motion", "independent_inserts"}


# ------------------------------------------------------------------------------------ helpers
def read_bag(path: Path) -> dict:
    """Everything of one bag: metadata, and per topic its type, log times and raw payloads."""
    doc = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    topics: dict[str, dict] = {}
    custom = doc.get("custom_data") or {}
    with Reader(path) as r:
        for conn in r.connections:
            topics[conn.topic] = {"type": conn.msgtype, "count": conn.msgcount, "log": [], "raw": []}
        for conn, ts, raw in r.messages():
            topics[conn.topic]["log"].append(ts)
            topics[conn.topic]["raw"].append(bytes(raw))
    for t in topics.values():
        raw = t["raw"]
        t["log"] = np.array(t["log"], dtype=np.int64)
        sec = np.array([np.frombuffer(m, "<i4", 1, 4)[0] for m in raw], dtype=np.int64)
        nsec = np.array([np.frombuffer(m, "<u4", 1, 8)[0] for m in raw], dtype=np.int64)
        t["stamp"] = sec * 1_000_000_000 + nsec
        if t["type"] == IMAGE:
            t["data"] = np.stack([np.frombuffer(m, "<f4", C, len(m) - 4 * C) for m in raw])
        else:
            t["data"] = np.stack([np.frombuffer(m, "<f8", 7, len(m) - 56) for m in raw])
    return {"meta": doc, "session": json.loads(custom[SESSION_KEY]), "topics": topics}


def on_grid(stamps: np.ndarray, values: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Linear interpolation of (N,) or (N, D) values onto ``grid`` stamps."""
    if values.ndim == 1:
        return np.interp(grid, stamps, values)
    return np.stack([np.interp(grid, stamps, values[:, k]) for k in range(values.shape[1])], axis=1)


def pooled_lag_corr(pairs: list[tuple[np.ndarray, np.ndarray]], lags: range) -> float:
    """Signed correlation with the largest magnitude over ``lags`` (frames) of x(t) vs y(t + lag)."""
    best = 0.0
    for lag in lags:
        xs, ys = [], []
        for x, y in pairs:
            a, b = (x[: len(x) - lag], y[lag:]) if lag >= 0 else (x[-lag:], y[: len(y) + lag])
            xs.append((a - x.mean()) / (x.std() + 1e-12))
            ys.append((b - y.mean()) / (y.std() + 1e-12))
        c = float(np.corrcoef(np.concatenate(xs), np.concatenate(ys))[0, 1])
        best = c if abs(c) > abs(best) else best
    return best


@pytest.fixture(scope="module")
def small_corpus(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The small corpus, written through the CLI (MCAP) and read back in full."""
    out = tmp_path_factory.mktemp("corpus_small")
    rc = cli.main(["corpus", "--config", "corpus_small.yaml", "--out", str(out), "--no-progress"])
    assert rc == 0
    manifest = json.loads((out / "corpus.json").read_text())
    bags = {s["session_id"]: read_bag(out / s["bag"]) for s in manifest["sessions"]}
    return {"out": out, "manifest": manifest, "bags": bags}


@pytest.fixture(scope="module")
def sqlite_corpus(tmp_path_factory: pytest.TempPathFactory) -> dict:
    out = tmp_path_factory.mktemp("corpus_sqlite")
    rc = cli.main(["corpus", "--config", "corpus_small.yaml", "--out", str(out), "--storage", "sqlite3",
                   "--tasks", "supported_box,dual_inserts", "--no-progress"])
    assert rc == 0
    manifest = json.loads((out / "corpus.json").read_text())
    return {"out": out, "manifest": manifest,
            "bags": {s["session_id"]: read_bag(out / s["bag"]) for s in manifest["sessions"]}}


# ------------------------------------------------------------------------------------ bags
@pytest.mark.parametrize("corpus", ["small_corpus", "sqlite_corpus"])
def test_bags_have_expected_topics_types_and_counts(corpus: str, request: pytest.FixtureRequest) -> None:
    c = request.getfixturevalue(corpus)
    storage = "mcap" if corpus == "small_corpus" else "sqlite3"
    assert c["manifest"]["storage"] == storage
    for s in c["manifest"]["sessions"]:
        bag = c["bags"][s["session_id"]]
        assert bag["meta"]["version"] == 9
        assert bag["meta"]["storage_identifier"] == storage
        files = list((c["out"] / s["bag"]).iterdir())
        assert sorted(f.suffix for f in files) == sorted([".yaml", ".mcap" if storage == "mcap" else ".db3"])
        topics = bag["topics"]
        assert set(topics) == GLOVE_TOPICS | POSE_TOPICS
        for name, t in topics.items():
            assert t["type"] == (IMAGE if name in GLOVE_TOPICS else POSE)
            assert t["count"] == len(t["raw"]) == s["message_counts"][name]
            rate = RATE if name in GLOVE_TOPICS else TRACKER_RATE
            expected = rate * s["duration_s"]
            # drops (independent + bursts) remove a few percent, never add frames
            assert 0.9 * expected <= len(t["raw"]) <= expected + 1, (name, len(t["raw"]), expected)
        for side in ("left", "right"):  # taxels and force of a glove come from the same samples
            np.testing.assert_array_equal(topics[f"/glove/{side}/taxels"]["stamp"],
                                          topics[f"/glove/{side}/force"]["stamp"])


def test_messages_deserialize_and_match_typestore_bytes(small_corpus: dict) -> None:
    ts = typestore()
    for bag in list(small_corpus["bags"].values())[:3]:
        for name, t in bag["topics"].items():
            for i in (0, len(t["raw"]) // 2, len(t["raw"]) - 1):
                raw = t["raw"][i]
                msg = ts.deserialize_cdr(raw, t["type"])
                assert bytes(ts.serialize_cdr(msg, t["type"])) == raw
                assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == t["stamp"][i]
                if t["type"] == IMAGE:
                    side = name.split("/")[2]
                    assert msg.header.frame_id == f"{side}_glove"
                    layout = (msg.height, msg.width, msg.step, msg.encoding, msg.is_bigendian)
                    assert layout == (1, C, 4 * C, "32FC1", 0)
                    np.testing.assert_array_equal(np.frombuffer(bytes(msg.data), "<f4"), t["data"][i])
                else:
                    assert msg.header.frame_id == "tracker"
                    q = msg.pose.orientation
                    assert abs(np.linalg.norm([q.x, q.y, q.z, q.w]) - 1.0) < 1e-9


def test_cdr_templates_match_typestore_for_odd_frame_ids() -> None:
    ts = typestore()
    stamps = np.array([0, 1_700_000_000_999_999_999], dtype=np.int64)
    for fid in ("a", "ab", "abc", "abcd", "left_glove"):
        frames = np.random.default_rng(0).random((2, 7), dtype=np.float32)
        for raw, st, fr in zip(ImageCdr(fid, 7).serialize(stamps, frames), stamps, frames, strict=True):
            msg = ts.deserialize_cdr(raw.tobytes(), IMAGE)
            assert (msg.header.frame_id, msg.width, msg.header.stamp.nanosec) == (fid, 7, int(st % 10**9))
            np.testing.assert_array_equal(np.frombuffer(bytes(msg.data), "<f4"), fr)
            assert bytes(ts.serialize_cdr(msg, IMAGE)) == raw.tobytes()
        poses = np.random.default_rng(1).random((2, 7))
        for raw, p in zip(PoseStampedCdr(fid).serialize(stamps, poses), poses, strict=True):
            msg = ts.deserialize_cdr(raw.tobytes(), POSE)
            got = [msg.pose.position.x, msg.pose.position.y, msg.pose.position.z, msg.pose.orientation.x,
                   msg.pose.orientation.y, msg.pose.orientation.z, msg.pose.orientation.w]
            np.testing.assert_array_equal(got, p)
            assert bytes(ts.serialize_cdr(msg, POSE)) == raw.tobytes()
    with pytest.raises(ValueError, match=r"frames must be \(2, 7\)"):
        ImageCdr("x", 7).serialize(stamps, np.zeros((2, 6), np.float32))


def test_stamps_increase_and_log_time_is_stamp_plus_transport_delay(small_corpus: dict) -> None:
    g, tr = SMALL.glove.transport_delay_s, SMALL.tracker.transport_delay_s
    for bag in small_corpus["bags"].values():
        all_logs = []
        for name, t in bag["topics"].items():
            assert np.all(np.diff(t["stamp"]) > 0), name
            delay = (t["log"] - t["stamp"]) / 1e9
            lo, hi = g if name in GLOVE_TOPICS else tr
            assert delay.min() >= lo - 1e-9 and delay.max() <= hi + 1e-9, name
            all_logs.append(t["log"])
        # one recording clock: every topic starts within a frame or two of the session start
        starts = [t["stamp"][0] for t in bag["topics"].values()]
        assert max(starts) - min(starts) < 0.05e9
        assert bag["session"]["start_ns"] == bag["topics"]["/glove/left/taxels"]["stamp"][0]


def test_readings_are_unitless_and_force_is_newtons(small_corpus: dict) -> None:
    max_force, max_reading = 0.0, 0.0
    for bag in small_corpus["bags"].values():
        for side in ("left", "right"):
            raw = bag["topics"][f"/glove/{side}/taxels"]["data"]
            force = bag["topics"][f"/glove/{side}/force"]["data"]
            assert np.isfinite(raw).all() and np.isfinite(force).all()
            assert raw.min() >= 0.0 and raw.max() <= 1.0
            assert force.min() >= 0.0
            max_force, max_reading = max(max_force, force.max()), max(max_reading, raw.max())
            # the reading follows the force: above the no-contact baseline, the hand's total reading
            # tracks its total force (nonlinear and noisy, so not exactly)
            tot_f = force.sum(1)
            idle, on = tot_f == 0, tot_f > 0
            assert idle.sum() > RATE / 2  # every session starts without contact
            excess = (raw - np.median(raw[idle], axis=0)).sum(1)
            if on.sum() > RATE:
                assert np.corrcoef(tot_f[on], excess[on])[0, 1] > 0.75
    assert max_force > 1.5  # newtons: a grasp loads single taxels beyond the reading's range
    assert max_reading <= 1.0


# ------------------------------------------------------------------------------------ metadata & splits
def test_session_metadata_and_manifest(small_corpus: dict) -> None:
    man = small_corpus["manifest"]
    assert man["layout"]["fingerprint"] == LAYOUT.fingerprint()
    assert man["generator_version"] == GENERATOR_VERSION
    assert man["config"]["corpus"]["seed"] == SMALL.corpus.seed
    assert len(man["tasks"]) >= 9
    for s in man["sessions"]:
        meta = small_corpus["bags"][s["session_id"]]["session"]
        assert SESSION_KEYS <= set(meta)
        assert meta == s
        assert meta["layout_fingerprint"] == LAYOUT.fingerprint()
        assert meta["rate_hz"] == RATE and meta["seed"] == SMALL.corpus.seed
        assert meta["roles"]["active"] in ("left", "right")
        assert {meta["roles"]["active"], meta["roles"]["support"]} == {"left", "right"}
        assert meta["split"] in ("train", "val", "test", "heldout_task")
        assert meta["task_family"] == man["tasks"][meta["task"]]["family"]
        assert s["bag"].startswith(s["session_id"]) and f"{meta['roles']['active']}-active" in s["bag"]
        for key in ("L<-R", "R<-L"):
            assert np.asarray(meta["coupling"][key]).shape == (K, K)


def test_both_roles_per_task_and_split_discipline(small_corpus: dict) -> None:
    man = small_corpus["manifest"]
    sessions = man["sessions"]
    heldout = man["config"]["splits"]["heldout_task"]
    assert man["tasks"][heldout]["heldout"]
    for task in man["tasks"]:
        assert {s["roles"]["active"] for s in sessions if s["task"] == task} == {"left", "right"}, task
    held_parts = {p for p, v in man["participants"].items() if v["held_out"]}
    assert len(held_parts) == SMALL.splits.test_participants
    by_split: dict[str, list[dict]] = {k: [s for s in sessions if s["split"] == k] for k in man["splits"]}
    assert all(by_split[k] for k in ("train", "val", "test", "heldout_task"))
    assert {s["task"] for s in by_split["heldout_task"]} == {heldout}
    assert all(s["task"] != heldout for k in ("train", "val", "test") for s in by_split[k])
    assert {s["participant"] for s in by_split["test"]} <= held_parts
    assert not {s["participant"] for k in ("train", "val") for s in by_split[k]} & held_parts
    ids = [i for k in man["splits"] for i in man["splits"][k]]
    assert sorted(ids) == sorted(s["session_id"] for s in sessions)  # each session in exactly one split


def test_coupling_ground_truth(small_corpus: dict) -> None:
    man = small_corpus["manifest"]
    for name, task in man["tasks"].items():
        mats = {d: np.asarray(m) for d, m in task["coupling"].items()}
        assert set(mats) == {"support<-active", "active<-support"}
        assert all(m.shape == (K, K) for m in mats.values())
        if task["family"] in UNCOUPLED:
            assert not task["coupled"] and all(not m.any() for m in mats.values()), name
        else:
            assert task["coupled"] and mats["support<-active"].any(), name
            lo, hi = task["coupling_lag_s"]["support<-active"]
            assert 0.05 <= lo <= hi <= 0.3, name  # causal lags of 50-300 ms
    for s in man["sessions"]:
        task = man["tasks"][s["task"]]
        sup_key = "R<-L" if s["roles"]["active"] == "left" else "L<-R"
        act_key = "L<-R" if sup_key == "R<-L" else "R<-L"
        np.testing.assert_allclose(s["coupling"][sup_key], task["coupling"]["support<-active"])
        np.testing.assert_allclose(s["coupling"][act_key], task["coupling"]["active<-support"])


# ------------------------------------------------------------------------------------ content
def test_force_phases_and_wrist_classes_cover_all_classes(small_corpus: dict) -> None:
    phases = np.zeros(len(labels.PHASE_CLASSES), int)
    wrist = np.zeros(len(labels.WRIST_CLASSES), int)
    T, stride = 60, 10
    for bag in small_corpus["bags"].values():
        tp = bag["topics"]
        for side in ("left", "right"):
            f = tp[f"/glove/{side}/force"]["data"]
            for e in range(T, len(f) + 1, stride):
                phases[labels.window_phase(f[e - T:e])] += 1
        sl, sr = tp["/wrist/left/pose"], tp["/wrist/right/pose"]
        grid = np.arange(max(sl["stamp"][0], sr["stamp"][0]), min(sl["stamp"][-1], sr["stamp"][-1]), int(1e9 / RATE))
        pl, pr = on_grid(sl["stamp"], sl["data"], grid), on_grid(sr["stamp"], sr["data"], grid)
        for e in range(T, len(grid) + 1, stride):
            wrist[labels.wrist_motion(pl[e - T:e], pr[e - T:e], RATE)] += 1
    assert (phases > 0).all(), dict(zip(labels.PHASE_CLASSES, phases.tolist(), strict=True))
    assert (wrist > 0).all(), dict(zip(labels.WRIST_CLASSES, wrist.tolist(), strict=True))
    # no class is a token presence: each is at least 3 % of the windows
    assert (phases / phases.sum() > 0.03).all() and (wrist / wrist.sum() > 0.03).all()


def test_cross_hand_coupling_shows_in_force(small_corpus: dict) -> None:
    """Support-hand force follows the active hand's at a positive lag only where the truth couples them."""
    man = small_corpus["manifest"]
    series: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for s in man["sessions"]:
        tp = small_corpus["bags"][s["session_id"]]["topics"]
        a, b = tp[f"/glove/{s['roles']['active']}/force"], tp[f"/glove/{s['roles']['support']}/force"]
        grid = np.arange(max(a["stamp"][0], b["stamp"][0]), min(a["stamp"][-1], b["stamp"][-1]), int(1e9 / RATE))
        fa = np.diff(on_grid(a["stamp"], a["data"].sum(1), grid))
        fs = np.diff(on_grid(b["stamp"], b["data"].sum(1), grid))
        series.setdefault(s["task"], []).append((fa, fs))
    causal = range(1, int(0.3 * RATE) + 1)  # 1 frame .. 300 ms
    uncoupled = [p for t, v in series.items() if man["tasks"][t]["family"] in UNCOUPLED for p in v]
    r_unc = pooled_lag_corr(uncoupled, causal)
    assert abs(r_unc) < 0.3, r_unc
    for task, pairs in series.items():
        info = man["tasks"][task]
        if info["family"] in UNCOUPLED:
            continue
        m_sa = np.asarray(info["coupling"]["support<-active"])
        r = pooled_lag_corr(pairs, causal)
        assert abs(r) > abs(r_unc) + 0.1, (task, r, r_unc)
        if (m_sa >= 0).all():  # reaction forces only
            assert r > 0.5, (task, r)
        elif (m_sa <= 0).all():  # load sharing only: the support unloads as the active hand loads
            assert r < 0, (task, r)
        if (m_sa >= 0).all() and not np.asarray(info["coupling"]["active<-support"]).any():
            # one-way coupling: the support follows the active hand, not the other way round
            anti = pooled_lag_corr(pairs, range(-causal.stop + 1, 0))
            assert r > anti + 0.1, (task, r, anti)


# ------------------------------------------------------------------------------------ determinism, atomicity
def _payloads(out: Path) -> dict[str, list[tuple[int, bytes]]]:
    man = json.loads((out / "corpus.json").read_text())
    got = {}
    for s in man["sessions"]:
        with Reader(out / s["bag"]) as r:
            for conn, ts, raw in r.messages():
                got.setdefault(f"{s['session_id']}{conn.topic}", []).append((ts, bytes(raw)))
    return got


def test_same_seed_same_bytes_different_seed_different(tmp_path: Path, small_corpus: dict) -> None:
    kw = {"tasks": ["bar_lift"], "progress": False}
    generate_corpus("corpus_small.yaml", tmp_path / "a", **kw)
    generate_corpus("corpus_small.yaml", tmp_path / "b", **kw)
    generate_corpus("corpus_small.yaml", tmp_path / "c", overrides={"seed": 8}, **kw)
    a, b, c = (_payloads(tmp_path / x) for x in "abc")
    assert a.keys() == b.keys() and sum(len(v) for v in a.values()) > 1000
    assert a == b
    # a task subset writes exactly the full corpus's sessions of those tasks
    for s in small_corpus["manifest"]["sessions"]:
        if s["task"] == "bar_lift":
            for topic, t in small_corpus["bags"][s["session_id"]]["topics"].items():
                assert [p for _, p in a[s["session_id"] + topic]] == t["raw"]
    assert a.keys() == c.keys()
    for k in a:
        assert [p for _, p in a[k]] != [p for _, p in c[k]], k


#: _content_digest of the a4f0c83 generator's corpus_small (bar_lift, dual_inserts), per CPU it was measured on
PRE_REFACTOR_DIGESTS = {
    "AVX-512 (the machines of the sessions before 2026-12-23)": "5f4bd006a2f02aa7",
    "AVX2 only (AMD EPYC, Zen 3; a4f0c83 re-run there on 2026-12-23)": "57dd4ea0ebe93398",
}


def _content_digest(out: Path) -> str:
    """Short sha256 of what a corpus holds: each session's metadata, every message (topic, log time, bytes) in
    bag order, and corpus_stats.json (not the storage files, whose framing belongs to rosbags)."""
    man = json.loads((out / "corpus.json").read_text())
    h = hashlib.sha256()
    for s in man["sessions"]:
        h.update(json.dumps(s, sort_keys=True).encode())
        with Reader(out / s["bag"]) as r:
            for conn, ts, raw in r.messages():
                h.update(conn.topic.encode())
                h.update(ts.to_bytes(8, "little"))
                h.update(bytes(raw))
    h.update((out / "corpus_stats.json").read_bytes())
    return h.hexdigest()[:16]


def test_generated_content_matches_the_pre_refactor_generator(tmp_path: Path) -> None:
    # Regression pin, measured with the generator of commit a4f0c83 (before the corpus config became
    # CorpusSettings and the task openings one function): the same config must write the same corpus.
    # The bytes depend on the CPU class (a4f0c83 itself writes other last bits on an AVX2-only CPU than on
    # the AVX-512 ones; most likely numpy's CPU-dispatched kernels), so the pin is its digest per class.
    generate_corpus("corpus_small.yaml", tmp_path, tasks=["bar_lift", "dual_inserts"], progress=False)
    assert _content_digest(tmp_path) in PRE_REFACTOR_DIGESTS.values()


def test_interrupted_write_leaves_no_bag_and_resume_keeps_complete_bags(tmp_path: Path,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    from rosbags.rosbag2 import Writer

    original = Writer.write
    calls = {"n": 0}

    def failing_write(self: Writer, connection, timestamp, data) -> None:  # noqa: ANN001
        calls["n"] += 1
        if calls["n"] > 2000:
            raise KeyboardInterrupt
        original(self, connection, timestamp, data)

    out = tmp_path / "c"
    monkeypatch.setattr(Writer, "write", failing_write)
    with pytest.raises(KeyboardInterrupt):
        generate_corpus("corpus_small.yaml", out, tasks=["dual_inserts"], progress=False)
    monkeypatch.setattr(Writer, "write", original)
    assert [p.name for p in out.iterdir()] == []  # neither a half bag nor its staging directory
    res = generate_corpus("corpus_small.yaml", out, tasks=["dual_inserts"], progress=False)
    assert res.written == 2
    with pytest.raises(FileExistsError, match="--resume"):
        generate_corpus("corpus_small.yaml", out, tasks=["dual_inserts"], progress=False)
    again = generate_corpus("corpus_small.yaml", out, tasks=["dual_inserts"], resume=True, progress=False)
    assert (again.written, again.skipped) == (0, 2)
    assert again.manifest["sessions"] == res.manifest["sessions"]
    changed = corpus_config.load_raw("corpus_small.yaml")
    changed["sensor"]["noise_std"] = 0.01  # same plan and bag names, different content
    with pytest.raises(FileExistsError, match="different config"):
        generate_corpus(changed, out, tasks=["dual_inserts"], resume=True, progress=False)


# ------------------------------------------------------------------------------------ bad input
def _small_raw() -> dict:
    return corpus_config.load_raw("corpus_small.yaml")


def _named(tasks: list[dict], name: str) -> dict:
    return next(t for t in tasks if t["name"] == name)


@pytest.mark.parametrize("mutate, match", [
    (lambda d: d.update(bogus=1), r"unknown key\(s\) \['bogus'\]"),
    (lambda d: d["glove"].update(drop_rte=0.1), r"glove: unknown key\(s\) \['drop_rte'\]"),
    (lambda d: d["glove"].update(drop_rate=2.0), r"glove\.drop_rate: value 2\.0 out of bounds"),
    (lambda d: d["corpus"].update(session_duration_s=[30, 10]), r"corpus\.session_duration_s: range .* backwards"),
    (lambda d: d["corpus"].update(storage="zip"), r"corpus\.storage: expected one of"),
    (lambda d: d["glove"].pop("qos"), r"glove\.qos: missing required key"),
    (lambda d: d["glove"].update(stamp_jitter_max_s=0.02), r"stamp_jitter_max_s.*half the sample period"),
    (lambda d: d["splits"].update(test_participants=6), r"leaves no training participant"),
    (lambda d: d["motion"].update(reach_direction=[0, 0, 0]), r"motion\.reach_direction: .* the zero vector"),
])
def test_bad_config_section_values_name_the_key(mutate, match: str) -> None:  # noqa: ANN001
    doc = _small_raw()
    mutate(doc)
    with pytest.raises(ConfigError, match=match):
        corpus_config.CorpusSettings.from_dict(doc)


@pytest.mark.parametrize("mutate, match", [
    (lambda t: t[0]["params"]["grasp"].update(pinky=0.2),
     r"tasks\[0\] \(block_handover\)\.params\.grasp: unknown region 'pinky'"),
    (lambda t: t[0]["params"].pop("peak_n"), r"tasks\[0\] \(block_handover\)\.params\.peak_n: missing required key"),
    (lambda t: t[0]["params"].update(speed=1), r"params: unknown key\(s\) \['speed'\]"),
    (lambda t: t[0].update(family="juggling"), r"tasks\[0\]\.family: expected one of"),
    (lambda t: _named(t, "asymmetric_motion")["coupling"]["support<-active"].append(
        {"target": ["thumb"], "source": ["thumb"], "gain": 0.5}), r"family 'asymmetric_motion' runs the hands"),
    (lambda t: _named(t, "supported_box")["coupling"]["support<-active"][0].update(source=["wrist"]),
     r"\(supported_box\)\.coupling\.support<-active\[0\]\.source: unknown region 'wrist'"),
    (lambda t: t.append(dict(t[0])), r"duplicate task name"),
    (lambda t: _named(t, "wrench_fastening")["params"].update(stroke_shape=[0.5, 0.2, 0.2]),
     r"\(wrench_fastening\)\.params\.stroke_shape: fractions .* must sum to 1"),
    (lambda t: _named(t, "bar_lift")["params"].update(transfers=[1, 2]), r"\(bar_lift\)\.params: unknown key"),
])
def test_bad_task_entries_name_the_task_and_key(tmp_path: Path, mutate, match: str) -> None:  # noqa: ANN001
    doc = _small_raw()
    mutate(doc["tasks"])
    with pytest.raises(ConfigError, match=match):
        generate_corpus(doc, tmp_path, progress=False)
    assert not list(tmp_path.iterdir())


def test_extends_merges_and_rejects_cycles(tmp_path: Path) -> None:
    train = corpus_config.load_corpus_config("corpus_train.yaml")
    assert SMALL.tasks == train.tasks and SMALL.sensor == train.sensor
    assert SMALL.corpus.name != train.corpus.name
    assert SMALL.corpus.storage == train.corpus.storage  # merged key by key, not replaced
    (tmp_path / "a.yaml").write_text("extends: b.yaml\n")
    (tmp_path / "b.yaml").write_text("extends: a.yaml\n")
    with pytest.raises(ConfigError, match="'extends' cycle"):
        corpus_config.load_raw(tmp_path / "a.yaml")
    (tmp_path / "c.yaml").write_text("extends: corpus_small.yaml\ncorpus: [1, 2]\n")
    with pytest.raises(ConfigError, match="corpus: expected a mapping"):
        corpus_config.load_corpus_config(tmp_path / "c.yaml")


def test_plan_scales_with_hours_and_participants() -> None:
    from biview_touch_ros.data.corpus.plan import plan_corpus
    from biview_touch_ros.data.corpus.tasks import parse_tasks

    cfg = corpus_config.load_corpus_config("corpus_small.yaml", {"hours": 0.2, "participants": 8})
    tasks = parse_tasks(cfg.tasks, LAYOUT)
    plans, parts = plan_corpus(cfg, tasks)
    mean = sum(cfg.corpus.session_duration_s) / 2
    assert len(plans) == int(np.ceil(0.2 * 3600 / mean)) and len(parts) == 8
    assert {p.participant.pid for p in plans} == {p.pid for p in parts}
    for t in tasks:
        for side in ("left", "right"):
            assert sum(p.task.name == t.name and p.active == side for p in plans) >= 2
    starts = [p.start_ns for p in plans]
    assert all(b - a > p.duration_s * 1e9 for a, b, p in zip(starts, starts[1:], plans, strict=False))
    few, _ = plan_corpus(corpus_config.load_corpus_config("corpus_small.yaml", {"hours": 0.001}), tasks)
    assert len(few) == 2 * len(tasks)  # never fewer than one session per task and role


def test_cli_reports_bad_input_with_exit_code_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("extends: corpus_small.yaml\nsensor: {noise_std: -1}\n")
    assert cli.main(["corpus", "--config", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "sensor.noise_std: value -1" in capsys.readouterr().err
    assert cli.main(["corpus", "--out", str(tmp_path / "o"), "--tasks", "nope", "--no-progress"]) == 2
    assert "--tasks: unknown task(s) ['nope']" in capsys.readouterr().err
    assert cli.main(["corpus", "--out", str(tmp_path / "o"), "--participants", "1", "--no-progress"]) == 2
    assert "corpus.participants: value 1 out of bounds" in capsys.readouterr().err
    assert cli.main(["corpus", "--config", str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "o")]) == 2
    assert "not found" in capsys.readouterr().err


# ------------------------------------------------------------------------------------ model parts
def _contact(t0: float, peak: float, shares: np.ndarray, rng: np.random.Generator) -> Contact:
    pattern, reg = PatternSampler(LAYOUT, (0.006, 0.01), 0.05, 0.002).sample(shares, rng)
    return Contact(t0=t0, touch_s=0.1, touch_fraction=0.1, load_s=0.5, hold_s=1.0, unload_s=0.5, release_s=0.1,
                   peak_n=peak, pattern=pattern, shares=reg)


def test_envelope_walks_through_every_contact_phase() -> None:
    rng = np.random.default_rng(0)
    c = _contact(1.0, 5.0, np.eye(K)[1], rng)
    t = np.arange(0, 4, 1 / RATE)
    e = envelope(c, t)
    assert e[t < 1.0].max() == 0 and e[t > c.end].max() == 0
    assert np.allclose(e[(t > c.hold_start) & (t < c.hold_end)], 1.0)
    assert np.all(np.diff(e[(t >= 1.0) & (t <= c.hold_start)]) >= 0)
    assert np.all(np.diff(e[(t >= c.hold_end) & (t <= c.end)]) <= 0)
    f = c.peak_n * e
    got = {labels.window_phase(f[i - 60:i]) for i in range(60, len(f) + 1)}
    assert got == set(range(len(labels.PHASE_CLASSES)))


def test_pattern_is_region_selective_and_sums_to_one() -> None:
    shares = np.zeros(K)
    shares[[0, 8]] = [0.75, 0.25]
    pattern, reg = PatternSampler(LAYOUT, (0.006, 0.012), 0.05, 0.002).sample(shares, np.random.default_rng(3))
    assert pattern.sum() == pytest.approx(1.0) and (pattern >= 0).all()
    np.testing.assert_allclose(reg, shares, atol=1e-12)
    assert pattern[~np.isin(LAYOUT.region_of_taxel, [0, 8])].max() == 0


def test_couple_follows_the_ground_truth_equation() -> None:
    rng = np.random.default_rng(1)
    T = 50
    own_R = np.zeros((T, K))
    own_R[:, 6] = np.linspace(0.0, 4.0, T)  # region 6 in contact, ramping; everything else free
    pattern = np.zeros(C)
    idx = LAYOUT.taxels_of_region(6)
    pattern[idx] = rng.random(len(idx))
    pattern /= pattern.sum()
    own_F = own_R[:, 6:7] * pattern[None, :]
    src = rng.random((T, K)) * 5
    M = np.zeros((K, K))
    M[6, [0, 1]] = 0.4
    M[3, 0] = 0.9  # region 3 is not in contact: no reaction force may appear there
    F, Rg = couple(own_F, own_R, src, M, gate_n=0.3, region_of_taxel=LAYOUT.region_of_taxel)
    gate = np.clip(own_R[:, 6] / 0.3, 0, 1)
    np.testing.assert_allclose(Rg[:, 6], np.maximum(own_R[:, 6] + gate * 0.4 * (src[:, 0] + src[:, 1]), 0))
    assert not Rg[:, 3].any() and not F[:, LAYOUT.taxels_of_region(3)].any()
    np.testing.assert_allclose(F.sum(1), Rg.sum(1))
    np.testing.assert_allclose(F[10:, idx] / F[10:, idx].sum(1, keepdims=True), np.tile(pattern[idx], (T - 10, 1)))
    Fn, Rn = couple(own_F, own_R, src, -M * 10, gate_n=0.3, region_of_taxel=LAYOUT.region_of_taxel)
    assert Fn.min() >= 0 and Rn.min() >= 0  # load sharing never makes force negative


def test_sensor_response_crosstalk_dead_and_saturated_taxels() -> None:
    cfg = dataclasses.replace(SMALL.sensor, noise_std=0.0, offset=(0.0, 0.0), drift_per_min=0.0, common_drift=0.0,
                              dead_fraction=(0.02, 0.02), saturated_fraction=(0.01, 0.01), adc_bits=0, f0_spread=0.0)
    W = crosstalk_weights(LAYOUT, cfg.crosstalk_radius_m, cfg.crosstalk_sigma_m)
    d = np.linalg.norm(LAYOUT.coordinates[:, None] - LAYOUT.coordinates[None], axis=2)
    assert np.all(W[d > cfg.crosstalk_radius_m + 1e-9] == 0) and np.all(np.diag(W) == 0)
    np.testing.assert_allclose(W.sum(1)[W.sum(1) > 0], 1.0)
    sensor = GloveSensor.sample(cfg, LAYOUT, gain=1.0, rng=np.random.default_rng(0), weights=W)
    assert sensor.dead.sum() == round(0.02 * C) and sensor.saturated.sum() == round(0.01 * C)
    live = np.flatnonzero(~sensor.dead & ~sensor.saturated)
    k = live[np.argmax(W[live][:, live].sum(1) > 0)]
    levels = np.array([0.0, 0.1, 0.3, 1.0, 3.0, 30.0])
    force = np.zeros((len(levels), C))
    force[:, k] = levels
    r = sensor.read(force, np.zeros(len(levels)), np.random.default_rng(0))
    assert np.all(np.diff(r[:, k]) > 0) and r[0, k] == 0 and r[-1, k] > 0.999  # monotone, saturating
    assert np.all(np.diff(np.diff(r[1:4, k]) / np.diff(levels[1:4])) < 0)  # concave: nonlinear
    neighbours = np.flatnonzero(W[:, k] > 0)
    assert (r[-1, neighbours[~sensor.dead[neighbours] & ~sensor.saturated[neighbours]]] > 0).all()
    far = np.setdiff1d(live, np.append(neighbours, k))
    assert not r[:, far].any()
    assert not r[:, sensor.dead].any() and (r[:, sensor.saturated] == 1).all()


def test_device_clock_drops_and_jitter() -> None:
    rng = np.random.default_rng(5)
    t = sample_clock(600.0, 60.0, 0.002, 0.0003, 0.0015, 0.01, 0.02, (3, 15), rng)
    n = int((600.0 - 0.002) * 60)
    assert np.all(np.diff(t) > 0)
    assert 0.95 * n < len(t) < 0.995 * n  # 1 % random drops + bursts
    nominal = 0.002 + np.round((t - 0.002) * 60) / 60
    assert np.abs(t - nominal).max() <= 0.0015 + 1e-12
    assert np.diff(t).max() > 3 / 60  # a burst gap
