"""Fault-audit cases of the ``data`` area: the window cache swap under SIGKILL, and bag faults the reader must
name or count. Real bags (rosbags Writer, the helpers of test/test_bagio.py), real forked processes killed
with SIGKILL after a chosen file-system operation of :data:`biview_touch_ros.data.cache_swap.FS`.
"""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "test"))  # the bag-writing helpers of the tests

from test_bagio import (  # noqa: E402
    IMAGE,
    MULTI,
    SENSOR_QOS,
    STRING,
    TOPICS,
    TS,
    make_session,
    multi_msg,
    session_json,
    session_messages,
    string_msg,
    write_session_bag,
)

from biview_touch_ros.data import bagio  # noqa: E402
from biview_touch_ros.data.cache_format import WindowsError, cache_problem  # noqa: E402
from biview_touch_ros.data.cache_reader import WindowCache  # noqa: E402
from biview_touch_ros.data.cache_swap import FS  # noqa: E402
from biview_touch_ros.data.cache_writer import NpyStreamWriter, build_cache  # noqa: E402
from biview_touch_ros.data.windows_config import load_windows_config  # noqa: E402
from fault_audit.outcome import Case, Outcome  # noqa: E402

C, N, T = 290, 90, 60
OLD_STRIDE, NEW_STRIDE = 10, 5
LEFT = TOPICS["left"]
NO_EXTRA = {"left_force_topic": None, "right_force_topic": None, "left_pose_topic": None, "right_pose_topic": None}
#: file-system operations of an --overwrite publish / a first build's (see data/cache_swap.py)
OVERWRITE_OPS = ("start", "unlink OWNER", "write meta.json.tmp", "rename meta.json.tmp", "rename out aside",
                 "rename staging to out", "unlink old meta.json", "rmtree old")
FIRST_OPS = OVERWRITE_OPS[:4] + ("rename staging to out",)


def _bag(root: Path) -> Path:
    return write_session_bag(root / "bag", make_session(N, seed=5), force=False, pose=False,
                             custom=session_json("audit"))


def _killed_build(bag: Path, out: Path, kill_at: int, overwrite: bool) -> bool:
    """Build ``out`` in a forked child SIGKILLed after FS operation ``kill_at`` (0: mid array write); killed?"""
    pid = os.fork()
    if pid == 0:
        try:
            ops: list[str] = []

            def hook(op: str, path: Path) -> None:
                ops.append(op)
                if len(ops) == kill_at:
                    os.kill(os.getpid(), signal.SIGKILL)

            FS.hook = hook
            if kill_at == 0:
                append = NpyStreamWriter.append

                def killing_append(self: NpyStreamWriter, block: np.ndarray) -> None:
                    append(self, block)
                    if self.path.name == "left.npy":
                        os.kill(os.getpid(), signal.SIGKILL)

                NpyStreamWriter.append = killing_append  # type: ignore[method-assign]
            build_cache([bag], out, load_windows_config(stride=NEW_STRIDE), overwrite=overwrite)
        finally:
            os._exit(3)
    _, status = os.waitpid(pid, 0)
    return os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL


def _swap_case(kill_at: int, overwrite: bool) -> Callable[[Path], Outcome]:
    def run(workdir: Path) -> Outcome:
        bag = _bag(workdir)
        out = workdir / "cache"
        if overwrite:
            build_cache([bag], out, load_windows_config(stride=OLD_STRIDE))
        if not _killed_build(bag, out, kill_at, overwrite):
            return Outcome(handled=False, note="the child was not killed at that point (harness)")
        siblings = sorted(p.name for p in workdir.iterdir() if p.name.startswith(".cache."))
        present = "present" if out.exists() else "MISSING"
        try:
            c = WindowCache(out)
            seen = f"reader found {len(c)} windows at {c.found_at.name}"
        except WindowsError as exc:
            c, seen = None, f"reader: {str(exc)[:80]}"
        try:
            build_cache([bag], out, load_windows_config(stride=OLD_STRIDE))
            nxt = "next run built"
        except WindowsError as exc:
            nxt = "next run: exists" if "exists" in str(exc) else f"next run: {exc}"
        left = sorted(p.name for p in workdir.iterdir() if p.name.startswith(".cache."))
        complete = cache_problem(out) is None
        had_cache = overwrite or c is not None
        lost = had_cache and (c is None or not complete)
        ok = complete and not left and not lost
        return Outcome(handled=ok, data_lost=lost,
                       note=f"after the kill: out {present}, siblings {siblings}; "
                            f"{seen}; {nxt}; out complete {complete}, leftovers {left}")
    return run


