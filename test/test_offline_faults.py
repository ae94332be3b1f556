"""Faults offline (``replay`` and ``windows``): skip-and-count bad frames, broken bags among good ones,
``--strict``, ``--salvage`` of a truncated MCAP, stale staging after ``kill -9``, the one rate rule.

Bags are real rosbag2 bags written with the helpers of test_bagio.py.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from rosbags.rosbag2 import StoragePlugin, Writer
from test_bagio import (
    IMAGE,
    SENSOR_QOS,
    TOPICS,
    TS,
    Session,
    image_msg,
    make_session,
    session_json,
    session_messages,
    write_bag,
    write_session_bag,
)

from biview_touch_ros import cli
from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.data.bagio import CorruptBagError, TaxelWidthError, read_glove_streams
from biview_touch_ros.data.cache_format import WindowsError
from biview_touch_ros.data.cache_reader import WindowCache
from biview_touch_ros.data.cache_writer import _owner_alive, build_cache, remove_stale_staging, staging_dir
from biview_touch_ros.data.windows_config import load_windows_config
from biview_touch_ros.model import BiViewTouch, ModelConfig
from biview_touch_ros.model.heads import ReadoutHeads
from biview_touch_ros.serving.checkpoint import save_checkpoint
from biview_touch_ros.serving.inference import Predictor
from biview_touch_ros.stream.settings import StreamSettings
from biview_touch_ros.train.replay import ReplayError, replay_bag

C, T = 290, 60
N = 240
LEFT, RIGHT, LEFT_FORCE = TOPICS["left"], TOPICS["right"], TOPICS["left_force"]
REPO = Path(__file__).resolve().parents[1]

#: one bad frame of each kind the bag reader drops: (topic, index, reason)
BAD = [(LEFT, 20, "wrong_width"), (LEFT, 40, "wrong_encoding"), (LEFT, 60, "wrong_shape"), (LEFT, 80, "truncated"),
       (RIGHT, 100, "non_finite"), (RIGHT, 120, "undecodable"), (RIGHT, 140, "bad_stamp"),
       (LEFT_FORCE, 33, "non_finite")]
DUPLICATE = 160  # the right frame of this index carries the previous one's stamp: the pipeline drops it
EXPECTED_DROPS = {LEFT: {"wrong_width": 1, "wrong_encoding": 1, "wrong_shape": 1, "truncated": 1},
                  RIGHT: {"non_finite": 1, "undecodable": 1, "bad_stamp": 1}, LEFT_FORCE: {"non_finite": 1}}
DROP_LINE = ("dropped 8 frames: /glove/left/taxels wrong_width 1, wrong_encoding 1, wrong_shape 1, truncated 1; "
             "/glove/right/taxels non_finite 1, undecodable 1, bad_stamp 1; /glove/left/force non_finite 1")


# ----------------------------------------------------------------------------- bags


def write_raw_bag(path: Path, items: list[tuple[str, str, int, object]], custom: dict[str, str] | None = None) -> Path:
    """Like test_bagio.write_bag, but an item's message may be raw CDR ``bytes`` (a corrupt payload)."""
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        for k, v in (custom or {}).items():
            w.set_custom_data(k, v)
        conns = {}
        for topic, msgtype, _, _ in items:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=TS, offered_qos_profiles=[SENSOR_QOS])
        for topic, msgtype, log_ns, msg in sorted(items, key=lambda m: m[2]):
            raw = msg if isinstance(msg, bytes) else TS.serialize_cdr(msg, msgtype)
            w.write(conns[topic], log_ns, raw)
    return path


