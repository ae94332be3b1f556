"""Write a simulated session as one rosbag2 bag (MCAP or sqlite3, metadata version 9).

Topics (names from the config): per glove ``taxels`` and ``force`` (``sensor_msgs/msg/Image``
32FC1, 1 x C) and per wrist ``pose`` (``geometry_msgs/msg/PoseStamped``). Messages are written in
log-time order, as a recorder receives them; log time = header stamp + transport delay. The
session description goes to ``metadata.yaml`` ``custom_data`` under :data:`SESSION_KEY`.

Atomic-ish: the bag is written to ``OUT/.tmp-<name>/<name>`` and renamed to ``OUT/<name>`` only
once complete (so the storage file inside is named after the final bag); a failure removes the
staging directory, so no half-written bag ever sits under a final name.
"""

from __future__ import annotations

import json
import shutil
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from biview_touch_ros.data.bagio import SESSION_KEY, BagError, bag_info
from biview_touch_ros.data.corpus.cdr import ImageCdr, PoseStampedCdr
from biview_touch_ros.data.corpus.config import CorpusSettings
from biview_touch_ros.data.corpus.plan import SIDES
from biview_touch_ros.data.corpus.session import SessionRecording

IMAGE = "sensor_msgs/msg/Image"
POSE = "geometry_msgs/msg/PoseStamped"
STORAGE = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
STAGING_PREFIX = ".tmp-"

#: rmw's "infinite" duration (RMW_DURATION_INFINITE) as rosbag2 records it in offered QoS.
_INFINITE = QosTime(sec=9223372036, nsec=854775807)


@lru_cache(maxsize=1)
def typestore() -> Any:
    """The ROS 2 Jazzy typestore (message definitions and hashes for the bag's connections)."""
    return get_typestore(Stores.ROS2_JAZZY)


def qos_profile(q: Any) -> Qos:
    """Offered QoS of a recorded publisher from a stream's ``qos`` config section (its frozen record)."""
    return Qos(
        history=QosHistory.KEEP_LAST, depth=q.depth,
        reliability=QosReliability[q.reliability.upper()], durability=QosDurability[q.durability.upper()],
        deadline=_INFINITE, lifespan=_INFINITE, liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=_INFINITE, avoid_ros_namespace_conventions=False,
    )


def topic_map(cfg: CorpusSettings) -> dict[str, dict[str, str]]:
    """``{side: {"taxels": topic, "force": topic, "pose": topic}}`` from the config."""
    g, tr = cfg.glove.topics, cfg.tracker.topics
    return {s: {"taxels": getattr(g, f"{s}_taxels"), "force": getattr(g, f"{s}_force"), "pose": getattr(tr, s)}
            for s in SIDES}


def _streams(rec: SessionRecording, cfg: CorpusSettings, num_taxels: int
             ) -> list[tuple[str, str, Qos, np.ndarray, np.ndarray]]:
    """(topic, type, qos, log_ns (N,), payloads (N, L) uint8) per topic."""
    topics = topic_map(cfg)
    gq, tq = qos_profile(cfg.glove.qos), qos_profile(cfg.tracker.qos)
    out = []
    for side in SIDES:
        img = ImageCdr(getattr(cfg.glove.frame_ids, side), num_taxels)
        gs = rec.glove[side]
        out.append((topics[side]["taxels"], IMAGE, gq, gs.log_ns, img.serialize(gs.stamp_ns, gs.taxels)))
        out.append((topics[side]["force"], IMAGE, gq, gs.log_ns, img.serialize(gs.stamp_ns, gs.force)))
    for side in SIDES:
        pose = PoseStampedCdr(cfg.tracker.frame_id)
        ws = rec.wrist[side]
        out.append((topics[side]["pose"], POSE, tq, ws.log_ns, pose.serialize(ws.stamp_ns, ws.poses)))
    return out


def write_session_bag(rec: SessionRecording, out_dir: Path, cfg: CorpusSettings, num_taxels: int,
                      session_meta: dict[str, Any], storage: str) -> tuple[Path, dict[str, int]]:
    """Write ``rec`` to ``out_dir/<bag name>``; returns the bag path and message counts per topic.

    Raises:
        FileExistsError: a bag of that name exists already.
    """
    name = rec.plan.bag_name
    final = out_dir / name
    if final.exists():
        raise FileExistsError(f"bag {final} exists already (remove it, or pass --resume to keep complete bags)")
    staging = out_dir / f"{STAGING_PREFIX}{name}"
    if staging.exists():
        shutil.rmtree(staging)  # left behind by an interrupted run of ours
    staging.mkdir(parents=True)
    streams = _streams(rec, cfg, num_taxels)
    try:
        with Writer(staging / name, version=9, storage_plugin=STORAGE[storage]) as writer:
            conns = [writer.add_connection(topic, typ, typestore=typestore(), offered_qos_profiles=[qos])
                     for topic, typ, qos, _, _ in streams]
            logs = np.concatenate([s[3] for s in streams])
            which = np.concatenate([np.full(len(s[3]), i, dtype=np.int64) for i, s in enumerate(streams)])
            row = np.concatenate([np.arange(len(s[3]), dtype=np.int64) for s in streams])
            order = np.lexsort((which, logs))
            views = [memoryview(np.ascontiguousarray(s[4]).reshape(-1)) for s in streams]
            sizes = [s[4].shape[1] for s in streams]
            write = writer.write
            for ts, w, r in zip(logs[order].tolist(), which[order].tolist(), row[order].tolist(), strict=True):
                size = sizes[w]
                write(conns[w], ts, views[w][r * size:(r + 1) * size])
            writer.set_custom_data(SESSION_KEY, json.dumps(session_meta, sort_keys=True))
        (staging / name).rename(final)
        staging.rmdir()
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return final, {s[0]: len(s[3]) for s in streams}


def read_session_meta(bag: Path) -> dict[str, Any] | None:
    """The session JSON of a complete bag directory (None if absent or not a complete bag).

    Read by :func:`~biview_touch_ros.data.bagio.bag_info` (the one reader of bag metadata).
    """
    if not (bag / "metadata.yaml").exists():
        return None
    try:
        return bag_info(bag).session
    except BagError:
        return None
