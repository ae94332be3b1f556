"""Bag I/O: real rosbag2 bags (mcap / sqlite3, dirs / single files, metadata v4-9, split) written here.

Also holds the bag-writing helpers used by test_windows.py (``make_session``, ``write_session_bag``).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from biview_touch_ros.data import bagio, cdr
from biview_touch_ros.data.bagio import (
    BagNotFoundError,
    CorruptBagError,
    MissingMetadataError,
    MissingTopicError,
    NoGloveTopicsError,
    TaxelWidthError,
    UnsupportedBagError,
    UnsupportedMessageTypeError,
    WrongEncodingError,
    open_bag,
    read_glove_streams,
)

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types
C = 290
IMAGE = "sensor_msgs/msg/Image"
MULTI = "std_msgs/msg/Float32MultiArray"
POSE = "geometry_msgs/msg/PoseStamped"
STRING = "std_msgs/msg/String"
TOPICS = bagio.DEFAULT_TOPICS
SENSOR_QOS = Qos(
    QosHistory.KEEP_LAST, 5, QosReliability.BEST_EFFORT, QosDurability.VOLATILE,
    QosTime(0, 0), QosTime(0, 0), QosLiveliness.AUTOMATIC, QosTime(0, 0), False,
)


# ----------------------------------------------------------------------------- message builders


def _header(stamp_ns: int, frame_id: str):
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), frame_id=frame_id
    )


def image_msg(stamp_ns: int, frame: np.ndarray, *, encoding: str = "32FC1", frame_id: str = "glove", height: int = 1):
    data = np.ascontiguousarray(frame, dtype=np.float32).view(np.uint8).copy()
    width = frame.size // height
    return T[IMAGE](
        header=_header(stamp_ns, frame_id), height=height, width=width, encoding=encoding, is_bigendian=0,
        step=4 * width, data=data,
    )


def multi_msg(frame: np.ndarray):
    L, D = T["std_msgs/msg/MultiArrayLayout"], T["std_msgs/msg/MultiArrayDimension"]
    return T[MULTI](layout=L(dim=[D(label="taxels", size=frame.size, stride=frame.size)], data_offset=0),
                    data=np.asarray(frame, np.float32))


def pose_msg(stamp_ns: int, pose: np.ndarray, frame_id: str = "world"):
    P, Q = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"]
    x, y, z, qx, qy, qz, qw = (float(v) for v in pose)
    return T[POSE](header=_header(stamp_ns, frame_id),
                   pose=T["geometry_msgs/msg/Pose"](position=P(x=x, y=y, z=z), orientation=Q(x=qx, y=qy, z=qz, w=qw)))


def string_msg(text: str):
    return T[STRING](data=text)


# ----------------------------------------------------------------------------- synthetic session


@dataclass
class Session:
    """Ground truth of a written session: stamps (N,), frames (N, C), force (N, C), poses (M, 7)."""

    stamps: np.ndarray
    left: np.ndarray
    right: np.ndarray
    left_force: np.ndarray
    right_force: np.ndarray
    pose_stamps: np.ndarray
    left_pose: np.ndarray
    right_pose: np.ndarray


def _quat_z(angle: np.ndarray) -> np.ndarray:
    return np.stack([np.zeros_like(angle), np.zeros_like(angle), np.sin(angle / 2), np.cos(angle / 2)], axis=-1)


def make_session(n: int, *, c: int = C, rate_hz: float = 60.0, start_ns: int = 1_700_000_000 * 10**9,
                 seed: int = 0, pose_rate_hz: float = 90.0) -> Session:
    """Deterministic bimanual session: force bumps (contact on / off), taxels = force + noise, moving wrists."""
    rng = np.random.default_rng(seed)
    period = int(round(1e9 / rate_hz))
    stamps = start_ns + np.arange(n, dtype=np.int64) * period
    t = np.arange(n) / rate_hz
    weights = rng.random((2, c)).astype(np.float64)
    forces = []
    for h in range(2):
        # load bumps of different widths and phases: no contact, onset, loading, stable, unloading, release
        amp = np.clip(np.sin(2 * np.pi * (t / (1.7 + h * 0.6)) + h), 0.0, None) ** 2 * (3.0 + h)
        forces.append((amp[:, None] * weights[h][None, :] / weights[h].sum() * 8.0).astype(np.float32))
    frames = [(f * 0.5 + rng.normal(0, 0.01, f.shape)).astype(np.float32) for f in forces]
    m = int(n * pose_rate_hz / rate_hz) + 2
    pstamps = start_ns - period + np.arange(m, dtype=np.int64) * int(round(1e9 / pose_rate_hz))
    pt = (pstamps - start_ns) / 1e9
    poses = []
    for h in range(2):
        pos = np.stack([0.1 * np.sin(pt * (1 + h)), 0.05 * np.cos(pt * 0.7), 0.02 * pt * (h == 0)], axis=-1)
        poses.append(np.concatenate([pos, _quat_z(0.4 * np.sin(pt * (0.5 + h)))], axis=-1))
    return Session(stamps, frames[0], frames[1], forces[0], forces[1], pstamps, poses[0], poses[1])


def write_bag(path: Path, messages: list[tuple[str, str, int, object]], *, storage: str = "mcap",
              version: int = 9, custom: dict[str, str] | None = None,
              compression: CompressionMode = CompressionMode.NONE) -> Path:
    """Write (topic, msgtype, log_ns, msg) tuples (sorted by log time here) to a rosbag2 directory."""
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    w = Writer(path, version=version, storage_plugin=plugin)
    w.set_compression(compression, CompressionFormat.ZSTD)
    with w:
        for k, v in (custom or {}).items():
            w.set_custom_data(k, v)
        conns = {}
        for topic, msgtype, _, _ in messages:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=TS, offered_qos_profiles=[SENSOR_QOS])
        for topic, msgtype, log_ns, msg in sorted(messages, key=lambda m: m[2]):
            w.write(conns[topic], log_ns, TS.serialize_cdr(msg, msgtype))
    return path


def session_messages(s: Session, *, kind: str = "image", force: bool = True, pose: bool = True,
                     delay_ns: int = 2_000_000, topics: dict[str, str] = TOPICS) -> list[tuple[str, str, int, object]]:
    """Messages as a glove driver + tracker would record them (log time = stamp + delay)."""
    out: list[tuple[str, str, int, object]] = []
    roles = [("left", s.left), ("right", s.right)]
    if force:
        roles += [("left_force", s.left_force), ("right_force", s.right_force)]
    for role, arr in roles:
        for i, st in enumerate(s.stamps.tolist()):
            log = st + delay_ns + (i % 3) * 100_000 + (role.startswith("right")) * 300_000
            if kind == "image":
                out.append((topics[role], IMAGE, log, image_msg(st, arr[i], frame_id=role)))
            else:
                out.append((topics[role], MULTI, log, multi_msg(arr[i])))
    if pose:
        for role, arr in (("left_pose", s.left_pose), ("right_pose", s.right_pose)):
            for i, st in enumerate(s.pose_stamps.tolist()):
                out.append((topics[role], POSE, st + 1_000_000, pose_msg(st, arr[i])))
    return out


def session_json(session_id: str = "s000", task: str = "handover", participant: str = "p00",
                 split: str = "train") -> dict[str, str]:
    info = {"session_id": session_id, "task": task, "participant": participant, "roles": {"left": "hold"},
            "split": split, "coupling": "load"}
    return {bagio.SESSION_KEY: json.dumps(info)}


def write_session_bag(path: Path, s: Session, *, storage: str = "mcap", version: int = 9, kind: str = "image",
                      force: bool = True, pose: bool = True, custom: dict[str, str] | None = None,
                      extra: list[tuple[str, str, int, object]] = ()) -> Path:
    msgs = session_messages(s, kind=kind, force=force, pose=pose) + list(extra)
    return write_bag(path, msgs, storage=storage, version=version, custom=custom)


def _storage_file(bagdir: Path) -> Path:
    (f,) = [p for p in bagdir.iterdir() if p.suffix in (".mcap", ".db3")]
    return f


# ----------------------------------------------------------------------------- tests: reading


@pytest.fixture(scope="module")
def session() -> Session:
    return make_session(90, seed=1)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_bag_directory_roundtrip(tmp_path: Path, session: Session, storage: str) -> None:
    bag = write_session_bag(tmp_path / "bag", session, storage=storage, custom=session_json("s007"))
    g = read_glove_streams(bag, num_taxels=C)
    assert g.info.storage == storage and g.info.metadata_version == 9
    assert g.info.session["session_id"] == "s007" and g.info.session["task"] == "handover"
    assert g.info.topics[TOPICS["left"]].count == 90 and g.info.topics[TOPICS["left"]].msgtype == IMAGE
    for role, frames in (("left", session.left), ("right", session.right),
                         ("left_force", session.left_force), ("right_force", session.right_force)):
        st = getattr(g, role)
        assert st.stamp_source == "header" and st.values.dtype == np.float32
        np.testing.assert_array_equal(st.stamps_ns, session.stamps)
        np.testing.assert_array_equal(st.values, frames)
        assert np.all(st.log_ns > st.stamps_ns)
    np.testing.assert_array_equal(g.left_pose.stamps_ns, session.pose_stamps)
    np.testing.assert_allclose(g.right_pose.values, session.right_pose, rtol=0, atol=0)
    assert g.missing == []
    assert g.stats()["left"]["nonfinite_dropped"] == 0


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_single_storage_file_reads_directly(tmp_path: Path, session: Session, storage: str) -> None:
    bag = write_session_bag(tmp_path / "bag", session, storage=storage, custom=session_json("s042"))
    single = tmp_path / ("alone" + _storage_file(bag).suffix)
    shutil.copy(_storage_file(bag), single)  # no metadata.yaml next to it
    g = read_glove_streams(single, num_taxels=C)
    assert g.info.files == (single,) and g.info.storage == storage
    assert g.info.session is not None and g.info.session["session_id"] == "s042"  # embedded metadata
    assert sorted(g.info.topics) == sorted(TOPICS.values())
    np.testing.assert_array_equal(g.left.values, session.left)
    np.testing.assert_array_equal(g.right.stamps_ns, session.stamps)
    np.testing.assert_array_equal(g.left_pose.values, session.left_pose)
    assert g.info.message_count == 4 * 90 + 2 * len(session.pose_stamps)


def _downgrade_metadata(bagdir: Path, version: int) -> None:
    """Rewrite a v8 metadata.yaml as rosbag2 of that older version wrote it."""
    meta_path = bagdir / "metadata.yaml"
    doc = yaml.safe_load(meta_path.read_text())
    info = doc["rosbag2_bagfile_information"]
    info["version"] = version
    info.pop("ros_distro", None)  # v8
    if version < 7:
        for t in info["topics_with_message_count"]:
            t["topic_metadata"].pop("type_description_hash", None)
    if version < 6:
        info.pop("custom_data", None)
    if version < 5:
        info.pop("files", None)
    meta_path.write_text(yaml.safe_dump(doc))


@pytest.mark.parametrize("version", [4, 5, 6, 7, 8, 9])
def test_metadata_versions(tmp_path: Path, session: Session, version: int) -> None:
    bag = write_session_bag(tmp_path / "bag", session, storage="sqlite3" if version % 2 else "mcap",
                            version=9 if version == 9 else 8, custom=session_json("sv"), pose=False)
    if version < 8:
        _downgrade_metadata(bag, version)
    g = read_glove_streams(bag, num_taxels=C)
    assert g.info.metadata_version == version
    assert (g.info.session is not None) == (version >= 6)
    np.testing.assert_array_equal(g.right.values, session.right)
    assert g.missing == ["left_pose", "right_pose"] and g.left_pose is None


@pytest.mark.parametrize("version", [3, 10])
def test_unsupported_metadata_version(tmp_path: Path, session: Session, version: int) -> None:
    bag = write_session_bag(tmp_path / "bag", make_session(5), pose=False)
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())
    meta["rosbag2_bagfile_information"]["version"] = version
    (bag / "metadata.yaml").write_text(yaml.safe_dump(meta))
    with pytest.raises(UnsupportedBagError, match=rf"metadata version {version} not supported.*4-9"):
        open_bag(bag)


def test_unsupported_serialization_format(tmp_path: Path) -> None:
    bag = write_session_bag(tmp_path / "bag", make_session(5), pose=False)
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())
    topic0 = meta["rosbag2_bagfile_information"]["topics_with_message_count"][0]
    topic0["topic_metadata"]["serialization_format"] = "json"
    (bag / "metadata.yaml").write_text(yaml.safe_dump(meta))
    with pytest.raises(UnsupportedBagError, match=r"format\(s\) \['json'\] not supported, expected 'cdr'"):
        open_bag(bag)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_split_bag(tmp_path: Path, storage: str) -> None:
    s = make_session(80, seed=3)
    halves = []
    for k, sl in enumerate((slice(0, 45), slice(45, 80))):
        part = Session(s.stamps[sl], s.left[sl], s.right[sl], s.left_force[sl], s.right_force[sl],
                       s.pose_stamps[:0], s.left_pose[:0], s.right_pose[:0])
        halves.append(write_session_bag(tmp_path / f"part{k}", part, storage=storage, pose=False))
    merged = tmp_path / "split"
    merged.mkdir()
    metas = [yaml.safe_load((h / "metadata.yaml").read_text())["rosbag2_bagfile_information"] for h in halves]
    info = dict(metas[0])
    names = []
    for k, (h, m) in enumerate(zip(halves, metas, strict=True)):
        src = _storage_file(h)
        name = f"split_{k}{src.suffix}"
        shutil.copy(src, merged / name)
        names.append((name, m))
    info["relative_file_paths"] = [n for n, _ in names]
    info["files"] = [dict(m["files"][0], path=n) for n, m in names]
    info["message_count"] = sum(m["message_count"] for m in metas)
    counts = {}
    for m in metas:
        for t in m["topics_with_message_count"]:
            counts[t["topic_metadata"]["name"]] = counts.get(t["topic_metadata"]["name"], 0) + t["message_count"]
    for t in info["topics_with_message_count"]:
        t["message_count"] = counts[t["topic_metadata"]["name"]]
    end = metas[1]["starting_time"]["nanoseconds_since_epoch"] + metas[1]["duration"]["nanoseconds"]
    info["duration"] = {"nanoseconds": end - metas[0]["starting_time"]["nanoseconds_since_epoch"]}
    (merged / "metadata.yaml").write_text(yaml.safe_dump({"rosbag2_bagfile_information": info}))
    g = read_glove_streams(merged, num_taxels=C)
    assert len(g.info.files) == 2 and g.info.topics[TOPICS["left"]].count == 80
    np.testing.assert_array_equal(g.left.stamps_ns, s.stamps)
    np.testing.assert_array_equal(g.right_force.values, s.right_force)


@pytest.mark.parametrize(("storage", "mode", "label"), [("mcap", CompressionMode.MESSAGE, "message:zstd"),
                                                        ("sqlite3", CompressionMode.FILE, "file:zstd"),
                                                        ("mcap", CompressionMode.STORAGE, "")])
def test_compressed_bags(tmp_path: Path, session: Session, storage: str, mode: CompressionMode, label: str) -> None:
    bag = write_bag(tmp_path / "bag", session_messages(session, pose=False), storage=storage, compression=mode)
    g = read_glove_streams(bag, num_taxels=C)
    assert g.info.compression == label
    np.testing.assert_array_equal(g.left.values, session.left)
    np.testing.assert_array_equal(g.right_force.stamps_ns, session.stamps)


def test_float32_multiarray_uses_log_time(tmp_path: Path, session: Session) -> None:
    bag = write_session_bag(tmp_path / "bag", session, kind="multiarray", pose=False)
    g = read_glove_streams(bag, num_taxels=C)
    assert g.left.msgtype == MULTI and g.left.stamp_source == "log_time"
    np.testing.assert_array_equal(g.left.stamps_ns, g.left.log_ns)
    expected_log = session.stamps + 2_000_000 + (np.arange(90) % 3) * 100_000
    np.testing.assert_array_equal(g.left.stamps_ns, expected_log)
    np.testing.assert_array_equal(g.left.values, session.left)
    np.testing.assert_array_equal(g.right_force.values, session.right_force)


# ----------------------------------------------------------------------------- fast decoder vs typestore


def test_fast_image_decoder_equals_typestore() -> None:
    rng = np.random.default_rng(5)
    msgs = []
    for i in range(60):
        fid = ["l", "left_glove", "x" * (i % 7)][i % 3]  # structurally different messages of equal length too
        frame = rng.normal(size=C).astype(np.float32)
        msgs.append(bytes(TS.serialize_cdr(image_msg(10**9 * i + 7 * i, frame, frame_id=fid), IMAGE,
                                           little_endian=i % 4 != 0)))
    stamps, frames = cdr.decode_images(msgs, width=C)
    for i, raw in enumerate(msgs):
        ref = TS.deserialize_cdr(raw, IMAGE)
        assert stamps[i] == ref.header.stamp.sec * 10**9 + ref.header.stamp.nanosec
        np.testing.assert_array_equal(frames[i], ref.data.view("<f4"))


def test_fast_multiarray_and_pose_decoders_equal_typestore() -> None:
    rng = np.random.default_rng(6)
    multis, poses = [], []
    for i in range(40):
        multis.append(bytes(TS.serialize_cdr(multi_msg(rng.normal(size=C).astype(np.float32)), MULTI,
                                             little_endian=i % 3 != 0)))
        p = np.concatenate([rng.normal(size=3), rng.normal(size=4)])
        poses.append(bytes(TS.serialize_cdr(pose_msg(123 + i * 11_000_000, p, frame_id="w" * (i % 5)), POSE,
                                            little_endian=i % 2 == 0)))
    frames = cdr.decode_float32_multiarrays(multis, width=C)
    stamps, vals = cdr.decode_poses(poses)
    for i in range(40):
        np.testing.assert_array_equal(frames[i], TS.deserialize_cdr(multis[i], MULTI).data)
        ref = TS.deserialize_cdr(poses[i], POSE)
        o, q = ref.pose.position, ref.pose.orientation
        np.testing.assert_array_equal(vals[i], [o.x, o.y, o.z, q.x, q.y, q.z, q.w])
        assert stamps[i] == ref.header.stamp.sec * 10**9 + ref.header.stamp.nanosec


def test_decoder_rejects_truncated_payload() -> None:
    raw = bytes(TS.serialize_cdr(image_msg(5, np.zeros(C, np.float32)), IMAGE))
    with pytest.raises(cdr.CdrError, match=r"message #1: payload truncated"):
        cdr.decode_images([raw, raw[:-9], raw], width=C)


# ----------------------------------------------------------------------------- tests: errors


def test_bag_with_only_other_topics_lists_them(tmp_path: Path) -> None:
    bag = write_bag(tmp_path / "other", [("/chatter", STRING, 10 + i, string_msg(f"hi {i}")) for i in range(3)]
                    + [("/camera/image", IMAGE, 20, image_msg(20, np.zeros(4, np.float32)))])
    with pytest.raises(NoGloveTopicsError) as ei:
        read_glove_streams(bag, num_taxels=C)
    msg = str(ei.value)
    assert "/glove/left/taxels" in msg and "/chatter [std_msgs/msg/String] (3 msgs)" in msg
    assert "/camera/image [sensor_msgs/msg/Image] (1 msgs)" in msg


def test_one_glove_topic_missing(tmp_path: Path, session: Session) -> None:
    msgs = [m for m in session_messages(session, force=False, pose=False) if m[0] == TOPICS["left"]]
    bag = write_bag(tmp_path / "bag", msgs)
    with pytest.raises(MissingTopicError, match=r"no right glove topic /glove/right/taxels.*holds: /glove/left"):
        read_glove_streams(bag, num_taxels=C)


def test_unsupported_type_on_glove_topic(tmp_path: Path, session: Session) -> None:
    msgs = [m for m in session_messages(session, force=False, pose=False) if m[0] == TOPICS["left"]]
    msgs += [(TOPICS["right"], STRING, 5, string_msg("not a frame"))]
    with pytest.raises(UnsupportedMessageTypeError, match=r"/glove/right/taxels.*'std_msgs/msg/String'.*expected"):
        read_glove_streams(write_bag(tmp_path / "bag", msgs), num_taxels=C)


def test_taxel_width_mismatch_names_topic_got_expected(tmp_path: Path) -> None:
    s = make_session(10, c=200)
    with pytest.raises(TaxelWidthError) as ei:  # every frame dropped: the bag as a whole is unusable
        read_glove_streams(write_session_bag(tmp_path / "bag", s, pose=False), num_taxels=C)
    msg = str(ei.value)
    assert "/glove/" in msg and "got 1x200 (200 taxels)" in msg and "expected 1x290 (290 taxels)" in msg
    assert "all 10 messages of the topic (wrong_width 10)" in msg and ei.value.reason == "wrong_width"


def test_taxel_width_mismatch_multiarray(tmp_path: Path) -> None:
    s = make_session(10, c=100)
    with pytest.raises(TaxelWidthError, match=r"got 100 values, expected 290 values"):
        read_glove_streams(write_session_bag(tmp_path / "bag", s, kind="multiarray", pose=False), num_taxels=C)


def test_wrong_encoding(tmp_path: Path, session: Session) -> None:
    msgs = session_messages(session, force=False, pose=False)
    k = next(i for i, m in enumerate(msgs) if m[0] == TOPICS["right"])
    topic, typ, log, _ = msgs[k]
    msgs[k] = (topic, typ, log, image_msg(int(session.stamps[0]), np.zeros(C, np.float32), encoding="mono8"))
    bag = write_bag(tmp_path / "bag", msgs)
    with pytest.raises(WrongEncodingError, match=r"/glove/right/taxels.*'mono8', expected '32FC1'.*--strict"):
        read_glove_streams(bag, num_taxels=C, strict=True)
    g = read_glove_streams(bag, num_taxels=C)  # default: dropped and counted, the other frames kept
    assert g.drops.as_dict() == {TOPICS["right"]: {"wrong_encoding": 1}}
    assert len(g.right) == 89 and g.right.read == 90 and len(g.left) == 90
    assert "message #0 has image encoding 'mono8'" in g.drop_examples()[TOPICS["right"]]["wrong_encoding"]
    np.testing.assert_array_equal(g.right.dropped_index, [0])


def test_nonfinite_frames_counted_and_skipped(tmp_path: Path) -> None:
    s = make_session(30, seed=2)
    s.left[[3, 17]] = np.nan
    s.left[5, 100] = np.inf
    s.right_force[8, 0] = -np.inf
    g = read_glove_streams(write_session_bag(tmp_path / "bag", s, pose=False), num_taxels=C)
    assert g.left.read == 30 and len(g.left) == 27 and g.left.nonfinite_dropped == 3
    assert g.right_force.nonfinite_dropped == 1 and g.right.nonfinite_dropped == 0
    keep = np.setdiff1d(np.arange(30), [3, 5, 17])
    np.testing.assert_array_equal(g.left.stamps_ns, s.stamps[keep])
    np.testing.assert_array_equal(g.left.values, s.left[keep])
    assert g.stats()["left"]["nonfinite_dropped"] == 3


@pytest.mark.parametrize("single", [False, True])
def test_truncated_mcap_names_the_file(tmp_path: Path, session: Session, single: bool) -> None:
    bag = write_session_bag(tmp_path / "bag", session, pose=False)
    f = _storage_file(bag)
    size = f.stat().st_size
    with f.open("r+b") as fh:
        fh.truncate(size // 2)
    with pytest.raises(CorruptBagError) as ei:
        read_glove_streams(f if single else bag, num_taxels=C)
    err = ei.value
    assert err.file == f and str(f) in str(err) and "truncated or corrupt" in str(err) and "--salvage" in str(err)
    assert err.offset is not None and 0 < err.offset <= size // 2


def test_corrupt_db3_header_names_the_file(tmp_path: Path, session: Session) -> None:
    bag = write_session_bag(tmp_path / "bag", session, storage="sqlite3", pose=False)
    f = _storage_file(bag)
    with f.open("r+b") as fh:
        fh.write(b"this is not sqlite at all")
    for target in (bag, f):
        with pytest.raises(CorruptBagError) as ei:
            read_glove_streams(target, num_taxels=C)
        assert ei.value.file == f and str(f) in str(ei.value)


def test_truncated_db3_names_the_file(tmp_path: Path, session: Session) -> None:
    bag = write_session_bag(tmp_path / "bag", session, storage="sqlite3", pose=False)
    f = _storage_file(bag)
    with f.open("r+b") as fh:
        fh.truncate(f.stat().st_size // 3)
    for target in (bag, f):
        with pytest.raises(CorruptBagError) as ei:
            read_glove_streams(target, num_taxels=C)
        assert str(f) in str(ei.value)


def test_corrupt_payload_reports_message_index(tmp_path: Path, session: Session) -> None:
    msgs = session_messages(session, force=False, pose=False)
    k = [i for i, m in enumerate(msgs) if m[0] == TOPICS["left"]][4]
    topic, typ, log, msg = msgs[k]
    raw = bytes(TS.serialize_cdr(msg, typ))
    bag = tmp_path / "bag"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {t: w.add_connection(t, IMAGE, typestore=TS) for t in (TOPICS["left"], TOPICS["right"])}
        for i, (t, ty, lg, m) in enumerate(sorted(msgs, key=lambda m: m[2])):
            w.write(conns[t], lg, raw[:40] if (t, lg) == (topic, log) else TS.serialize_cdr(m, ty))
            _ = i
    with pytest.raises(CorruptBagError, match=r"/glove/left/taxels.*cannot decode message #4 of the topic") as ei:
        read_glove_streams(bag, num_taxels=C, strict=True)
    assert ei.value.reason == "truncated" and ei.value.topic == TOPICS["left"] and ei.value.topic_index == 4
    g = read_glove_streams(bag, num_taxels=C)
    assert g.drops.as_dict() == {TOPICS["left"]: {"truncated": 1}} and len(g.left) == 89
    np.testing.assert_array_equal(g.left.stamps_ns, np.delete(session.stamps, 4))


def test_missing_metadata_yaml(tmp_path: Path, session: Session) -> None:
    bag = write_session_bag(tmp_path / "bag", session, pose=False)
    (bag / "metadata.yaml").unlink()
    with pytest.raises(MissingMetadataError, match=r"no metadata.yaml.*bag\.mcap.*pass one of them directly"):
        open_bag(bag)


def test_missing_path_and_unknown_suffix(tmp_path: Path) -> None:
    with pytest.raises(BagNotFoundError, match="bag not found"):
        open_bag(tmp_path / "nope")
    (tmp_path / "x.bag").write_bytes(b"ros1?")
    with pytest.raises(UnsupportedBagError, match=r"suffix '\.bag'"):
        open_bag(tmp_path / "x.bag")


def test_all_errors_are_bag_errors() -> None:
    for cls in (BagNotFoundError, CorruptBagError, MissingMetadataError, MissingTopicError, NoGloveTopicsError,
                TaxelWidthError, UnsupportedBagError, UnsupportedMessageTypeError, WrongEncodingError):
        assert issubclass(cls, bagio.BagError) and issubclass(cls, ValueError)


def test_embedded_metadata_yaml_goes_through_the_one_parser_and_names_its_origin():
    """A file's embedded rosbag2 metadata is parsed by resources.parse_yaml: errors say where, as MetadataError."""
    text = yaml.safe_dump({"rosbag2_bagfile_information": {"version": 9, "custom_data": {"k": "v"}}})
    assert bagio._custom_from_yaml_text(text, "x.mcap") == (9, {"k": "v"})
    with pytest.raises(bagio.MetadataError, match=r"^x\.mcap: embedded rosbag2 metadata: not valid YAML"):
        bagio._custom_from_yaml_text("a: [1,", "x.mcap")