def _stamp(msg) -> int:
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def bad_frames_bag(path: Path, s: Session, session_id: str = "bad") -> Path:
    """A session bag with one bad frame of each kind (:data:`BAD`) and one duplicate stamp (:data:`DUPLICATE`)."""
    msgs = session_messages(s, pose=True)
    index = {(m[0], _stamp(m[3])): k for k, m in enumerate(msgs)}

    def at(topic: str, i: int) -> int:
        return index[(topic, int(s.stamps[i]))]

    def replace(topic: str, i: int, msg: object) -> None:
        k = at(topic, i)
        msgs[k] = (msgs[k][0], msgs[k][1], msgs[k][2], msg)

    st = {i: int(s.stamps[i]) for i in range(N)}
    replace(LEFT, 20, image_msg(st[20], s.left[20][:289], frame_id="left"))
    replace(LEFT, 40, image_msg(st[40], s.left[40], encoding="mono8", frame_id="left"))
    replace(LEFT, 60, image_msg(st[60], s.left[60], height=2, frame_id="left"))
    replace(LEFT, 80, bytes(TS.serialize_cdr(image_msg(st[80], s.left[80], frame_id="left"), IMAGE))[:-9])
    nan = s.right[100].copy()
    nan[7] = np.nan
    replace(RIGHT, 100, image_msg(st[100], nan, frame_id="right"))
    raw = bytearray(TS.serialize_cdr(image_msg(st[120], s.right[120], frame_id="right"), IMAGE))
    raw[0:2] = b"\x00\x07"  # not a CDR encapsulation
    replace(RIGHT, 120, bytes(raw))
    bad_ns = image_msg(st[140], s.right[140], frame_id="right")
    bad_ns.header.stamp.nanosec = 1_500_000_000
    replace(RIGHT, 140, bad_ns)
    fnan = s.left_force[33].copy()
    fnan[0] = np.inf
    replace(LEFT_FORCE, 33, image_msg(st[33], fnan, frame_id="left_force"))
    replace(RIGHT, DUPLICATE, image_msg(st[DUPLICATE - 1], s.right[DUPLICATE], frame_id="right"))
    return write_raw_bag(path, msgs, custom=session_json(session_id))


@pytest.fixture(scope="module")
def sess() -> Session:
    return make_session(N, seed=11, pose_rate_hz=60.0)


@pytest.fixture(scope="module")
def bad_bag(tmp_path_factory: pytest.TempPathFactory, sess: Session) -> Path:
    return bad_frames_bag(tmp_path_factory.mktemp("bad") / "bag", sess)


@pytest.fixture(scope="module")
def cfg():
    return load_windows_config(stride=10)


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    layout = HandLayout.default()
    torch.manual_seed(3)
    mcfg = ModelConfig.load("tiny")
    model = BiViewTouch(mcfg, layout)
    model.set_input_stats(torch.full((C,), 0.3), torch.full((C,), 0.2))
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny_faults.pt", model, layout,
                           ReadoutHeads(mcfg, mcfg.num_patches, layout.num_regions))


# ----------------------------------------------------------------------------- one bad frame of each kind


def test_reader_drops_each_bad_frame_counts_exact_keeps_the_rest(bad_bag: Path, sess: Session) -> None:
    g = read_glove_streams(bad_bag, num_taxels=C)
    assert g.drops.as_dict() == EXPECTED_DROPS and g.drops.line() == DROP_LINE
    for topic, stream, values in ((LEFT, g.left, sess.left), (RIGHT, g.right, sess.right),
                                  (LEFT_FORCE, g.left_force, sess.left_force)):
        bad = sorted(i for t, i, _ in BAD if t == topic)
        np.testing.assert_array_equal(stream.dropped_index, bad)
        keep = np.setdiff1d(np.arange(N), bad)
        assert stream.read == N and len(stream) == N - len(bad)
        want_stamps = sess.stamps[keep].copy()
        if topic == RIGHT:
            want_stamps[np.searchsorted(keep, DUPLICATE)] = sess.stamps[DUPLICATE - 1]
        np.testing.assert_array_equal(stream.stamps_ns, want_stamps)
        np.testing.assert_array_equal(stream.values, values[keep])
    ex = g.drop_examples()
    assert "taxel width mismatch at message #20: got 1x289 (289 taxels), expected 1x290" in ex[LEFT]["wrong_width"]
    assert "message #40 has image encoding 'mono8', expected '32FC1'" in ex[LEFT]["wrong_encoding"]
    assert "frame shape mismatch at message #60: got 2x145 (height x width)" in ex[LEFT]["wrong_shape"]
    assert "cannot decode message #80 of the topic" in ex[LEFT]["truncated"] and "truncated" in ex[LEFT]["truncated"]
    assert "message #100" in ex[RIGHT]["non_finite"] and "first at index 7" in ex[RIGHT]["non_finite"]
    assert "unsupported CDR encapsulation 0007" in ex[RIGHT]["undecodable"]
    assert "nanosec is 1500000000" in ex[RIGHT]["bad_stamp"]
    assert all(str(bad_bag) in text for per in ex.values() for text in per.values())
    assert g.stats()["right"]["dropped"] == EXPECTED_DROPS[RIGHT]