def _two_channel_bag(path: Path, extra_type: str, extra: int, *, storage: str = "mcap") -> Path:
    """A session bag whose left glove topic has a second channel of ``extra_type``."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    s = make_session(N, seed=3)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns = {t: w.add_connection(t, IMAGE, typestore=TS, offered_qos_profiles=[SENSOR_QOS])
                 for t in (LEFT, TOPICS["right"])}
        second = w.add_connection(LEFT, extra_type, typestore=TS, offered_qos_profiles=[SENSOR_QOS])
        items = [(log, conns[t], TS.serialize_cdr(m, mt)) for t, mt, log, m in
                 session_messages(s, force=False, pose=False)]
        for i in range(extra):
            msg = multi_msg(s.left[i]) if extra_type == MULTI else string_msg(f"note {i}")
            items.append((int(s.stamps[i]) + 7, second, TS.serialize_cdr(msg, extra_type)))
        for log, conn, raw in sorted(items, key=lambda m: m[0]):
            w.write(conn, log, raw)
    return path


def _unlisted_channel(workdir: Path) -> Outcome:
    bag = _two_channel_bag(workdir / "bag", MULTI, 30)
    doc = yaml.safe_load((bag / "metadata.yaml").read_text())
    del doc["rosbag2_bagfile_information"]["topics_with_message_count"][2]
    (bag / "metadata.yaml").write_text(yaml.safe_dump(doc))
    meta = build_cache([bag], workdir / "c", load_windows_config(stride=10))
    n = meta["frame_drops"].get(LEFT, {}).get("ignored_channel", 0)
    return Outcome(handled=n == 30, data_lost=n != 30,
                   note=f"windows meta.json frame_drops: {meta['frame_drops_line']}")


def _undecodable_second_channel(workdir: Path) -> Outcome:
    bag = _two_channel_bag(workdir / "bag", STRING, 12)
    g = bagio.read_glove_streams(next(bag.glob("*.mcap")), num_taxels=C, **NO_EXTRA)
    n = g.drops.get(LEFT, "ignored_channel")
    return Outcome(handled=n == 12 and len(g.left) == N, data_lost=n != 12, note=f"{g.drops.line()}")


def _listed_twice(storage: str) -> Callable[[Path], Outcome]:
    def run(workdir: Path) -> Outcome:
        bag = _two_channel_bag(workdir / "bag", MULTI, 30, storage=storage)
        try:
            bagio.read_glove_streams(bag, num_taxels=C, **NO_EXTRA)
        except bagio.AmbiguousTopicTypeError as exc:
            msg = str(exc)
            named = LEFT in msg and "sensor_msgs/msg/Image (90 msgs)" in msg and "Float32MultiArray (30 msgs)" in msg
            return Outcome(handled=named, note=msg[:160])
        except bagio.BagError as exc:
            return Outcome(handled=False, note=f"{type(exc).__name__}: {str(exc)[:140]}")
        return Outcome(handled=False, data_lost=True, note="read without a word")
    return run


def _listed_twice_same_type(workdir: Path) -> Outcome:
    bag = _two_channel_bag(workdir / "bag", STRING, 0)
    doc = yaml.safe_load((bag / "metadata.yaml").read_text())
    topics = doc["rosbag2_bagfile_information"]["topics_with_message_count"]
    topics[2] = dict(topics[0])
    (bag / "metadata.yaml").write_text(yaml.safe_dump(doc))
    g = bagio.read_glove_streams(bag, num_taxels=C, **NO_EXTRA)
    return Outcome(handled=len(g.left) == N and g.drops.total() == 0,
                   note=f"read {len(g.left)} of {N} left frames once; {g.drops.line()}")


def _zero_byte(kind: str) -> Callable[[Path], Outcome]:
    def run(workdir: Path) -> Outcome:
        if kind == "bag_dir":
            bag = _two_channel_bag(workdir / "bag", STRING, 0)
            next(bag.glob("*.mcap")).write_bytes(b"")
        else:
            bag = workdir / f"empty.{kind}"
            bag.write_bytes(b"")
        try:
            bagio.read_glove_streams(bag, num_taxels=C, salvage=True)
        except bagio.EmptyBagError as exc:
            msg = str(exc)
            return Outcome(handled="empty (0 bytes)" in msg and "--salvage cannot help" in msg, note=msg[:150])
        except bagio.BagError as exc:
            return Outcome(handled=False, note=f"{type(exc).__name__}: {str(exc)[:140]}")
        return Outcome(handled=False, note="an empty bag was read")
    return run


CASES: list[Case] = (
    [Case("data", f"overwrite swap, SIGKILL after op {k} ({OVERWRITE_OPS[k - 1] if k else 'mid array write'})",
          _swap_case(k, True)) for k in range(len(OVERWRITE_OPS) + 1)]
    + [Case("data", f"first build, SIGKILL after op {k} ({FIRST_OPS[k - 1] if k else 'mid array write'})",
            _swap_case(k, False)) for k in range(len(FIRST_OPS) + 1)]
    + [Case("data", "MCAP channel of a glove topic not in metadata.yaml (30 msgs)", _unlisted_channel),
       Case("data", "second channel of a glove topic with an undecodable type (12 msgs)", _undecodable_second_channel),
       Case("data", "glove topic listed twice in metadata.yaml, two types (mcap)", _listed_twice("mcap")),
       Case("data", "glove topic with two types (sqlite3)", _listed_twice("sqlite3")),
       Case("data", "glove topic listed twice in metadata.yaml, same type", _listed_twice_same_type),
       Case("data", "zero-byte .mcap file, --salvage", _zero_byte("mcap")),
       Case("data", "zero-byte .db3 file, --salvage", _zero_byte("db3")),
       Case("data", "bag directory with a zero-byte storage file, --salvage", _zero_byte("bag_dir"))]
)
