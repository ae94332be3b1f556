"""Bag faults the reader must name or count: a second channel of a glove topic, a topic listed twice in
``metadata.yaml``, a zero-byte storage file. Real rosbag2 bags (rosbags Writer), real ``windows`` / ``replay`` runs.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
import yaml
from rosbags.rosbag2 import StoragePlugin, Writer
from test_bagio import (
    IMAGE,
    MULTI,
    SENSOR_QOS,
    STRING,
    TOPICS,
    TS,
    Session,
    make_session,
    multi_msg,
    session_json,
    session_messages,
    string_msg,
)

from biview_touch_ros import cli
from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.data.bagio import (
    AmbiguousTopicTypeError,
    EmptyBagError,
    UnsupportedMessageTypeError,
    open_bag,
    read_glove_streams,
)
from biview_touch_ros.data.cache_writer import build_cache
from biview_touch_ros.data.windows_config import load_windows_config

C, N = 290, 90
LEFT = TOPICS["left"]
NO_EXTRA = {"left_force_topic": None, "right_force_topic": None, "left_pose_topic": None, "right_pose_topic": None}


@pytest.fixture(scope="module")
def sess() -> Session:
    return make_session(N, seed=3)


def two_channel_bag(path: Path, s: Session, extra_type: str, extra: int, *, storage: str = "mcap") -> Path:
    """A session bag whose left glove topic has a second channel of ``extra_type`` with ``extra`` messages."""
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as w:
        w.set_custom_data(*next(iter(session_json("two").items())))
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


def _drop_metadata_entry(bag: Path, index: int) -> None:
    """Remove the ``index``-th topic of metadata.yaml (the MCAP file keeps its channel)."""
    doc = yaml.safe_load((bag / "metadata.yaml").read_text())
    del doc["rosbag2_bagfile_information"]["topics_with_message_count"][index]
    (bag / "metadata.yaml").write_text(yaml.safe_dump(doc))


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from biview_touch_ros.model import BiViewTouch, ModelConfig
    from biview_touch_ros.model.heads import ReadoutHeads
    from biview_touch_ros.serving.checkpoint import save_checkpoint

    layout = HandLayout.default()
    torch.manual_seed(3)
    mcfg = ModelConfig.load("tiny")
    model = BiViewTouch(mcfg, layout)
    model.set_input_stats(torch.full((C,), 0.3), torch.full((C,), 0.2))
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny_bag_faults.pt", model, layout,
                           ReadoutHeads(mcfg, mcfg.num_patches, layout.num_regions))


# ----------------------------------------------------------------------------- a second channel


def test_an_mcap_channel_metadata_does_not_list_is_counted_in_windows_and_replay(
        tmp_path: Path, sess: Session, tiny_ckpt: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Before: the 30 messages of the unlisted channel vanished without a word."""
    bag = two_channel_bag(tmp_path / "bag", sess, MULTI, 30)
    _drop_metadata_entry(bag, 2)  # metadata.yaml lists the Image channel only
    g = read_glove_streams(bag, num_taxels=C, **NO_EXTRA)
    assert len(g.left) == N and g.left.msgtype == IMAGE
    assert g.drops.as_dict() == {LEFT: {"ignored_channel": 30}}
    assert g.left.ignored_channels == [{"topic": LEFT, "msgtype": MULTI, "messages": 30, "listed": False}]
    example = g.drop_examples()[LEFT]["ignored_channel"]
    assert f"topic {LEFT}" in example and "30 message(s) of type std_msgs/msg/Float32MultiArray" in example
    assert "metadata.yaml does not list" in example
    # windows: counted under its reason in meta.json and on the frame drops line
    rc = cli.main(["windows", str(bag), "--out", str(tmp_path / "c"), "--quiet"])
    out = capsys.readouterr().out
    assert rc == 0 and f"frame drops: dropped 30 frames: {LEFT} ignored_channel 30" in out.splitlines()
    meta = json.loads((tmp_path / "c" / "meta.json").read_text())
    assert meta["frame_drops"] == {LEFT: {"ignored_channel": 30}}
    assert meta["sessions"][0]["streams"]["left"]["ignored_channels"][0]["messages"] == 30
    # replay: the same count in summary.json
    rc = cli.main(["replay", str(bag), "--out", str(tmp_path / "r"), "--model", str(tiny_ckpt)])
    out = capsys.readouterr().out
    assert rc == 0 and f"frame drops: dropped 30 frames: {LEFT} ignored_channel 30" in out.splitlines()
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["frame_drops"] == {LEFT: {"ignored_channel": 30}}