def test_strict_aborts_on_the_first_bad_frame(bad_bag: Path) -> None:
    with pytest.raises(TaxelWidthError) as ei:
        read_glove_streams(bad_bag, num_taxels=C, strict=True)
    err = ei.value
    assert err.reason == "wrong_width" and err.topic == LEFT and err.message_index == 20
    assert f"bag {bad_bag}, topic {LEFT}" in str(err) and "--strict" in str(err)


def test_windows_drops_counts_and_uses_every_other_frame(bad_bag: Path, sess: Session, cfg, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    rc = cli.main(["windows", str(bad_bag), "--out", str(tmp_path / "c"), "--stride", "10"])
    out = capsys.readouterr().out
    assert rc == 0
    assert f"frame drops: {DROP_LINE}" in out.splitlines()
    assert "pipeline drops: dropped 1 frame: right duplicate 1" in out.splitlines()
    meta = json.loads((tmp_path / "c" / "meta.json").read_text())
    assert meta["frame_drops"] == EXPECTED_DROPS and meta["frame_drops_line"] == DROP_LINE
    assert meta["pipeline_drops"] == {"right": {"duplicate": 1}} and meta["failed_bags"] == []
    rec = meta["sessions"][0]
    assert rec["frame_drops"] == EXPECTED_DROPS and rec["pipeline_drops"] == {"right": {"duplicate": 1}}
    # every frame whose partner is usable is paired: N minus the 7 bad taxel frames and the duplicate
    assert rec["paired_frames"] == N - 8
    assert rec["sync"]["dropped"]["left"]["unmatched"] == 4 and rec["sync"]["dropped"]["right"]["unmatched"] == 4
    assert set(rec["pair_dt"]) == {"n", "mean_ms", "median_ms", "p95_abs_ms", "max_abs_ms"}
    assert rec["pair_dt"]["n"] == N - 8 and rec["rate"]["warning"] is None
    # the windows hold exactly the session's good frames
    c = WindowCache(tmp_path / "c")
    lost = {i for t, i, _ in BAD if t in (LEFT, RIGHT)} | {DUPLICATE}
    good = np.array([i for i in range(N) if i not in lost])
    for k in range(len(c)):
        idx = good[int(c.frame_end[k]) - T + 1:int(c.frame_end[k]) + 1]
        np.testing.assert_array_equal(c.left[k], sess.left[idx])
        np.testing.assert_array_equal(c.right[k], sess.right[idx])
    # --strict: the same bag aborts the run, nothing is written
    rc = cli.main(["windows", str(bad_bag), "--out", str(tmp_path / "s"), "--strict"])
    err = capsys.readouterr().err
    assert rc == 1 and "taxel width mismatch at message #20" in err and "Traceback" not in err
    assert not (tmp_path / "s").exists() and not list(tmp_path.glob(".s.*"))


def test_replay_drops_counts_and_strict(bad_bag: Path, tiny_ckpt: Path, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    res = replay_bag(bad_bag, tmp_path / "r", Predictor.from_checkpoint(tiny_ckpt), StreamSettings.from_node_config())
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["frame_drops"] == EXPECTED_DROPS and summary["frame_drops_line"] == DROP_LINE
    assert summary["pipeline_drops"] == {"right": {"duplicate": 1}} and summary["failed_bags"] == []
    assert summary["pairs"] == N - 8 and summary["pair_dt"]["n"] == N - 8
    assert summary["rate"]["warning"] is None and summary["rate"]["model_hz"] == 60.0
    assert 59.0 < summary["rate"]["measured_hz"] < 61.0
    assert res.windows == 1 + (N - 8 - T) // 5 and res.metrics is not None
    rc = cli.main(["replay", str(bad_bag), "--out", str(tmp_path / "r2"), "--model", str(tiny_ckpt)])
    out = capsys.readouterr().out
    assert rc == 0 and f"frame drops: {DROP_LINE}" in out.splitlines()
    rc = cli.main(["replay", str(bad_bag), "--out", str(tmp_path / "r3"), "--model", str(tiny_ckpt), "--strict"])
    err = capsys.readouterr().err
    assert rc == 2 and "taxel width mismatch at message #20" in err and not (tmp_path / "r3").exists()


def test_replay_takes_the_force_and_pose_topic_options(tmp_path: Path, tiny_ckpt: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    s = make_session(150, seed=12, pose_rate_hz=60.0)
    foreign = {**TOPICS, "left_force": "/hand_l/force", "right_force": "/hand_r/force",
               "left_pose": "/tracker/l", "right_pose": "/tracker/r"}
    bag = write_bag(tmp_path / "foreign", session_messages(s, topics=foreign))
    rc = cli.main(["replay", str(bag), "--out", str(tmp_path / "a"), "--model", str(tiny_ckpt)])
    assert rc == 0 and "no labels, no metrics" in capsys.readouterr().out
    opts = [f"--{r.replace('_', '-')}-topic={foreign[r]}" for r in ("left_force", "right_force", "left_pose",
                                                                     "right_pose")]
    rc = cli.main(["replay", str(bag), "--out", str(tmp_path / "b"), "--model", str(tiny_ckpt), *opts])
    assert rc == 0 and "metrics ->" in capsys.readouterr().out
    summary = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert summary["labels"] is True and summary["topics"]["left_pose"] == "/tracker/l"
    assert json.loads((tmp_path / "b" / "metrics.json").read_text())["both"]["wrist.n"] > 0


# ----------------------------------------------------------------------------- broken bags among good ones


def _npy_bytes(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.glob("*.npy"))}


def test_multi_bag_run_keeps_the_good_bags(tmp_path: Path, cfg, capsys: pytest.CaptureFixture[str]) -> None:
    a = write_session_bag(tmp_path / "a", make_session(120, seed=1), custom=session_json("sa"))
    # fails only after its windows were written (rate check): they must be rolled back
    fast = write_session_bag(tmp_path / "fast", make_session(200, seed=2, rate_hz=100.0), custom=session_json("sf"))
    b = write_session_bag(tmp_path / "b", make_session(130, seed=3), custom=session_json("sb"))
    other = write_bag(tmp_path / "other", session_messages(make_session(80, seed=4), force=False, pose=False,
                                                           topics={**TOPICS, "left": "/x/l", "right": "/x/r"}))
    rc = cli.main(["windows", str(a), str(fast), str(b), str(other), str(tmp_path / "missing"),
                   "--out", str(tmp_path / "c")])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    meta = json.loads((tmp_path / "c" / "meta.json").read_text())
    assert [s["session_id"] for s in meta["sessions"]] == ["sa", "sb"] and meta["bags_given"] == 5
    failed = {Path(f["bag"]).name: f["reason"] for f in meta["failed_bags"]}
    assert list(failed) == ["missing", "fast", "other"]
    assert "bag path not found" in failed["missing"]
    assert "paired input rate 100.0 Hz differs from the model's 60.0 Hz" in failed["fast"]
    assert "--accept-rate" in failed["fast"]
    assert "none of the glove topics" in failed["other"] and "/x/l" in failed["other"]
    lines = cap.out.splitlines()
    assert any(ln.startswith("failed bags: 3 of 5 skipped: ") for ln in lines)
    assert any("fast: FAILED, skipped (WindowsError)" in ln for ln in lines)
    assert "3 bag(s) failed and were skipped" in cap.err and "exit 0" in cap.err
    # the cache is exactly the one of the good bags alone (the failed bag's windows were rolled back)
    build_cache([a, b], tmp_path / "ref", cfg)
    assert _npy_bytes(tmp_path / "c") == _npy_bytes(tmp_path / "ref")
    assert meta["sessions"][1]["window_start"] == meta["sessions"][0]["window_stop"]
    assert meta["tables"]["participant"] == ["p00"]
    # --strict: the first failing bag aborts
    rc = cli.main(["windows", str(a), str(fast), str(b), "--out", str(tmp_path / "s"), "--strict"])
    err = capsys.readouterr().err
    assert rc == 1 and "paired input rate 100.0 Hz" in err and not (tmp_path / "s").exists()


def test_no_usable_bag_is_an_error_listing_each(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    other = write_bag(tmp_path / "other", session_messages(make_session(80, seed=4), force=False, pose=False,
                                                           topics={**TOPICS, "left": "/x/l", "right": "/x/r"}))
    rc = cli.main(["windows", str(other), str(tmp_path / "missing"), "--out", str(tmp_path / "c")])
    err = capsys.readouterr().err
    assert rc == 1 and "none of the 2 bags could be used, nothing written" in err
    assert "[1]" in err and "bag path not found" in err and "none of the glove topics" in err
    assert not (tmp_path / "c").exists() and not list(tmp_path.glob(".c.*"))
    short = write_session_bag(tmp_path / "short", make_session(30, seed=5))
    rc = cli.main(["windows", str(short), "--out", str(tmp_path / "d")])
    assert rc == 1 and "no bag produced windows" in capsys.readouterr().err


# ----------------------------------------------------------------------------- salvage


def test_truncated_mcap_is_salvaged_on_request(tmp_path: Path, cfg, tiny_ckpt: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    s = make_session(1200, seed=6, pose_rate_hz=60.0)
    bag = write_session_bag(tmp_path / "bag", s, custom=session_json("trunc"))
    (f,) = bag.glob("*.mcap")
    size = f.stat().st_size
    with f.open("r+b") as fh:
        fh.truncate(int(size * 0.7))
    with pytest.raises(CorruptBagError, match=r"truncated or corrupt.*Pass --salvage"):
        read_glove_streams(bag, num_taxels=C)
    rc = cli.main(["windows", str(bag), "--out", str(tmp_path / "no")])
    assert rc == 1 and "--salvage" in capsys.readouterr().err and not (tmp_path / "no").exists()

    g = read_glove_streams(bag, num_taxels=C, salvage=True)
    (rep,) = g.info.salvaged
    assert rep.file == f and rep.size_bytes == int(size * 0.7) and 0 < rep.intact_bytes <= rep.size_bytes
    assert rep.lost_bytes == rep.size_bytes - rep.intact_bytes and "truncated" in rep.error
    assert rep.expected_messages is not None and 0 < rep.messages < rep.expected_messages
    k = len(g.left)
    assert 0 < k < 1200 and g.info.session["session_id"] == "trunc"
    np.testing.assert_array_equal(g.left.stamps_ns, s.stamps[:k])  # the intact prefix, exactly
    np.testing.assert_array_equal(g.left.values, s.left[:k])
    assert rep.last_log_ns == g.info.end_ns and g.drops.total() == 0

    rc = cli.main(["windows", str(bag), "--out", str(tmp_path / "c"), "--salvage"])
    out = capsys.readouterr().out
    assert rc == 0 and any(ln.startswith(f"salvaged {f}: ") and "bytes lost" in ln for ln in out.splitlines())
    meta = json.loads((tmp_path / "c" / "meta.json").read_text())
    (sv,) = meta["salvaged"]
    assert sv["lost_bytes"] == rep.lost_bytes and sv["messages_recovered"] == rep.messages
    assert sv["last_good_log_ns"] == rep.last_log_ns and sv["bag"] == str(bag.resolve())
    assert meta["sessions"][0]["paired_frames"] == min(len(g.left), len(g.right))

    res = replay_bag(f, tmp_path / "r", Predictor.from_checkpoint(tiny_ckpt), StreamSettings.from_node_config(),
                     salvage=True)
    assert res.summary["salvaged"][0]["lost_bytes"] == rep.lost_bytes and res.windows > 0


def test_damaged_chunk_behind_an_intact_summary_is_salvaged_and_reported(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    s = make_session(1200, seed=9)
    bag = write_session_bag(tmp_path / "bag", s, pose=False)
    (f,) = bag.glob("*.mcap")
    with f.open("rb") as fh:
        chunk = list(make_reader(fh).get_summary().chunk_indexes)[2]
    b = bytearray(f.read_bytes())
    at = chunk.chunk_start_offset + 1 + 8 + 8 + 8 + 8 + 4  # the chunk's compression string
    first = at + 4 + int.from_bytes(b[at:at + 4], "little") + 8  # its first inner record
    b[first + 1:first + 9] = (10**12).to_bytes(8, "little")  # a record length past the chunk's end
    f.write_bytes(bytes(b))
    with pytest.raises(CorruptBagError, match=r"cannot read the bag at message #\d+.*pass --salvage"):
        read_glove_streams(bag, num_taxels=C)
    g = read_glove_streams(bag, num_taxels=C, salvage=True)  # the summary opened, the read broke: re-read
    (rep,) = g.info.salvaged
    assert "damaged records skipped" in rep.error and rep.messages < rep.expected_messages == 4 * 1200
    assert 0 < len(g.left) < 1200 and set(g.left.stamps_ns.tolist()) <= set(s.stamps.tolist())


# ----------------------------------------------------------------------------- staging after kill -9


def test_kill_9_during_windows_leaves_nothing_the_next_run_does_not_clean(tmp_path: Path, cfg) -> None:
    src = write_session_bag(tmp_path / "bags" / "b0", make_session(600, seed=7), force=False, pose=False)
    for i in range(1, 12):
        shutil.copytree(src, tmp_path / "bags" / f"b{i}")
    out = tmp_path / "cache"
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen([sys.executable, "-m", "biview_touch_ros.cli", "windows", str(tmp_path / "bags"),
                             "--out", str(out), "--quiet"], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    stage = staging_dir(out, proc.pid)
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            left = stage / "left.npy"
            if left.is_file() and left.stat().st_size > 256:  # windows of a bag written: mid-run
                break
            time.sleep(0.005)
        assert proc.poll() is None, "windows finished before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        stat = Path(f"/proc/{proc.pid}/stat")
        while time.monotonic() < deadline and stat.read_text().rsplit(")", 1)[-1].split()[0] != "Z":
            time.sleep(0.005)
        assert stage.is_dir() and not out.exists()  # what a kill -9 strands
        owner = json.loads((stage / "OWNER").read_text())
        assert owner["pid"] == proc.pid
        # not reaped yet (a zombie, as under a parent that never waits): already gone for the cleanup
        assert _owner_alive(proc.pid, owner) is False
    finally:
        proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    # a live run's staging folder (here: that of a sleeping process) must survive the cleanup
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        live = staging_dir(out, sleeper.pid)
        live.mkdir()
        other = staging_dir(tmp_path / "another", proc.pid)  # another --out: not ours to clean
        other.mkdir()
        logs: list[str] = []
        meta = build_cache([tmp_path / "bags" / "b0"], out, cfg, log=logs.append)
        assert not stage.exists() and live.is_dir() and other.is_dir()
        (removed,) = meta["stale_staging_removed"]
        assert removed["path"] == str(stage) and removed["pid"] == proc.pid and removed["bytes"] > 256
        assert any(f"removed stale staging folder {stage}" in ln and "no longer runs" in ln for ln in logs)
        assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".cache.")) == [live.name]
    finally:
        sleeper.kill()
        sleeper.wait()
    assert remove_stale_staging(out) == [{"path": str(live), "pid": sleeper.pid, "bytes": 0}]
    assert WindowCache(out).meta["num_windows"] == 1 + (600 - T) // 10


# ----------------------------------------------------------------------------- one rate rule, one option


def test_rate_mismatch_is_an_error_in_both_unless_accept_rate(tmp_path: Path, tiny_ckpt: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    bag = write_session_bag(tmp_path / "bag100", make_session(300, seed=8, rate_hz=100.0), custom=session_json("h"))
    both = "paired input rate 100.0 Hz differs from the model's 60.0 Hz by 67 % (tolerance 5 %)"
    rc = cli.main(["windows", str(bag), "--out", str(tmp_path / "w")])
    err = capsys.readouterr().err
    assert rc == 1 and both in err and "--accept-rate" in err and not (tmp_path / "w").exists()
    rc = cli.main(["replay", str(bag), "--out", str(tmp_path / "r"), "--model", str(tiny_ckpt)])
    err = capsys.readouterr().err
    assert rc == 2 and both in err and "--accept-rate" in err and not (tmp_path / "r").exists()

    rc = cli.main(["windows", str(bag), "--out", str(tmp_path / "w"), "--accept-rate"])
    out = capsys.readouterr().out
    assert rc == 0 and f"rate accepted (--accept-rate) for {bag.resolve()}: {both}" in out.splitlines()
    meta = json.loads((tmp_path / "w" / "meta.json").read_text())
    assert meta["rate_warnings"] == [{"bag": str(bag.resolve()), "warning": both}]
    assert meta["sessions"][0]["rate"]["accepted"] is True and meta["options"]["accept_rate"] is True
    rc = cli.main(["replay", str(bag), "--out", str(tmp_path / "r"), "--model", str(tiny_ckpt), "--accept-rate"])
    out = capsys.readouterr().out
    assert rc == 0 and f"rate accepted (--accept-rate): {both}" in out.splitlines()
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["rate"]["warning"] == both and summary["rate"]["accepted"] is True
    assert 99.0 < summary["rate"]["measured_hz"] < 101.0 and summary["rate"]["tolerance"] == 0.05
    with pytest.raises(ReplayError, match="differs from the model's 60.0 Hz"):
        replay_bag(bag, tmp_path / "r2", Predictor.from_checkpoint(tiny_ckpt), StreamSettings.from_node_config())
    with pytest.raises(WindowsError, match="differs from the model's 60.0 Hz"):
        build_cache([bag], tmp_path / "w2", load_windows_config())
