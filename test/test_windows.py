"""Window cache: real bags -> cache -> memmapped reopen; window counts, labels, determinism, budgets, CLI."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from test_bagio import (
    STRING,
    Session,
    make_session,
    session_json,
    session_messages,
    string_msg,
    write_bag,
    write_session_bag,
)

from biview_touch_ros import cli
from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.data import labels as L
from biview_touch_ros.data.budgets import BudgetError, budget_size, session_budget
from biview_touch_ros.data.cache_format import WindowsError
from biview_touch_ros.data.cache_reader import WindowCache
from biview_touch_ros.data.cache_writer import NpyStreamWriter, build_cache, measured_rate_hz
from biview_touch_ros.data.label_alignment import match_stamps, resample_poses
from biview_touch_ros.data.windows_config import load_windows_config

T = 60


def expected_windows(n: int, stride: int, t: int = T) -> int:
    return 0 if n < t else 1 + (n - t) // stride


@pytest.fixture(scope="module")
def cfg():
    return load_windows_config(stride=10)


@pytest.fixture(scope="module")
def sess() -> Session:
    # poses at the frame rate on the frame stamps, so the resampled poses are the samples themselves
    return make_session(200, seed=4, pose_rate_hz=60.0)


@pytest.fixture(scope="module")
def one_cache(tmp_path_factory: pytest.TempPathFactory, sess: Session, cfg) -> tuple[Path, Path, dict]:
    root = tmp_path_factory.mktemp("wc")
    bag = write_session_bag(root / "bag", sess, custom=session_json("s1", task="lift", participant="p3"))
    meta = build_cache([bag], root / "cache", cfg)
    return bag, root / "cache", meta


def test_cache_reopens_memmapped_read_only(one_cache, sess: Session) -> None:
    _, cache_dir, meta = one_cache
    c = WindowCache(cache_dir)
    n = expected_windows(200, 10)
    assert len(c) == n == meta["num_windows"] and c.window == T
    assert isinstance(c.left, np.memmap) and c.left.shape == (n, T, 290) and c.left.dtype == np.float32
    assert not c.left.flags.writeable and not c.labels["phase_left"].flags.writeable
    assert c.labels["transition_right"].shape == (n, 4) and c.labels["force_left"].dtype == np.float32
    assert c.sessions[0]["session_id"] == "s1" and c.sessions[0]["task"] == "lift"
    assert c.meta["tables"]["participant"] == ["p3"] and c.meta["layout"]["fingerprint"]
    np.testing.assert_array_equal(c.session_of, np.zeros(n))
    np.testing.assert_array_equal(c.frame_end, T - 1 + 10 * np.arange(n))
    np.testing.assert_array_equal(c.end_stamp_ns, sess.stamps[c.frame_end])
    for k in (0, n // 2, n - 1):
        e = int(c.frame_end[k])
        np.testing.assert_array_equal(c.left[k], sess.left[e - T + 1 : e + 1])
        np.testing.assert_array_equal(c.right[k], sess.right[e - T + 1 : e + 1])
    assert c.meta["sources"][0]["files"][0]["size"] > 0 and c.meta["sessions"][0]["sync"]["pairs"] == 200


def test_labels_equal_direct_computation(one_cache, sess: Session) -> None:
    c = WindowCache(one_cache[1])
    ends = np.asarray(c.frame_end)
    horizons = L.horizon_frames(L.default_config().horizons_ms, 60.0)
    for hand, force in (("left", sess.left_force), ("right", sess.right_force)):
        for k, e in enumerate(ends):
            fw = force[e - T + 1 : e + 1]
            assert c.labels[f"phase_{hand}"][k] == L.window_phase(fw)
            assert c.labels[f"contact_{hand}"][k] == int(L.window_contact(fw))
            assert c.labels[f"force_{hand}"][k] == np.float32(L.force_target(fw))
        np.testing.assert_array_equal(c.labels[f"transition_{hand}"], L.future_transitions(force, ends, horizons))
    # poses were written at the frame stamps shifted by one frame: pose sample e + 1 is frame e
    for k, e in enumerate(ends):
        lp, rp = sess.left_pose[e - T + 2 : e + 2], sess.right_pose[e - T + 2 : e + 2]
        assert c.labels["wrist"][k] == L.wrist_motion(lp, rp, 60.0)
    # the synthetic session has both contact and no-contact windows, and some unknown long horizons
    assert set(np.unique(c.labels["contact_left"])) == {0, 1}
    assert (np.asarray(c.labels["transition_left"])[:, -1] == -1).any()
    stats = c.meta["label_stats"]
    assert sum(stats["left"]["phase_counts"].values()) == len(c)
    assert stats["left"]["contact_rate"] == pytest.approx(float(np.mean(c.labels["contact_left"])))


@pytest.mark.parametrize("stride", [1, 7, 60])
def test_window_count_for_stride(tmp_path: Path, cfg, stride: int) -> None:
    s = make_session(130, seed=2)
    bag = write_session_bag(tmp_path / "bag", s, force=False, pose=False)
    meta = build_cache([bag], tmp_path / "c", dataclasses.replace(cfg, stride=stride))
    assert meta["num_windows"] == expected_windows(130, stride)


def test_gap_restarts_windows_and_unpaired_frames(tmp_path: Path, cfg) -> None:
    s = make_session(200, seed=3)
    s.stamps[120:] += 2 * 10**9  # a 2 s hole (> window_gap_ms): windows restart after it
    keep = np.ones(200, bool)
    keep[[30, 31]] = False  # two left frames lost: their right partners stay unpaired
    lost = set(s.stamps[~keep].tolist())
    msgs = [m for m in session_messages(s, force=False, pose=False)
            if not (m[0] == "/glove/left/taxels" and m[3].header.stamp.sec * 10**9 + m[3].header.stamp.nanosec in lost)]
    bag = write_bag(tmp_path / "bag", msgs)
    meta = build_cache([bag], tmp_path / "c", cfg)
    assert meta["sessions"][0]["paired_frames"] == 198
    assert meta["sessions"][0]["sync"]["dropped"]["right"]["unmatched"] == 2
    assert meta["unpaired_frames"] == {"right": {"unmatched": 2}}  # counted in the build's report (was: not)
    # 118 contiguous pairs before the hole (frames lost at 30/31 do not break the 60 Hz run) + 80 after
    assert meta["num_windows"] == expected_windows(118, 10) + expected_windows(80, 10)
    c = WindowCache(tmp_path / "c")
    assert np.all(np.diff(c.end_stamp_ns) > 0)


def test_missing_force_and_pose_labels_are_minus_one(tmp_path: Path, cfg) -> None:
    s = make_session(100, seed=5)
    bag = write_session_bag(tmp_path / "bag", s, force=False, pose=False)
    meta = build_cache([bag], tmp_path / "c", cfg)
    c = WindowCache(tmp_path / "c")
    assert len(c) == expected_windows(100, 10)
    for name, arr in c.labels.items():
        assert np.all(np.asarray(arr) == -1), name
    notes = " ".join(meta["sessions"][0]["label_notes"])
    assert "no left force messages" in notes and "no right wrist poses" in notes
    assert meta["sessions"][0]["session_metadata"] is False and meta["sessions"][0]["split"] == "unassigned"
    assert meta["label_stats"]["left"]["phase_missing"] == len(c)


def test_deterministic_and_chunk_independent(tmp_path: Path, cfg) -> None:
    s = make_session(150, seed=6)
    bag = write_session_bag(tmp_path / "bag", s, custom=session_json("d"))
    build_cache([bag], tmp_path / "a", cfg)
    build_cache([bag], tmp_path / "b", dataclasses.replace(cfg, write_chunk_windows=1))
    files = sorted(p.name for p in (tmp_path / "a").glob("*.npy"))
    assert len(files) == 17
    for f in files:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    ma = json.loads((tmp_path / "a" / "meta.json").read_text())
    mb = json.loads((tmp_path / "b" / "meta.json").read_text())
    ma["config"].pop("write_chunk_windows"), mb["config"].pop("write_chunk_windows")
    assert ma == mb


def test_sessions_splits_and_budgets(tmp_path: Path, cfg) -> None:
    bags = []
    for i in range(8):
        split = "test" if i == 7 else "train"
        bags.append(write_session_bag(tmp_path / f"b{i}", make_session(70 + 10 * i, seed=i), force=False,
                                      pose=False, custom=session_json(f"s{i}", task=["lift", "pour"][i % 2],
                                                                      participant=f"p{i % 3}", split=split)))
    build_cache([tmp_path], tmp_path.parent / f"{tmp_path.name}_cache", cfg)  # a folder of bags
    c = WindowCache(tmp_path.parent / f"{tmp_path.name}_cache")
    counts = [expected_windows(70 + 10 * i, 10) for i in range(8)]
    assert len(c) == sum(counts) and [s["windows"] for s in c.sessions] == counts
    np.testing.assert_array_equal(c.split_indices("test"), np.arange(sum(counts[:7]), sum(counts)))
    assert c.split_indices("nope").size == 0
    np.testing.assert_array_equal(np.bincount(c.session_of), counts)
    b5, b25, b50 = (set(c.budget_sessions(f)) for f in (0.05, 0.25, 0.5))
    assert len(b5) == 1 and len(b25) == 2 and len(b50) == 4 and b5 <= b25 <= b50
    assert "s7" not in b50  # test split never budgeted
    idx = c.budget_indices(0.25)
    assert set(np.asarray(c.session_of)[idx]) == {int(s[1:]) for s in b25}
    np.testing.assert_array_equal(c.budget_indices(0.25), c.budget_indices(0.25))


def test_budget_nesting_determinism_sizes() -> None:
    sessions = [{"session_id": f"s{i:03d}", "task": f"t{i % 5}", "split": "val" if i % 10 == 0 else "train"}
                for i in range(200)]
    fr = (0.05, 0.10, 0.25)
    a = session_budget(sessions, fr, seed=3)
    b = session_budget(list(reversed(sessions)), fr, seed=3)  # input order does not matter
    assert a == b
    assert a[0.05] <= a[0.10] <= a[0.25]
    n_train = 180
    assert [len(a[f]) for f in fr] == [budget_size(f, n_train) for f in fr] == [9, 18, 45]
    assert all(int(s[1:]) % 10 != 0 for s in a[0.25])  # train only
    assert session_budget(sessions, fr, seed=4) != a  # the seed matters
    tasks, counts = np.unique([sessions[int(s[1:])]["task"] for s in a[0.25]], return_counts=True)
    # stratified by task: t0 has 20 train sessions, t1..t4 40 each -> 5 and 10 of the 45
    assert dict(zip(tasks.tolist(), counts.tolist(), strict=True)) == {"t0": 5, "t1": 10, "t2": 10, "t3": 10, "t4": 10}
    assert session_budget(sessions, [0.10], seed=3)[0.10] == a[0.10]  # independent of the other fractions
    tiny = session_budget(sessions[:3], fr, seed=0)
    assert all(len(v) == 1 for v in tiny.values())  # at least one session each
    with pytest.raises(BudgetError, match=r"outside \(0, 1\]"):
        session_budget(sessions, [0.0], seed=0)
    with pytest.raises(BudgetError, match="no session is in the 'train' split"):
        session_budget([{"session_id": "x", "task": "t", "split": "test"}], fr, seed=0)


def test_resample_poses_interpolates_and_flags_gaps() -> None:
    st = np.array([0, 10, 20, 1000], np.int64)
    ang = np.array([0.0, 0.2, 0.4, 0.6])
    poses = np.zeros((4, 7))
    poses[:, 0] = [0.0, 1.0, 2.0, 3.0]
    poses[:, 5], poses[:, 6] = np.sin(ang / 2), np.cos(ang / 2)
    poses[2, 3:] *= -1  # same rotation, other hemisphere: must not flip the interpolation
    out, ok = resample_poses(st, poses, np.array([5, 10, 15, -1, 500, 1000, 1001]), max_gap_ns=50)
    np.testing.assert_array_equal(ok, [True, True, True, False, False, True, False])
    np.testing.assert_allclose(out[0, :3], [0.5, 0, 0])
    assert L.quat_angle(np.array([0, 0, 0, 1.0]), out[0, 3:]) == pytest.approx(0.1, abs=1e-12)
    assert L.quat_angle(np.array([0, 0, 0, 1.0]), out[2, 3:]) == pytest.approx(0.3, abs=1e-12)
    np.testing.assert_allclose(out[1], poses[1])
    assert np.all(out[~ok] == 0)


def test_measured_rate_ignores_jitter_drops_and_gaps() -> None:
    rng = np.random.default_rng(0)
    t = (np.arange(3000) * 1e9 / 60 + rng.normal(0, 1e6, 3000)).astype(np.int64)
    keep = rng.random(3000) > 0.05  # 5 % dropped frames
    t = t[keep]
    t[1500:] += 4 * 10**9  # one long gap
    assert measured_rate_hz(t) == pytest.approx(60.0, rel=0.01)
    assert measured_rate_hz(t[:1]) is None


def test_match_stamps() -> None:
    idx, ok = match_stamps(np.array([0, 100, 200]), np.array([1, 99, 150, 260, -5]), tol_ns=5)
    np.testing.assert_array_equal(ok, [True, True, False, False, True])
    np.testing.assert_array_equal(idx[ok], [0, 1, 0])


def test_npy_stream_writer_roundtrip(tmp_path: Path) -> None:
    w = NpyStreamWriter(tmp_path / "a.npy", np.int16, (3,))
    w.append(np.arange(6).reshape(2, 3))
    w.append(np.arange(3).reshape(1, 3))
    w.close()
    a = np.lib.format.open_memmap(tmp_path / "a.npy", mode="r")
    np.testing.assert_array_equal(a, [[0, 1, 2], [3, 4, 5], [0, 1, 2]])
    e = NpyStreamWriter(tmp_path / "e.npy", np.float32, (2, 4))
    e.close()
    assert np.load(tmp_path / "e.npy").shape == (0, 2, 4)
    with pytest.raises(ValueError, match=r"rows of shape \(4,\) appended, expected \(3,\)"):
        NpyStreamWriter(tmp_path / "b.npy", np.int16, (3,)).append(np.zeros((1, 4)))


def test_errors_duplicate_session_existing_output_rate(tmp_path: Path, cfg) -> None:
    s = make_session(70, seed=1)
    a = write_session_bag(tmp_path / "a", s, force=False, pose=False, custom=session_json("same"))
    b = write_session_bag(tmp_path / "b", s, force=False, pose=False, custom=session_json("same"))
    with pytest.raises(WindowsError, match=r"session id 'same' of bag .*b was already used by bag .*a"):
        build_cache([a, b], tmp_path / "c", cfg, strict=True)
    assert not (tmp_path / "c").exists() and not list(tmp_path.glob(".c.partial-*"))  # nothing half-written
    meta = build_cache([a, b], tmp_path / "c", cfg)  # default: b is listed as failed, a is kept
    assert [r["session_id"] for r in meta["sessions"]] == ["same"] and meta["sources"][0]["bag"] == str(a.resolve())
    (fail,) = meta["failed_bags"]
    assert fail["bag"] == str(b) and "session id 'same' of bag" in fail["reason"] and "already used" in fail["reason"]
    assert meta["num_windows"] == expected_windows(70, 10)
    with pytest.raises(WindowsError, match="exists"):
        build_cache([a], tmp_path / "c", cfg)
    build_cache([a], tmp_path / "c", cfg, overwrite=True)
    assert not list(tmp_path.glob(".c.*"))  # neither staging nor the replaced cache is left
    with pytest.raises(WindowsError, match="not a window cache"):
        build_cache([a], tmp_path / "a", cfg, overwrite=True)
    with pytest.raises(WindowsError, match=r"paired input rate 60.0 Hz differs from the model's 100.0 Hz.*"
                                           r"--accept-rate"):
        build_cache([a], tmp_path / "d", dataclasses.replace(cfg, rate_hz=100.0))
    with pytest.raises(WindowsError, match="no metadata.json|not a window cache"):
        WindowCache(tmp_path / "a")


def test_cli_reports_the_frames_no_pair_used(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    s = make_session(90, seed=6)
    msgs = [m for m in session_messages(s, force=False, pose=False)
            if not (m[0] == "/glove/left/taxels" and m[3].header.stamp.nanosec == s.stamps[40] % 10**9)]
    rc = cli.main(["windows", str(write_bag(tmp_path / "bag", msgs)), "--out", str(tmp_path / "c"), "--quiet"])
    out = capsys.readouterr().out
    assert rc == 0 and "unpaired frames: 1 frame(s) no pair used: right unmatched 1" in out.splitlines()


def test_config_validation(tmp_path: Path) -> None:
    p = tmp_path / "w.yaml"
    p.write_text((Path(__file__).resolve().parents[1] / "config" / "windows.yaml").read_text() + "\nbogus: 1\n")
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['bogus'\]"):
        load_windows_config(p)
    with pytest.raises(ConfigError, match=r"stride: value 0 out of bounds, expected a value in \[1, 100000\]"):
        load_windows_config(stride=0)
    assert load_windows_config(window=30).window == 30 and load_windows_config().window == T


def test_cli_windows_ok_and_clean_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = write_session_bag(tmp_path / "bag", make_session(90, seed=8), custom=session_json("cli"))
    rc = cli.main(["windows", str(bag), "--out", str(tmp_path / "c"), "--stride", "5", "--quiet"])
    out = capsys.readouterr().out
    assert rc == 0 and "label statistics over 7 windows" in out and "transition prevalence" in out
    assert len(WindowCache(tmp_path / "c")) == expected_windows(90, 5)
    other = write_bag(tmp_path / "other", [("/chatter", STRING, 5, string_msg("x"))])
    rc = cli.main(["windows", str(other), "--out", str(tmp_path / "d")])
    err = capsys.readouterr().err
    assert rc == 1 and "Traceback" not in err
    assert "none of the glove topics" in err and "/chatter [std_msgs/msg/String] (1 msgs)" in err
    rc = cli.main(["windows", str(tmp_path / "missing"), "--out", str(tmp_path / "e")])
    assert rc == 1 and "bag path not found" in capsys.readouterr().err


def test_windows_match_the_live_stream_pipeline(tmp_path: Path, cfg) -> None:
    """The cache holds exactly the windows the node / replay pipeline forms from the same frames."""
    from biview_touch_ros.data.bagio import read_glove_streams
    from biview_touch_ros.stream.pipeline import StreamPipeline

    s = make_session(260, seed=9)
    s.stamps[150:] += 3 * 10**9  # a stale gap: both must restart their windows
    s.stamps[::2] += 1_500_000  # stamp jitter (the rate estimate must not be fooled by it)
    bag = write_session_bag(tmp_path / "bag", s, force=False, pose=False)
    build_cache([bag], tmp_path / "c", cfg)
    c = WindowCache(tmp_path / "c")
    g = read_glove_streams(bag)
    pipe = StreamPipeline(290, cfg.window, cfg.stride, slop_ns=cfg.stream.slop_ns,
                          regression_tolerance_ns=cfg.stream.regression_tolerance_ns,
                          stale_gap_ns=cfg.stream.stale_gap_ns)
    frames = sorted([(int(t), 0, i) for i, t in enumerate(g.left.stamps_ns)]
                    + [(int(t), 1, i) for i, t in enumerate(g.right.stamps_ns)])
    jobs = []
    for stamp, side, i in frames:
        stream = g.left if side == 0 else g.right
        jobs += pipe.add(("left", "right")[side], stamp, stream.values[i])
    jobs += pipe.flush()
    assert len(jobs) == len(c) == expected_windows(150, 10) + expected_windows(110, 10)
    for k, job in enumerate(jobs):
        assert job.stamp_ns == c.end_stamp_ns[k] and job.pair_index[-1] == c.frame_end[k]
        np.testing.assert_array_equal(job.left, c.left[k])
        np.testing.assert_array_equal(job.right, c.right[k])


def test_clock_restart_inside_a_bag_keeps_every_pair_and_restarts_the_windows(tmp_path: Path, cfg) -> None:
    """Offline each clock epoch is paired to its end (StreamPipeline ``epochs`` order); no window straddles it."""
    s = make_session(260, seed=10)
    logs = [m[2] for m in session_messages(s, pose=False)]  # recording order: the session's own
    s.stamps[140:] -= 100 * 16_666_667  # then the recorder's clock jumps back 1.67 s (> regression tolerance)
    msgs = [(t, k, log, m) for (t, k, _, m), log in zip(session_messages(s, pose=False), logs, strict=True)]
    bag = write_bag(tmp_path / "bag", msgs)
    meta = build_cache([bag], tmp_path / "c", cfg)
    rec = meta["sessions"][0]
    assert rec["paired_frames"] == 260 and rec["sync"]["resets"] == 1 and rec["window_resets"] == 1
    c = WindowCache(tmp_path / "c")
    assert len(c) == expected_windows(140, 10) + expected_windows(120, 10)
    first = expected_windows(140, 10)
    np.testing.assert_array_equal(c.frame_end[:first], T - 1 + 10 * np.arange(first))
    np.testing.assert_array_equal(c.frame_end[first:], 140 + T - 1 + 10 * np.arange(len(c) - first))
    for k in (first - 1, first):
        e = int(c.frame_end[k])
        np.testing.assert_array_equal(c.left[k], s.left[e - T + 1:e + 1])
        np.testing.assert_array_equal(c.right[k], s.right[e - T + 1:e + 1])
    assert np.all(c.labels["force_left"][first:] >= 0)  # force labels found across the restart too