@pytest.mark.parametrize("single", [False, True], ids=["bag_dir", "mcap_file"])
def test_a_second_channel_of_a_type_the_role_cannot_read_is_read_around_and_counted(
        tmp_path: Path, sess: Session, single: bool) -> None:
    bag = two_channel_bag(tmp_path / "bag", sess, STRING, 12)
    g = read_glove_streams(next(bag.glob("*.mcap")) if single else bag, num_taxels=C, **NO_EXTRA)
    assert len(g.left) == N and g.left.read == N
    assert g.drops.as_dict() == {LEFT: {"ignored_channel": 12}}
    assert "12 message(s) of type std_msgs/msg/String (read: sensor_msgs/msg/Image)" in (
        g.drop_examples()[LEFT]["ignored_channel"])


# ----------------------------------------------------------------------------- a topic listed twice


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_a_topic_listed_twice_with_two_frame_types_is_refused_naming_both(tmp_path: Path, sess: Session,
                                                                          storage: str) -> None:
    """Before: ``has message type 'sensor_msgs/msg/Image/std_msgs/msg/Float32MultiArray'`` (one garbled type)."""
    bag = two_channel_bag(tmp_path / "bag", sess, MULTI, 30, storage=storage)
    with pytest.raises(AmbiguousTopicTypeError) as ei:
        read_glove_streams(bag, num_taxels=C, **NO_EXTRA)
    msg = str(ei.value)
    assert f"topic {LEFT} (left) carries 2 message types" in msg
    assert "sensor_msgs/msg/Image (90 msgs), std_msgs/msg/Float32MultiArray (30 msgs)" in msg
    assert "Image/std_msgs" not in msg and isinstance(ei.value, UnsupportedMessageTypeError)
    # in a multi-bag windows run the bag is listed as failed with that reason, the others are kept
    good = tmp_path / "good"
    shutil.copytree(two_channel_bag(tmp_path / "g0", sess, STRING, 1), good)
    meta = build_cache([good, bag], tmp_path / "c", load_windows_config(stride=10))
    (fail,) = meta["failed_bags"]
    assert fail["bag"] == str(bag) and "carries 2 message types" in fail["reason"]


def test_a_topic_listed_twice_with_the_same_type_is_read_once(tmp_path: Path, sess: Session) -> None:
    bag = two_channel_bag(tmp_path / "bag", sess, STRING, 1)
    doc = yaml.safe_load((bag / "metadata.yaml").read_text())
    topics = doc["rosbag2_bagfile_information"]["topics_with_message_count"]
    topics[2] = json.loads(json.dumps(topics[0]))  # the String entry becomes a second copy of the Image entry
    (bag / "metadata.yaml").write_text(yaml.safe_dump(doc))
    with open_bag(bag) as b:
        assert b.info.topics[LEFT].msgtype == IMAGE and b.info.topics[LEFT].count == N  # not counted twice
    g = read_glove_streams(bag, num_taxels=C, **NO_EXTRA)
    assert len(g.left) == N and g.left.read == N
    assert g.drops.as_dict() == {LEFT: {"ignored_channel": 1}}  # the file's String channel, unlisted now


# ----------------------------------------------------------------------------- a zero-byte file


@pytest.mark.parametrize("kind", ["mcap_file", "db3_file", "bag_dir"])
@pytest.mark.parametrize("salvage", [False, True])
def test_a_zero_byte_bag_says_empty_and_that_salvage_cannot_help(tmp_path: Path, sess: Session, kind: str,
                                                                 salvage: bool) -> None:
    """Before: ``truncated or corrupt ... Pass --salvage ... 0 bytes would be lost`` (and salvage read nothing)."""
    if kind == "bag_dir":
        bag = two_channel_bag(tmp_path / "bag", sess, STRING, 1)
        f = next(bag.glob("*.mcap"))
        f.write_bytes(b"")
    else:
        bag = f = tmp_path / ("empty.mcap" if kind == "mcap_file" else "empty.db3")
        f.write_bytes(b"")
    with pytest.raises(EmptyBagError) as ei:
        read_glove_streams(bag, num_taxels=C, salvage=salvage)
    msg = str(ei.value)
    assert f"storage file {f} is empty (0 bytes)" in msg and "--salvage cannot help" in msg
    assert "Pass --salvage" not in msg and ei.value.file == f


def test_the_windows_cli_names_the_empty_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "empty.mcap"
    f.write_bytes(b"")
    rc = cli.main(["windows", str(f), "--out", str(tmp_path / "c"), "--salvage"])
    err = capsys.readouterr().err
    assert rc == 1 and "is empty (0 bytes)" in err and "--salvage cannot help" in err and "Traceback" not in err
