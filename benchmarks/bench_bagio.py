"""Bag -> frames -> windows throughput for MCAP and sqlite3 bags (prints numbers, asserts nothing).

Writes one synthetic bimanual session (taxels + force as sensor_msgs/Image 32FC1, wrist poses as
PoseStamped at 90 Hz) per storage format into a temporary directory, then times

* ``read``:    :func:`biview_touch_ros.data.bagio.read_glove_streams` (bag -> numpy frames),
* ``windows``: :func:`biview_touch_ros.data.cache_writer.build_cache` (bag -> synced windows + labels on disk),
* ``decode``:  the batch CDR decoder alone on one taxel topic's payloads (already in memory),
* ``skip 1%``: the same with every 100th payload a malformed frame (one taxel short), dropped and
  counted by :func:`biview_touch_ros.data.cdr.decode_image_batch` (the skip-and-count path),
* ``typestore``: for reference, the same payloads deserialized message by message with rosbags.

and prints frames/s (per-hand glove frames) for each. Usage::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_bagio.py [--seconds 60] [--repeat 3]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.data import cdr
from biview_touch_ros.data.bagio import DEFAULT_TOPICS, open_bag, read_glove_streams
from biview_touch_ros.data.cache_writer import build_cache
from biview_touch_ros.data.windows_config import load_windows_config

TS = get_typestore(Stores.ROS2_JAZZY)
IMAGE, POSE = "sensor_msgs/msg/Image", "geometry_msgs/msg/PoseStamped"


def _stamp(ns: int):
    return TS.types["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)


def write_bench_bag(path: Path, storage: str, seconds: float, rate_hz: float, c: int, seed: int = 0) -> int:
    """Write one session; returns the number of frames per hand."""
    rng = np.random.default_rng(seed)
    n = int(seconds * rate_hz)
    start = 1_700_000_000 * 10**9
    stamps = start + (np.arange(n) * 1e9 / rate_hz).astype(np.int64)
    t = np.arange(n) / rate_hz
    Header, Image = TS.types["std_msgs/msg/Header"], TS.types[IMAGE]
    P, Pt, Q = TS.types[POSE], TS.types["geometry_msgs/msg/Point"], TS.types["geometry_msgs/msg/Quaternion"]
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    msgs: list[tuple[int, str, bytes]] = []
    for h, side in enumerate(("left", "right")):
        amp = np.clip(np.sin(2 * np.pi * t / (2.0 + h)), 0, None) ** 2
        weights = rng.random(c).astype(np.float32)
        for role in (side, f"{side}_force"):
            for i in range(n):
                frame = (amp[i] * weights + rng.normal(0, 0.01, c)).astype(np.float32)
                if role.endswith("force"):
                    frame = np.abs(frame)
                m = Image(header=Header(stamp=_stamp(int(stamps[i])), frame_id=role), height=1, width=c,
                          encoding="32FC1", is_bigendian=0, step=4 * c, data=frame.view(np.uint8))
                msgs.append((int(stamps[i]) + 2_000_000, DEFAULT_TOPICS[role], bytes(TS.serialize_cdr(m, IMAGE))))
        m_pose = int(seconds * 90) + 2
        pst = start - 20_000_000 + (np.arange(m_pose) * 1e9 / 90).astype(np.int64)
        for k in range(m_pose):
            x = 0.1 * np.sin(pst[k] / 1e9 * (1 + h))
            m = P(header=Header(stamp=_stamp(int(pst[k])), frame_id="world"),
                  pose=TS.types["geometry_msgs/msg/Pose"](position=Pt(x=x, y=0.0, z=0.0),
                                                           orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0)))
            msgs.append((int(pst[k]) + 1_000_000, DEFAULT_TOPICS[f"{side}_pose"], bytes(TS.serialize_cdr(m, POSE))))
    msgs.sort(key=lambda x: x[0])
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns = {}
        for role, topic in DEFAULT_TOPICS.items():
            conns[topic] = w.add_connection(topic, POSE if role.endswith("pose") else IMAGE, typestore=TS)
        for log, topic, raw in msgs:
            w.write(conns[topic], log, raw)
    return n


def _best(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="session length (s)")
    ap.add_argument("--rate", type=float, default=60.0, help="glove frame rate (Hz)")
    ap.add_argument("--repeat", type=int, default=3, help="timed repetitions (best is reported)")
    args = ap.parse_args()
    c = HandLayout.default().num_taxels
    cfg = load_windows_config()
    print(f"session: {args.seconds:g} s at {args.rate:g} Hz, C={c}, T={cfg.window}, stride={cfg.stride}")
    print(f"{'storage':8s} {'bag MB':>7s} {'read fr/s':>11s} {'windows fr/s':>13s} {'decode fr/s':>13s} "
          f"{'skip 1% fr/s':>13s} {'typestore fr/s':>15s}")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for storage in ("mcap", "sqlite3"):
            bag = root / f"bag_{storage}"
            n = write_bench_bag(bag, storage, args.seconds, args.rate, c)
            size = sum(f.stat().st_size for f in bag.iterdir()) / 2**20
            t_read = _best(lambda bag=bag: read_glove_streams(bag, num_taxels=c), args.repeat)
            runs = iter(range(args.repeat))
            t_win = _best(lambda bag=bag, storage=storage, runs=runs:
                          build_cache([bag], root / f"cache_{storage}_{next(runs)}", cfg), args.repeat)

            with open_bag(bag) as b:
                payloads = [raw for _, _, raw in b.messages([DEFAULT_TOPICS["left"]])]
            t_fast = _best(lambda payloads=payloads: cdr.decode_images(payloads, width=c), args.repeat)
            bad = _with_bad_frames(payloads, c)
            t_skip = _best(lambda bad=bad: cdr.decode_image_batch(bad, width=c), args.repeat)
            t_ts = _best(lambda payloads=payloads: [np.asarray(TS.deserialize_cdr(raw, IMAGE).data).view(np.float32)
                                                    for raw in payloads], 1)
            print(f"{storage:8s} {size:7.1f} {n / t_read:11.0f} {n / t_win:13.0f} {n / t_fast:13.0f} "
                  f"{n / t_skip:13.0f} {n / t_ts:15.0f}")
    print("fr/s = frames of one hand per second of wall time. read: bag -> numpy, all 6 topics; windows: bag ->"
          " cache incl. sync, windows, labels; decode / typestore: one taxel topic's payloads already in memory,"
          " batch CDR decoder vs rosbags per-message deserialization; skip 1%: the decoder with 1 % malformed"
          " frames dropped and counted")


def _with_bad_frames(payloads: list[bytes], c: int, every: int = 100) -> list[bytes]:
    """``payloads`` with every ``every``-th one replaced by a 1 x (C - 1) Image (a ``wrong_width`` frame)."""
    Header, Image = TS.types["std_msgs/msg/Header"], TS.types[IMAGE]
    frame = np.zeros(c - 1, np.float32)
    short = bytes(TS.serialize_cdr(Image(header=Header(stamp=_stamp(0), frame_id="left"), height=1, width=c - 1,
                                         encoding="32FC1", is_bigendian=0, step=4 * (c - 1),
                                         data=frame.view(np.uint8)), IMAGE))
    return [short if i % every == every - 1 else raw for i, raw in enumerate(payloads)]


if __name__ == "__main__":
    main()
