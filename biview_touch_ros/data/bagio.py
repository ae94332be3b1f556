"""Read rosbag2 bags into numpy glove / force / wrist streams, fast, with specific errors.

Accepted inputs (:func:`open_bag`):

* a bag directory with ``metadata.yaml`` (metadata versions 4-9, mcap or sqlite3 storage, split
  bags with several files, zstd file/message compression) -- read with ``rosbags.rosbag2.Reader``;
* a single ``.mcap`` file -- read with ``rosbags`` (the ros2-profile MCAP reader) using the
  schema names stored in the file; its embedded ``rosbag2`` metadata record (custom data) is read
  with the ``mcap`` library;
* a single ``.db3`` file -- read directly with the :mod:`sqlite3` module (``topics`` /
  ``messages`` tables, embedded ``metadata`` table if present).

:func:`read_glove_streams` pulls the glove taxel topics (and optionally the calibrated force and
wrist pose topics) out of a bag in one pass and decodes the CDR payloads in batches with
:mod:`biview_touch_ros.data.cdr` (no per-message deserialization into Python objects).

Glove topics carry one of the wire types of :data:`~biview_touch_ros.stream.wire_types.WIRE_TYPES`
(decoded per kind by :func:`biview_touch_ros.data.cdr.decode_glove_batch`). Raw gloves: a taxel topic
of a wire type with ``needs_calibration`` (an integer MultiArray) holds W ADC counts per message in
wiring order (headerless: stamped with the log time); it is read as counts and converted to (N, C)
frames by the :class:`~biview_touch_ros.stream.glove_input.GloveCalibration` given (``calibration=``;
the same conversion as the node's), saturated readings counted (:attr:`TopicStream.saturated`). Such
a topic without a calibration is a :class:`CalibrationError` naming the topic and the option.

Shapes: N messages per topic, C taxels per hand. Stamps are int64 nanoseconds.

Malformed frames (skip-and-count): a message that cannot be used as a frame is dropped and counted
per topic under its reason of :data:`~biview_touch_ros.core.frame_faults.FRAME_DROP_REASONS` (the node's
names: ``wrong_encoding``, ``wrong_shape``, ``wrong_width``, ``truncated``, ``non_finite``,
``bad_stamp``, ``undecodable``, ``out_of_range``: a raw count outside the calibration's ADC
range), every other frame is kept (:attr:`TopicStream.drops`,
:attr:`GloveStreams.drops`); ``strict=True`` raises a :class:`MalformedFrameError` on the first one
instead. A truncated or corrupt MCAP file is an error unless ``salvage=True``: then the records up
to the break are read (the mcap library's non-seeking stream reader) and what was lost is reported
(:class:`SalvageReport`, :attr:`BagInfo.salvaged`).

Every failure is a :class:`BagError` subclass (a ``ValueError``) whose message says what was wrong,
where (bag, file, topic, message index or byte offset) and what was expected.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from biview_touch_ros.core.frame_faults import DropCounts
from biview_touch_ros.core.resources import load_yaml, parse_yaml
from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.data import cdr
from biview_touch_ros.stream.wire_types import INTEGER_MSG_TYPES, WIRE_TYPES, wire_of_ros_type

if TYPE_CHECKING:
    from biview_touch_ros.stream.glove_input import GloveCalibration

SESSION_KEY = "biview_touch/session"
SUPPORTED_METADATA_VERSIONS = (4, 5, 6, 7, 8, 9)
SUPPORTED_STORAGE = ("mcap", "sqlite3")
POSE_TYPE = "geometry_msgs/msg/PoseStamped"
#: glove readings (taxel and force topics): the wire types without calibration
FRAME_TYPES = tuple(w.ros_type for w in WIRE_TYPES.values() if not w.needs_calibration)
#: raw glove counts (taxel topics only; need a calibration)
INT_FRAME_TYPES = tuple(INTEGER_MSG_TYPES)
POSE_TYPES = (POSE_TYPE,)

DEFAULT_TOPICS: dict[str, str] = {
    "left": "/glove/left/taxels",
    "right": "/glove/right/taxels",
    "left_force": "/glove/left/force",
    "right_force": "/glove/right/force",
    "left_pose": "/wrist/left/pose",
    "right_pose": "/wrist/right/pose",
}


# ============================================================================= errors


class BagError(ValueError):
    """Base class of every bag-reading error in this module."""


class BagNotFoundError(BagError):
    """The given bag path does not exist."""


class MissingMetadataError(BagError):
    """A bag directory has no ``metadata.yaml``."""


class MetadataError(BagError):
    """``metadata.yaml`` (or a file's embedded metadata / session JSON) is malformed."""


class UnsupportedBagError(BagError):
    """The bag uses a metadata version, storage plugin, file type or serialization we cannot read."""


class CorruptBagError(BagError):
    """A storage file is truncated or corrupt, or a message payload cannot be decoded.

    Attributes:
        file: the storage file at fault, where it could be determined.
        offset: byte offset in ``file`` up to which it was readable, where known.
        message_index: index of the failing message (in read order of the requested topics), where known.
    """

    def __init__(
        self, msg: str, *, file: Path | None = None, offset: int | None = None, message_index: int | None = None
    ) -> None:
        super().__init__(msg)
        self.file = file
        self.offset = offset
        self.message_index = message_index


class MissingTopicError(BagError):
    """A required glove topic is absent from the bag or has no messages."""


class NoGloveTopicsError(MissingTopicError):
    """The bag holds none of the wanted glove topics (the message lists what it does hold)."""


class UnsupportedMessageTypeError(BagError):
    """A glove / force / pose topic carries a message type we do not decode."""


class AmbiguousTopicTypeError(UnsupportedMessageTypeError):
    """A wanted topic carries two or more message types that its role could decode (which one is the glove?)."""


class EmptyBagError(CorruptBagError):
    """Every storage file of the bag is empty (0 bytes): nothing was recorded, nothing can be salvaged."""


class CalibrationError(UnsupportedMessageTypeError):
    """A raw (integer) glove topic without a calibration, or with one that does not fit its type."""


class MalformedFrameError(BagError):
    """A message that cannot be used as a frame (raised only with ``strict=True``; otherwise dropped and counted).

    Attributes:
        reason: its drop reason (:data:`~biview_touch_ros.core.frame_faults.FRAME_DROP_REASONS`).
        topic: the topic it was read from.
        message_index: its index among the topic's messages (read order).
    """

    def __init__(self, msg: str, *, reason: str = "undecodable", topic: str = "",
                 message_index: int | None = None) -> None:
        super().__init__(msg)
        self.reason = reason
        self.topic = topic
        self.message_index = message_index


class TaxelWidthError(MalformedFrameError):
    """A frame's taxel count (``wrong_width``) or image shape (``wrong_shape``) does not match the hand layout."""


class WrongEncodingError(MalformedFrameError):
    """A glove Image is not ``32FC1``."""


class NonFiniteFrameError(MalformedFrameError):
    """A frame holds NaN / inf values."""


class CorruptFrameError(CorruptBagError, MalformedFrameError):
    """A message payload that cannot be decoded (``truncated``, ``bad_stamp``, ``undecodable``)."""

    def __init__(self, msg: str, *, reason: str, topic: str, topic_index: int | None, file: Path | None = None,
                 message_index: int | None = None) -> None:
        CorruptBagError.__init__(self, msg, file=file, message_index=message_index)
        self.reason = reason
        self.topic = topic
        self.topic_index = topic_index


_STRICT_ERRORS: dict[str, type[MalformedFrameError]] = {
    "wrong_encoding": WrongEncodingError, "wrong_shape": TaxelWidthError, "wrong_width": TaxelWidthError,
    "non_finite": NonFiniteFrameError, "out_of_range": MalformedFrameError,
}


# ============================================================================= bag info


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a bag: name, message type, message count."""

    name: str
    msgtype: str
    count: int


@dataclass(frozen=True)
class ChannelInfo:
    """One message type of a topic as stored: topic, type, message count, and whether the bag's index lists it.

    ``listed=False``: a channel of an MCAP file that the bag's ``metadata.yaml`` does not list (the
    rosbag2 reader never returns its messages); reported, never silently lost.
    """

    topic: str
    msgtype: str
    count: int
    listed: bool = True


def _merge_channels(rows: Iterable[tuple[str, str, int, bool]]) -> tuple[ChannelInfo, ...]:
    """One :class:`ChannelInfo` per (topic, type, listed), counts summed, in first-seen order."""
    merged: dict[tuple[str, str, bool], int] = {}
    for topic, msgtype, count, listed in rows:
        key = (str(topic), str(msgtype), bool(listed))
        merged[key] = merged.get(key, 0) + int(count)
    return tuple(ChannelInfo(t, m, n, lst) for (t, m, lst), n in merged.items())


def _topics_of(channels: Sequence[ChannelInfo]) -> dict[str, TopicInfo]:
    """The topics the reader returns (listed channels): one type, or the types joined by `` + ``."""
    types: dict[str, list[str]] = {}
    counts: dict[str, int] = {}
    for c in channels:
        if c.listed:
            types.setdefault(c.topic, [])
            if c.msgtype not in types[c.topic]:
                types[c.topic].append(c.msgtype)
            counts[c.topic] = counts.get(c.topic, 0) + c.count
    return {t: TopicInfo(t, " + ".join(sorted(ms)), counts[t]) for t, ms in types.items()}


@dataclass(frozen=True)
class BagInfo:
    """What a bag holds.

    Attributes:
        path: the bag directory or file as given.
        storage: ``"mcap"`` or ``"sqlite3"``.
        metadata_version: rosbag2 metadata version (``None`` for a single file without embedded metadata).
        files: the storage files, in read order.
        topics: topic name -> :class:`TopicInfo`.
        start_ns, end_ns: first / last log time (ns); 0 for an empty bag.
        message_count: messages over all topics.
        compression: ``"file:zstd"``, ``"message:zstd"`` or ``""``.
        custom_data: the metadata ``custom_data`` mapping (str -> str).
        session: the parsed ``biview_touch/session`` JSON, or ``None`` when absent.
        size_bytes: total size of the storage files.
        salvaged: one :class:`SalvageReport` per storage file read only up to a break (``salvage=True``).
        channels: every (topic, type) stored, with counts (:class:`ChannelInfo`; ``listed=False``: not readable).
    """

    path: Path
    storage: str
    metadata_version: int | None
    files: tuple[Path, ...]
    topics: dict[str, TopicInfo]
    start_ns: int
    end_ns: int
    message_count: int
    compression: str = ""
    custom_data: dict[str, str] = field(default_factory=dict)
    session: dict[str, Any] | None = None
    size_bytes: int = 0
    salvaged: tuple[SalvageReport, ...] = ()
    channels: tuple[ChannelInfo, ...] = ()

    @property
    def duration_ns(self) -> int:
        """``end_ns - start_ns`` (0 for an empty bag)."""
        return max(0, self.end_ns - self.start_ns)

    def describe_topics(self) -> str:
        """One ``name [type] (n msgs)`` entry per topic, comma separated (for error messages)."""
        if not self.topics:
            return "(no topics)"
        return ", ".join(f"{t.name} [{t.msgtype}] ({t.count} msgs)" for t in self.topics.values())


@dataclass(frozen=True)
class SalvageReport:
    """What salvaging one truncated / corrupt MCAP file recovered and lost.

    Attributes:
        file: the storage file.
        size_bytes: its size.
        intact_bytes: byte offset after the last record read intact (the rest is lost).
        messages: messages recovered from it (all topics).
        last_log_ns: log time of the last recovered message (``None``: none recovered).
        error: why reading stopped.
        expected_messages: the bag's message count per its metadata.yaml (``None``: unknown).
    """

    file: Path
    size_bytes: int
    intact_bytes: int
    messages: int
    last_log_ns: int | None
    error: str
    expected_messages: int | None = None

    @property
    def lost_bytes(self) -> int:
        """Bytes after the break."""
        return max(0, self.size_bytes - self.intact_bytes)

    def as_dict(self) -> dict[str, Any]:
        """JSON-able record (the offline tools' ``salvaged`` summary entry)."""
        return {"file": str(self.file), "size_bytes": self.size_bytes, "intact_bytes": self.intact_bytes,
                "lost_bytes": self.lost_bytes, "messages_recovered": self.messages,
                "expected_messages": self.expected_messages, "last_good_log_ns": self.last_log_ns,
                "error": self.error}

    def line(self) -> str:
        """One human line: what was recovered and lost."""
        last = "none" if self.last_log_ns is None else f"{self.last_log_ns} ns"
        exp = f" of {self.expected_messages}" if self.expected_messages is not None else ""
        return (f"salvaged {self.file}: {self.messages}{exp} messages recovered up to byte {self.intact_bytes} of "
                f"{self.size_bytes} ({self.lost_bytes} bytes lost, last good log time {last}; {self.error})")


def _parse_session(custom: dict[str, str], where: str) -> dict[str, Any] | None:
    raw = custom.get(SESSION_KEY)
    if raw is None:
        return None
    try:
        value = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise MetadataError(f"{where}: custom_data[{SESSION_KEY!r}] is not valid JSON ({exc})") from None
    if not isinstance(value, dict):
        raise MetadataError(
            f"{where}: custom_data[{SESSION_KEY!r}] must be a JSON object, got {type(value).__name__}"
        )
    return value


def _custom_from_yaml_text(text: str, where: str) -> tuple[int | None, dict[str, str]]:
    """(version, custom_data) from a serialized rosbag2 metadata YAML (embedded in a file)."""
    doc = parse_yaml(text, f"{where}: embedded rosbag2 metadata", MetadataError) or {}
    if isinstance(doc, dict) and "rosbag2_bagfile_information" in doc:
        doc = doc["rosbag2_bagfile_information"]
    if not isinstance(doc, dict):
        return None, {}
    version = doc.get("version")
    custom = doc.get("custom_data") or {}
    return (int(version) if isinstance(version, int) else None), {str(k): str(v) for k, v in custom.items()}


# ============================================================================= diagnosis of corrupt files


def _scan_mcap(path: Path) -> tuple[bool, int, int, str]:
    """Read an MCAP file record by record; ``(ok, good_offset, messages, detail)``.

    ``good_offset`` is the byte offset after the last record read intact.
    """
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    n = 0
    good = 0
    with path.open("rb") as f:
        try:
            for rec in StreamReader(f, validate_crcs=True).records:
                good = f.tell()
                if isinstance(rec, Message):
                    n += 1
        except Exception as exc:  # noqa: BLE001 - any parse failure is the diagnosis we report
            return False, good, n, _mcap_break(exc)
    return True, good, n, ""


def _mcap_break(exc: BaseException) -> str:
    """Why an MCAP record stream stopped, in words."""
    name = type(exc).__name__
    if name == "EndOfFile":
        return "EndOfFile: the file ends inside a record (truncated)"
    detail = str(exc)
    return f"{name}: {detail}" if detail else name


def _scan_sqlite(path: Path) -> tuple[bool, str]:
    """Open a .db3 with sqlite3 and read every message row; ``(ok, detail)``."""
    try:
        con = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
        try:
            con.execute("SELECT count(*) FROM topics").fetchone()
            for _ in con.execute("SELECT topic_id, timestamp, length(data) FROM messages"):
                pass
        finally:
            con.close()
    except sqlite3.Error as exc:
        return False, f"{type(exc).__name__}: {exc}"
    return True, ""


def _diagnose(files: Sequence[Path], cause: BaseException, what: str, message_index: int | None) -> CorruptBagError:
    """Find which storage file is damaged and build the error naming it."""
    for f in files:
        if not f.exists():
            return CorruptBagError(f"{what}: storage file {f} is missing", file=f, message_index=message_index)
        if f.stat().st_size == 0:
            rest = " (--salvage reads the bag's other storage files)" if len(files) > 1 else ""
            return CorruptBagError(f"{what}: storage file {f} is empty (0 bytes): nothing was recorded into it{rest}",
                                   file=f, offset=0, message_index=message_index)
        if f.suffix == ".mcap":
            ok, offset, n, detail = _scan_mcap(f)
            if not ok:
                size = f.stat().st_size
                return CorruptBagError(
                    f"{what}: MCAP file {f} is truncated or corrupt: readable up to byte offset {offset} of "
                    f"{size} ({n} messages intact before it); {detail}. Expected a complete MCAP file ending in "
                    "a footer -- was the recording interrupted? Pass --salvage (salvage=True) to read the intact "
                    f"part: {size - offset} bytes would be lost",
                    file=f, offset=offset, message_index=message_index,
                )
        elif f.suffix == ".db3":
            ok, detail = _scan_sqlite(f)
            if not ok:
                return CorruptBagError(
                    f"{what}: sqlite3 file {f} is truncated or corrupt ({detail}); expected a rosbag2 sqlite3 "
                    "database with 'topics' and 'messages' tables",
                    file=f, message_index=message_index,
                )
    where = f" at message #{message_index}" if message_index is not None else ""
    names = ", ".join(str(f) for f in files)
    hint = "; pass --salvage (salvage=True) to read the records that are intact" if any(
        f.suffix == ".mcap" for f in files) else ""
    return CorruptBagError(
        f"{what}: cannot read the bag{where} ({type(cause).__name__}: {cause}); storage files: {names}{hint}",
        file=files[0] if len(files) == 1 else None, message_index=message_index,
    )


# ============================================================================= backends


class _RosbagsBackend:
    """A bag directory or a single .mcap file, read with ``rosbags.rosbag2.Reader``."""

    def __init__(self, path: Path, files: Sequence[Path]) -> None:
        from rosbags.rosbag2 import Reader

        self.files = tuple(files)
        self._path = path
        try:
            self._reader = Reader(path)
            self._reader.open()
        except Exception as exc:  # noqa: BLE001 - rosbags raises ReaderError, apsw / OS / struct errors
            raise _diagnose(self.files, exc, f"bag {path}", None) from exc

    def topics(self) -> dict[str, TopicInfo]:
        out: dict[str, TopicInfo] = {}
        for name, info in self._reader.topics.items():
            msgtype = info.msgtype or " + ".join(sorted({c.msgtype for c in info.connections}))
            out[name] = TopicInfo(name, msgtype, int(info.msgcount))
        return out

    def channels(self) -> tuple[ChannelInfo, ...]:
        """The storage files' channels; one that no metadata entry maps (rosbags' rule) is ``listed=False``."""
        listed = list(self._reader.connections)
        st = self._reader.storage
        stored = [c for s in (getattr(st, "storages", None) or [st]) for c in getattr(s, "connections", ())]
        return _merge_channels((c.topic, c.msgtype, int(c.msgcount), any(_same_channel(c, y) for y in listed))
                               for c in stored or listed)

    def span(self) -> tuple[int, int, int]:
        n = int(self._reader.message_count)
        if n == 0:
            return 0, 0, 0
        return int(self._reader.start_time), int(self._reader.end_time) - 1, n

    def raw(self, topics: Mapping[str, str | None]) -> Iterator[tuple[str, int, bytes]]:
        conns = [c for c in self._reader.connections if c.topic in topics and topics[c.topic] in (None, c.msgtype)]
        if not conns:
            return
        for conn, log_ns, data in self._reader.messages(connections=conns):
            yield conn.topic, log_ns, data

    def close(self) -> None:
        with suppress(Exception):
            self._reader.close()


def _same_channel(stored: Any, listed: Any) -> bool:
    """Whether rosbags maps a storage file's connection to a metadata connection (topic, type, QoS, type hash)."""
    return (stored.topic == listed.topic and stored.msgtype == listed.msgtype and stored.ext == listed.ext
            and (not stored.digest or not listed.digest or stored.digest == listed.digest))


class _SqliteBackend:
    """A single rosbag2 ``.db3`` file read with the :mod:`sqlite3` module."""

    def __init__(self, path: Path) -> None:
        self.files = (path,)
        self._path = path
        try:
            self._con = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
            tables = {r[0] for r in self._con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        except sqlite3.Error as exc:
            raise CorruptBagError(
                f"sqlite3 file {path} is truncated or corrupt ({type(exc).__name__}: {exc}); expected a rosbag2 "
                "sqlite3 database",
                file=path,
            ) from exc
        if not {"topics", "messages"} <= tables:
            self._con.close()
            raise CorruptBagError(
                f"{path} is a sqlite3 database but not a rosbag2 bag: tables {sorted(tables)}, expected 'topics' "
                "and 'messages'",
                file=path,
            )
        self._tables = tables
        try:
            rows = self._con.execute("SELECT id, name, type, serialization_format FROM topics ORDER BY id").fetchall()
            stats = self._con.execute(
                "SELECT topic_id, COUNT(*), MIN(timestamp), MAX(timestamp) FROM messages GROUP BY topic_id"
            ).fetchall()
        except sqlite3.Error as exc:
            self._con.close()
            raise CorruptBagError(f"sqlite3 file {path} is corrupt ({type(exc).__name__}: {exc})", file=path) from exc
        bad = sorted({fmt for _, _, _, fmt in rows if fmt != "cdr"})
        if bad:
            self._con.close()
            raise UnsupportedBagError(f"{path}: serialization format(s) {bad} not supported, expected 'cdr'")
        by_id = {cid: (n, lo, hi) for cid, n, lo, hi in stats}
        self._ids: dict[str, list[int]] = {}
        self._topics: dict[str, TopicInfo] = {}
        for cid, name, msgtype, _ in rows:
            self._ids.setdefault(name, []).append(cid)
            prev = self._topics.get(name)
            count = by_id.get(cid, (0, 0, 0))[0] + (prev.count if prev else 0)
            self._topics[name] = TopicInfo(name, msgtype, count)
        lows = [lo for n, lo, _ in by_id.values() if n]
        highs = [hi for n, _, hi in by_id.values() if n]
        total = sum(n for n, _, _ in by_id.values())
        self._span = (min(lows), max(highs), total) if total else (0, 0, 0)
        self._id_topic = {cid: name for cid, name, _, _ in rows}
        self._id_type = {cid: msgtype for cid, _, msgtype, _ in rows}
        self._channels = _merge_channels((name, msgtype, by_id.get(cid, (0, 0, 0))[0], True)
                                         for cid, name, msgtype, _ in rows)
        self._topics = _topics_of(self._channels)

    def channels(self) -> tuple[ChannelInfo, ...]:
        return self._channels

    def embedded_metadata(self) -> tuple[int | None, dict[str, str]]:
        if "metadata" not in self._tables:
            return None, {}
        row = self._con.execute("SELECT metadata_version, metadata FROM metadata ORDER BY id DESC LIMIT 1").fetchone()
        if row is None:
            return None, {}
        version, custom = _custom_from_yaml_text(row[1], f"sqlite3 file {self._path}")
        return (version if version is not None else int(row[0])), custom

    def topics(self) -> dict[str, TopicInfo]:
        return dict(self._topics)

    def span(self) -> tuple[int, int, int]:
        return self._span

    def raw(self, topics: Mapping[str, str | None]) -> Iterator[tuple[str, int, bytes]]:
        ids = [cid for t, mt in topics.items() for cid in self._ids.get(t, []) if mt in (None, self._id_type[cid])]
        if not ids:
            return
        marks = ",".join("?" * len(ids))
        cur = self._con.execute(
            f"SELECT topic_id, timestamp, data FROM messages WHERE topic_id IN ({marks}) ORDER BY timestamp, id", ids
        )
        id_topic = self._id_topic
        for cid, log_ns, data in cur:
            yield id_topic[cid], log_ns, data

    def close(self) -> None:
        with suppress(sqlite3.Error):
            self._con.close()


class _SalvageMcapBackend:
    """MCAP storage file(s) read record by record up to the first break (``salvage=True``).

    Uses the mcap library's non-seeking :class:`~mcap.stream_reader.StreamReader` (no summary,
    footer or index needed): every record before the break (a truncated tail, a bad CRC) is read,
    what follows is lost and reported in :attr:`reports`. Messages are yielded in log-time order.

    Args:
        path: the bag as given.
        files: its MCAP storage files, in read order.
        message_compression: per-message zstd (rosbag2 ``compression_mode: message``).
        expected_messages: the bag's message count per its metadata (for the report).
    """

    def __init__(self, path: Path, files: Sequence[Path], *, message_compression: bool = False,
                 expected_messages: int | None = None) -> None:
        self.files = tuple(files)
        self._path = path
        self._zstd = message_compression
        self._topics: dict[str, TopicInfo] = {}
        self.custom: tuple[int | None, dict[str, str]] = (None, {})
        self.reports: list[SalvageReport] = []
        lo, hi, total = None, None, 0
        counts: dict[str, int] = {}
        types: dict[str, str] = {}
        self._per_type: dict[tuple[str, str], int] = {}
        for f in self.files:
            n, last = 0, None
            for _, _, log_ns, _ in self._records(f, None, types, counts):
                n += 1
                last = log_ns if last is None else max(last, log_ns)
            if last is not None:
                first = self._first_log
                lo = first if lo is None else min(lo, first)
                hi = last if hi is None else max(hi, last)
            total += n
            ok, good, detail = self._last_scan
            listed = None if not ok else _mcap_summary_count(f)
            if ok and listed is not None and listed > n:  # the stream went on past damaged records
                detail = (f"damaged records skipped: the stream reader recovered {n} of the {listed} messages "
                          "the file's summary lists")
                ok = False
            if not ok:
                self.reports.append(SalvageReport(f, f.stat().st_size, good, n, last, detail,
                                                  listed if listed is not None else expected_messages))
        self._channels = _merge_channels((t, m, n, True) for (t, m), n in self._per_type.items())
        self._topics = _topics_of(self._channels)
        self._span = (lo, hi, total) if total else (0, 0, 0)

    def channels(self) -> tuple[ChannelInfo, ...]:
        return self._channels

    def _records(self, f: Path, want: Mapping[str, str | None] | None, types: dict[str, str],
                 counts: dict[str, int]) -> Iterator[tuple[str, str, int, bytes]]:
        """(topic, msgtype, log_ns, payload) of the intact messages of ``f``.

        Afterwards ``_last_scan`` is ``(intact, byte offset after the last intact record, why it stopped)``
        and ``_first_log`` the smallest log time seen.
        """
        from mcap.records import Channel, Message, Metadata, Schema
        from mcap.stream_reader import StreamReader

        schemas: dict[int, str] = {}
        channels: dict[int, tuple[str, str]] = {}
        good = 0
        self._last_scan: tuple[bool, int, str] = (True, 0, "")
        self._first_log: int | None = None
        with f.open("rb") as fh:
            try:
                for rec in StreamReader(fh, validate_crcs=True).records:
                    good = fh.tell()
                    if isinstance(rec, Message):
                        topic, msgtype = channels.get(rec.channel_id, ("", ""))
                        if not topic:
                            continue
                        counts[topic] = counts.get(topic, 0) + 1
                        if want is None:
                            self._per_type[(topic, msgtype)] = self._per_type.get((topic, msgtype), 0) + 1
                        if self._first_log is None or rec.log_time < self._first_log:
                            self._first_log = int(rec.log_time)
                        if want is None or (topic in want and want[topic] in (None, msgtype)):
                            data = rec.data
                            if self._zstd and want is not None:
                                data = _zstd_decompress(data)
                            yield topic, msgtype, int(rec.log_time), data
                    elif isinstance(rec, Schema):
                        schemas[rec.id] = rec.name
                    elif isinstance(rec, Channel):
                        if rec.message_encoding != "cdr":
                            raise UnsupportedBagError(f"{f}: channel {rec.topic} has message encoding "
                                                      f"{rec.message_encoding!r}, expected 'cdr'")
                        channels[rec.id] = (rec.topic, schemas.get(rec.schema_id, ""))
                        types.setdefault(rec.topic, schemas.get(rec.schema_id, ""))
                    elif isinstance(rec, Metadata) and rec.name == "rosbag2" and "serialized_metadata" in rec.metadata:
                        with suppress(MetadataError):
                            self.custom = _custom_from_yaml_text(rec.metadata["serialized_metadata"],
                                                                 f"MCAP file {f}")
            except BagError:
                raise
            except Exception as exc:  # noqa: BLE001 - the break: a truncated tail, a bad CRC, a garbled record
                self._last_scan = (False, good, _mcap_break(exc))
        if self._last_scan[0]:
            self._last_scan = (True, good, "")

    def topics(self) -> dict[str, TopicInfo]:
        return dict(self._topics)

    def span(self) -> tuple[int, int, int]:
        return self._span

    def raw(self, topics: Mapping[str, str | None]) -> Iterator[tuple[str, int, bytes]]:
        want = dict(topics)
        if not want:
            return
        out: list[tuple[int, int, str, bytes]] = []
        k = 0
        for f in self.files:
            for topic, _, log_ns, data in self._records(f, want, {}, {}):
                out.append((log_ns, k, topic, data))
                k += 1
        out.sort(key=lambda m: (m[0], m[1]))
        for log_ns, _, topic, data in out:
            yield topic, log_ns, data

    def close(self) -> None:
        pass


def _mcap_summary_count(f: Path) -> int | None:
    """Messages an MCAP file's summary (statistics record) lists, None when it has none / is unreadable."""
    from mcap.reader import make_reader

    try:
        with f.open("rb") as fh:
            summary = make_reader(fh).get_summary()
    except Exception:  # noqa: BLE001 - a damaged or missing summary: unknown
        return None
    stats = summary.statistics if summary is not None else None
    return int(stats.message_count) if stats is not None else None


def _zstd_decompress(data: bytes) -> bytes:
    import zstandard

    return zstandard.ZstdDecompressor().decompressobj().decompress(data)


def _mcap_embedded_metadata(path: Path) -> tuple[int | None, dict[str, str]]:
    """(version, custom_data) from the ``rosbag2`` metadata record of an MCAP file, if any."""
    from mcap.reader import make_reader

    with path.open("rb") as f:
        for rec in make_reader(f).iter_metadata():
            if rec.name == "rosbag2" and "serialized_metadata" in rec.metadata:
                return _custom_from_yaml_text(rec.metadata["serialized_metadata"], f"MCAP file {path}")
    return None, {}


# ============================================================================= open_bag


def _load_metadata_yaml(bagdir: Path) -> dict[str, Any]:
    meta_path = bagdir / "metadata.yaml"
    if not meta_path.is_file():
        present = sorted(p.name for p in bagdir.iterdir())[:20]
        storage = [n for n in present if n.endswith((".mcap", ".db3"))]
        hint = (
            f"; it holds storage file(s) {storage}: pass one of them directly, or recreate the metadata with "
            "`ros2 bag reindex`"
            if storage
            else ""
        )
        raise MissingMetadataError(
            f"bag directory {bagdir} has no metadata.yaml (expected a rosbag2 bag directory; contents: "
            f"{present or 'empty'}){hint}"
        )
    doc = load_yaml(meta_path, MetadataError)
    if not isinstance(doc, dict) or not isinstance(doc.get("rosbag2_bagfile_information"), dict):
        raise MetadataError(f"{meta_path}: expected a top-level 'rosbag2_bagfile_information' mapping")
    info = doc["rosbag2_bagfile_information"]
    for key in ("version", "storage_identifier", "relative_file_paths", "topics_with_message_count"):
        if key not in info:
            raise MetadataError(f"{meta_path}: rosbag2_bagfile_information has no '{key}' key")
    version = info["version"]
    if not isinstance(version, int) or version not in SUPPORTED_METADATA_VERSIONS:
        raise UnsupportedBagError(
            f"{meta_path}: metadata version {version!r} not supported, expected one of "
            f"{SUPPORTED_METADATA_VERSIONS[0]}-{SUPPORTED_METADATA_VERSIONS[-1]}"
        )
    if info["storage_identifier"] not in SUPPORTED_STORAGE:
        raise UnsupportedBagError(
            f"{meta_path}: storage plugin {info['storage_identifier']!r} not supported, expected one of "
            f"{list(SUPPORTED_STORAGE)}"
        )
    formats = sorted({str((t.get("topic_metadata") or {}).get("serialization_format"))
                      for t in info["topics_with_message_count"] or []} - {"cdr"})
    if formats:
        raise UnsupportedBagError(f"{meta_path}: serialization format(s) {formats} not supported, expected 'cdr'")
    mode = str(info.get("compression_mode") or "").lower()
    fmt = str(info.get("compression_format") or "")
    if mode not in ("", "none") and fmt != "zstd":
        raise UnsupportedBagError(f"{meta_path}: compression format {fmt!r} not supported, expected 'zstd'")
    return info


class Bag:
    """An open bag (directory or single file). Use as a context manager; see :func:`open_bag`.

    ``salvage=True``: a truncated or corrupt MCAP storage file is read up to its break
    (:class:`_SalvageMcapBackend`; :attr:`BagInfo.salvaged` reports what was lost) instead of raising.
    """

    def __init__(self, path: str | Path, *, salvage: bool = False) -> None:
        path = Path(path)
        if not path.exists():
            raise BagNotFoundError(f"bag not found: {path} (expected a rosbag2 directory, a .mcap or a .db3 file)")
        self.path = path
        self.salvage = bool(salvage)
        self.chosen: dict[str, _TopicChoice] = {}  # topic -> the type read_glove_streams reads from it
        self._expected: int | None = None
        self._msg_zstd = False
        self._compression = ""
        self._backend: _RosbagsBackend | _SqliteBackend | _SalvageMcapBackend
        if path.is_dir():
            storage, files, version, custom = self._open_dir()
        elif path.suffix == ".mcap":
            storage, files, version, custom = self._open_mcap()
        elif path.suffix == ".db3":
            storage, files = "sqlite3", (path,)
            _refuse_empty(path, files)
            self._backend = _SqliteBackend(path)
            version, custom = self._backend.embedded_metadata()
        else:
            raise UnsupportedBagError(
                f"{path}: not a bag (expected a rosbag2 directory with metadata.yaml, a .mcap or a .db3 file; "
                f"got a file with suffix {path.suffix!r})"
            )
        try:
            session = _parse_session(custom, f"bag {path}")
        except MetadataError:
            self._backend.close()
            raise
        self._storage, self._version, self._custom, self._session = storage, version, custom, session
        self._set_info(files)

    def _open_dir(self) -> tuple[str, tuple[Path, ...], int | None, dict[str, str]]:
        """A bag directory: its metadata.yaml, storage files and backend (salvage reader if allowed and needed)."""
        path = self.path
        meta = _load_metadata_yaml(path)
        storage = str(meta["storage_identifier"])
        files = tuple(path / Path(str(p)).name for p in meta["relative_file_paths"])
        missing = [str(f) for f in files if not f.exists()]
        if missing:
            raise CorruptBagError(f"bag {path}: metadata.yaml lists storage file(s) that do not exist: {missing}",
                                  file=Path(missing[0]))
        _refuse_empty(path, files)
        mode = str(meta.get("compression_mode") or "").lower()
        if mode and mode != "none":
            self._compression = f"{mode}:{meta.get('compression_format') or '?'}"
        custom = {str(k): str(v) for k, v in (meta.get("custom_data") or {}).items()}
        self._msg_zstd = mode == "message"
        with suppress(TypeError, ValueError):
            self._expected = int(meta.get("message_count"))
        try:
            self._backend = _RosbagsBackend(path, files)
        except CorruptBagError:
            if not self._can_salvage(storage, files):
                raise
            self._backend = self._salvage_backend(files)
        return storage, files, int(meta["version"]), custom

    def _open_mcap(self) -> tuple[str, tuple[Path, ...], int | None, dict[str, str]]:
        """A single .mcap file: its backend and embedded metadata (salvage reader if allowed and needed)."""
        path = self.path
        storage, files = "mcap", (path,)
        _refuse_empty(path, files)
        try:
            self._backend = _RosbagsBackend(path, files)
            try:
                version, custom = _mcap_embedded_metadata(path)
            except MetadataError:
                self._backend.close()
                raise
            except Exception as exc:  # noqa: BLE001 - mcap library errors on a damaged summary
                self._backend.close()
                raise _diagnose(files, exc, f"bag {path}", None) from exc
        except CorruptBagError:
            if not self._can_salvage(storage, files):
                raise
            backend = self._salvage_backend(files)
            self._backend = backend
            version, custom = backend.custom
        return storage, files, version, custom

    def _set_info(self, files: tuple[Path, ...]) -> None:
        start, end, count = self._backend.span()
        channels = self._backend.channels()
        self.info = BagInfo(
            path=self.path,
            storage=self._storage,
            metadata_version=self._version,
            files=files,
            topics=self._backend.topics() if not any(c.listed for c in channels) else _topics_of(channels),
            start_ns=start,
            end_ns=end,
            message_count=count,
            compression=self._compression,
            custom_data=self._custom,
            session=self._session,
            size_bytes=sum(f.stat().st_size for f in files if f.exists()),
            salvaged=tuple(getattr(self._backend, "reports", ())),
            channels=channels,
        )

    def _can_salvage(self, storage: str, files: Sequence[Path]) -> bool:
        return self.salvage and storage == "mcap" and all(f.suffix == ".mcap" and f.exists() for f in files)

    def _salvage_backend(self, files: Sequence[Path]) -> _SalvageMcapBackend:
        return _SalvageMcapBackend(self.path, files, message_compression=self._msg_zstd,
                                   expected_messages=self._expected)

    @property
    def salvaging(self) -> bool:
        """Whether the bag is read by the salvage reader (a damaged MCAP, ``salvage=True``)."""
        return isinstance(self._backend, _SalvageMcapBackend)

    def messages(self, topics: Iterable[str] | Mapping[str, str | None]) -> Iterator[tuple[str, int, bytes]]:
        """Yield ``(topic, log_time_ns, payload)`` for the given topics in log-time order.

        ``topics``: names (every type stored under them), or topic -> the message type to read (None: every type).

        Raises:
            CorruptBagError: naming the damaged file and the index of the failing message.
        """
        n = 0
        wanted = dict(topics) if isinstance(topics, Mapping) else dict.fromkeys(topics)
        try:
            for item in self._backend.raw(wanted):
                yield item
                n += 1
        except BagError:
            raise
        except Exception as exc:  # noqa: BLE001 - storage libraries raise many unrelated error types
            raise _diagnose(self.info.files, exc, f"bag {self.path}", n) from exc

    def read_all(self, topics: Iterable[str] | Mapping[str, str | None]) -> list[tuple[str, int, bytes]]:
        """Every ``(topic, log_time_ns, payload)`` of ``topics`` (see :meth:`messages`); with ``salvage``, a read
        that breaks mid-way (a damaged chunk behind an intact summary) is redone by the salvage reader."""
        wanted = dict(topics) if isinstance(topics, Mapping) else dict.fromkeys(topics)
        try:
            return list(self.messages(wanted))
        except CorruptBagError:
            if self.salvaging or not self._can_salvage(self._storage, self.info.files):
                raise
        self._backend.close()
        self._backend = self._salvage_backend(self.info.files)
        self._set_info(self.info.files)
        return list(self.messages(wanted))

    def close(self) -> None:
        """Release the storage files."""
        self._backend.close()

    def __enter__(self) -> Bag:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _refuse_empty(path: Path, files: Sequence[Path]) -> None:
    """Every storage file 0 bytes: an :class:`EmptyBagError` (salvage has no intact part to read either)."""
    if files and all(f.exists() and f.stat().st_size == 0 for f in files):
        names = ", ".join(str(f) for f in files)
        raise EmptyBagError(
            f"bag {path}: storage file{'s' if len(files) > 1 else ''} {names} {'are' if len(files) > 1 else 'is'} "
            "empty (0 bytes): nothing was recorded into it (the recorder stopped before writing, or a copy "
            "failed); --salvage cannot help, there is no intact part to read -- record or copy the bag again",
            file=files[0], offset=0)


def open_bag(path: str | Path, *, salvage: bool = False) -> Bag:
    """Open a bag directory (metadata v4-9, mcap/sqlite3, split) or a single .mcap / .db3 file.

    ``salvage``: read a truncated / corrupt MCAP file up to its break (see :class:`Bag`).
    """
    return Bag(path, salvage=salvage)


def bag_info(path: str | Path) -> BagInfo:
    """:class:`BagInfo` of a bag without reading its messages."""
    with open_bag(path) as bag:
        return bag.info


# ============================================================================= glove streams


@dataclass
class TopicStream:
    """One decoded topic.

    Attributes:
        topic, msgtype: where it came from.
        stamps_ns: (N,) int64 sample time: ``header.stamp`` (Image, PoseStamped) or the log time
            (the MultiArrays, which have no header); see ``stamp_source``.
        log_ns: (N,) int64 bag log (receive) time.
        values: (N, C) float32 taxel frames (a raw glove's: calibrated), or (N, 7) float64 poses
            ``[x, y, z, qx, qy, qz, qw]``.
        stamp_source: ``"header"`` or ``"log_time"``.
        read: messages read from the bag (before dropping malformed ones).
        nonfinite_dropped: messages skipped because they held NaN or inf (= ``drops["non_finite"]``).
        drops: messages skipped, per reason (:data:`~biview_touch_ros.core.frame_faults.FRAME_DROP_REASONS`).
        drop_examples: per reason, what was wrong with its first dropped message and where.
        dropped_index: (D,) int64 index (among the topic's messages) of every dropped message, ascending.
        calibration: the calibration file that converted a raw glove's counts (None: not raw).
        saturated: calibrated taxel readings (of the kept frames) at/above their saturation count.
        ignored_channels: the topic's channels not read (``{"topic", "msgtype", "messages", "listed"}``:
            another message type, or an MCAP channel metadata.yaml does not list); counted in ``drops`` as
            ``ignored_channel``.
    """

    topic: str
    msgtype: str
    stamps_ns: np.ndarray
    log_ns: np.ndarray
    values: np.ndarray
    stamp_source: str
    read: int
    nonfinite_dropped: int
    drops: dict[str, int] = field(default_factory=dict)
    drop_examples: dict[str, str] = field(default_factory=dict)
    dropped_index: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    calibration: str | None = None
    saturated: int = 0
    ignored_channels: list[dict[str, Any]] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.stamps_ns.shape[0])

    def stats(self) -> dict[str, Any]:
        """JSON-able summary (counts, drops per reason, stamp source, first/last stamp)."""
        return {
            "topic": self.topic,
            "msgtype": self.msgtype,
            "read": self.read,
            "kept": len(self),
            "nonfinite_dropped": self.nonfinite_dropped,
            "dropped": dict(self.drops),
            "stamp_source": self.stamp_source,
            **({"ignored_channels": list(self.ignored_channels)} if self.ignored_channels else {}),
            "first_stamp_ns": int(self.stamps_ns[0]) if len(self) else None,
            "last_stamp_ns": int(self.stamps_ns[-1]) if len(self) else None,
            **({"calibration": self.calibration, "saturated_readings": self.saturated}
               if self.calibration is not None else {}),
        }


@dataclass
class GloveStreams:
    """Decoded glove, force and wrist streams of one bag.

    Attributes:
        info: the bag's :class:`BagInfo` (``info.salvaged``: what a salvaged read lost).
        left, right: taxel streams (N_l, C) / (N_r, C) float32.
        left_force, right_force: calibrated force streams (newtons per taxel), or ``None`` if the
            bag has no such topic (or it was not requested).
        left_pose, right_pose: wrist pose streams (N, 7) float64, or ``None``.
        missing: roles whose optional topic the bag lacks, e.g. ``["left_pose"]``.
    """

    info: BagInfo
    left: TopicStream
    right: TopicStream
    left_force: TopicStream | None = None
    right_force: TopicStream | None = None
    left_pose: TopicStream | None = None
    right_pose: TopicStream | None = None
    missing: list[str] = field(default_factory=list)

    def _streams(self) -> list[TopicStream]:
        """Each decoded topic once (a topic serving two roles is one stream), in role order."""
        out: list[TopicStream] = []
        for role in DEFAULT_TOPICS:
            st = getattr(self, role)
            if st is not None and all(st is not o for o in out):
                out.append(st)
        return out

    @property
    def drops(self) -> DropCounts:
        """Messages dropped per topic and reason (``{topic: {reason: n}}`` via :meth:`DropCounts.as_dict`)."""
        counts = DropCounts()
        for st in self._streams():
            for reason, n in st.drops.items():
                counts.add(st.topic, reason, n)
        return counts

    def drop_examples(self) -> dict[str, dict[str, str]]:
        """Per topic and reason, what was wrong with the first dropped message and where."""
        return {st.topic: dict(st.drop_examples) for st in self._streams() if st.drop_examples}

    def stats(self) -> dict[str, Any]:
        """Per-role stream statistics (including frames dropped per reason) and the missing roles."""
        out: dict[str, Any] = {"missing": list(self.missing)}
        for role in DEFAULT_TOPICS:
            s = getattr(self, role)
            out[role] = s.stats() if s is not None else None
        return out


def _fault_text(where: str, exc: cdr.CdrError, i: int, bag_idx: int | None, log_ns: int, files: str,
                width_of: str = "the hand layout's taxel count C") -> str:
    """What is wrong with message ``i`` of a topic, where, and what was expected (one sentence)."""
    if isinstance(exc, cdr.CdrEncodingError):
        return (f"{where}: message #{i} has image encoding {exc.got!r}, expected {exc.expected!r} "
                "(one float32 per taxel)")
    if isinstance(exc, cdr.CdrShapeError):
        what = "taxel width" if exc.drop_reason == "wrong_width" else "frame shape"
        return f"{where}: {what} mismatch at message #{i}: got {exc.got}, expected {exc.expected} ({width_of})"
    if exc.drop_reason == "wrong_shape":
        return f"{where}: frame shape mismatch at message #{i}: {exc.reason}"
    return (f"{where}: cannot decode message #{i} of the topic (#{bag_idx} of those read from the bag, log time "
            f"{log_ns} ns): {exc.reason}; files: {files}")


@dataclass
class _Batch:
    """One topic's decoded payloads, before malformed frames are dropped."""

    decoded: cdr.Decoded
    source: str  # stamp source: "header" or "log_time"
    width_of: str  # what the value count must match (error messages)
    saturated: np.ndarray | None = None  # (N,) saturated readings per frame (raw glove topics)


def _decode_batch(msgtype: str, payloads: list[bytes], width: int,
                  calibration: GloveCalibration | None) -> _Batch:
    """Decode one topic's payloads by its type: a pose, or a glove wire type (a raw glove's counts calibrated)."""
    if msgtype in POSE_TYPES:
        return _Batch(cdr.decode_pose_batch(payloads), "header", _LAYOUT_WIDTH)
    wire = wire_of_ros_type(msgtype)
    if not wire.needs_calibration:
        return _Batch(cdr.decode_glove_batch(payloads, wire, width=width), wire.stamp_source, _LAYOUT_WIDTH)
    assert calibration is not None  # read_glove_streams refuses a raw topic without one
    d = cdr.decode_glove_batch(payloads, wire, width=calibration.wiring_width)
    values, saturated, out_of_range = calibration.apply_screened(d.values)  # counts outside the ADC's range
    bad = dict(d.bad)
    for i, why in out_of_range.items():
        bad.setdefault(i, cdr.CdrError(why, i, "out_of_range"))
    bad = dict(sorted(bad.items()))
    return _Batch(cdr.Decoded(d.stamps, values, bad), wire.stamp_source,
                  f"the wiring_width W of the calibration {calibration.source}", np.asarray(saturated))


_LAYOUT_WIDTH = "the hand layout's taxel count C"


def _faults(where: str, batch: _Batch, logs: np.ndarray, pos: list[int], files: str) -> dict[int, tuple[str, str]]:
    """Message index -> (drop reason, what was wrong and where) for every unusable message of a topic."""
    d = batch.decoded
    faults: dict[int, tuple[str, str]] = {}
    for i, exc in d.bad.items():
        bag_idx = pos[i] if i < len(pos) else None
        faults[i] = (exc.drop_reason, _fault_text(where, exc, i, bag_idx, int(logs[i]), files, batch.width_of))
    nonfinite = np.flatnonzero(d.ok & ~np.isfinite(d.values).all(axis=1))
    for i in nonfinite.tolist():
        cols = np.flatnonzero(~np.isfinite(d.values[i]))
        faults[i] = ("non_finite", f"{where}: message #{i} (log time {int(logs[i])} ns) holds {cols.size} NaN/inf "
                                   f"value(s), first at index {int(cols[0])}; expected finite readings")
    return faults


def _raise_fault(faults: dict[int, tuple[str, str]], n: int, topic: str, bag: Bag, pos: list[int],
                 strict: bool) -> None:
    """Raise the first fault: ``strict``, or every one of the ``n`` messages of a taxel topic is unusable."""
    i = min(faults)
    reason, text = faults[i]
    bag_idx = pos[i] if i < len(pos) else None
    if strict:
        hint = " (--strict: the first malformed frame aborts the run; without it, it is dropped and counted)"
    else:
        per: dict[str, int] = {}
        for r, _ in faults.values():
            per[r] = per.get(r, 0) + 1
        counts = ", ".join(f"{r} {k}" for r, k in per.items())
        hint = (f" -- and so are all {n} messages of the topic ({counts}): no usable frame, the bag "
                "cannot be used")
    if reason in _STRICT_ERRORS:
        raise _STRICT_ERRORS[reason](text + hint, reason=reason, topic=topic, message_index=i)
    files = bag.info.files
    raise CorruptFrameError(text + hint, reason=reason, topic=topic, topic_index=i,
                            file=files[0] if len(files) == 1 else None, message_index=bag_idx)


def _decode(topic: str, msgtype: str, payloads: list[bytes], log_ns: list[int], width: int, bag: Bag,
            pos: list[int], strict: bool, required: bool = False,
            calibration: GloveCalibration | None = None) -> TopicStream:
    """Decode one topic's payloads; malformed messages are dropped and counted (``strict``: the first raises).

    ``required`` (a taxel topic): a topic none of whose messages is usable raises the first one's error.
    ``calibration``: converts the counts of a raw (integer) topic into frames.
    """
    where = f"bag {bag.path}, topic {topic} [{msgtype}]"
    logs = np.asarray(log_ns, dtype=np.int64)
    batch = _decode_batch(msgtype, payloads, width, calibration)
    d = batch.decoded
    faults = _faults(where, batch, logs, pos, ", ".join(map(str, bag.info.files)))
    if faults and (strict or (required and len(faults) == len(payloads))):
        _raise_fault(faults, len(payloads), topic, bag, pos, strict)
    drops: dict[str, int] = {}
    examples: dict[str, str] = {}
    for i in sorted(faults):
        reason, text = faults[i]
        drops[reason] = drops.get(reason, 0) + 1
        examples.setdefault(reason, text)
    keep = d.ok & np.isfinite(d.values).all(axis=1)
    values, stamps = d.values, logs.copy() if d.stamps is None else d.stamps
    dropped = np.flatnonzero(~keep).astype(np.int64)
    if dropped.size:
        values, stamps, logs = values[keep], stamps[keep], logs[keep]
    raw = calibration is not None and batch.saturated is not None
    return TopicStream(topic, msgtype, stamps, logs, values, batch.source, len(payloads), drops.get("non_finite", 0),
                       drops, examples, dropped, calibration.source if raw else None,
                       int(batch.saturated[keep].sum()) if raw else 0)


def read_glove_streams(
    path: str | Path,
    left_topic: str = DEFAULT_TOPICS["left"],
    right_topic: str = DEFAULT_TOPICS["right"],
    *,
    left_force_topic: str | None = DEFAULT_TOPICS["left_force"],
    right_force_topic: str | None = DEFAULT_TOPICS["right_force"],
    left_pose_topic: str | None = DEFAULT_TOPICS["left_pose"],
    right_pose_topic: str | None = DEFAULT_TOPICS["right_pose"],
    num_taxels: int | None = None,
    strict: bool = False,
    salvage: bool = False,
    calibration: GloveCalibration | None = None,
    calibration_option: str = "--calibration FILE",
) -> GloveStreams:
    """Read the glove taxel topics (required) and force / pose topics (optional) of one bag.

    Args:
        path: bag directory, ``.mcap`` or ``.db3`` file.
        left_topic, right_topic: taxel topics of a glove wire type (``stream.wire_types.WIRE_TYPES``): C readings
            per message, or a raw glove's W counts in wiring order, converted by ``calibration``.
        left_force_topic, right_force_topic: calibrated force topics (the wire types without calibration);
            ``None`` to skip. Absent from the bag -> the stream is ``None`` and the role is listed in ``missing``.
        left_pose_topic, right_pose_topic: wrist ``geometry_msgs/msg/PoseStamped`` topics; ``None`` to skip.
        num_taxels: C; defaults to the shipped hand layout's taxel count.
        strict: raise on the first malformed message (:class:`MalformedFrameError`) instead of dropping and counting it.
        salvage: read a truncated / corrupt MCAP file up to its break (``info.salvaged`` says what was lost).
        calibration: converts raw integer taxel topics (:class:`~biview_touch_ros.stream.glove_input.GloveCalibration`,
            its ``num_taxels`` = ``num_taxels``); unused for float topics. Required when a taxel topic is raw.
        calibration_option: how the user gives a calibration (named when one is missing).

    Returns:
        :class:`GloveStreams`; malformed frames (wrong encoding / shape / width, truncated, NaN/inf,
        bad stamp, undecodable) are dropped and counted per topic and reason (:attr:`GloveStreams.drops`).

    Raises:
        NoGloveTopicsError / MissingTopicError: neither / one taxel topic is in the bag (or it has no messages).
        CalibrationError: a raw taxel topic without ``calibration``, or one that does not fit its type / C.
        UnsupportedMessageTypeError, CorruptBagError, ...: the bag as a whole cannot be read.
        MalformedFrameError (WrongEncodingError, TaxelWidthError, NonFiniteFrameError, CorruptFrameError): ``strict``.
    """
    if num_taxels is None:
        from biview_touch_ros.core.layout import HandLayout

        num_taxels = HandLayout.default().num_taxels
    roles = {"left": left_topic, "right": right_topic, "left_force": left_force_topic,
             "right_force": right_force_topic, "left_pose": left_pose_topic, "right_pose": right_pose_topic}
    with open_bag(path, salvage=salvage) as bag:
        topic_roles = _check_topics(bag, path, roles)
        _check_calibration(bag, path, topic_roles, calibration, num_taxels, calibration_option)
        per_topic = _read_topics(bag, topic_roles)
        if bag.salvaging:  # the salvage reader may hold fewer messages / topics than the first look
            topic_roles = _check_topics(bag, path, roles)
        streams = _decode_topics(bag, topic_roles, per_topic, num_taxels, strict, calibration)
        info = bag.info
    present_roles = {r for rs in topic_roles.values() for r in rs}
    missing = [r for r in roles if r not in ("left", "right") and roles[r] is not None and r not in present_roles]
    return GloveStreams(info=info, left=streams["left"], right=streams["right"],
                        left_force=streams.get("left_force"), right_force=streams.get("right_force"),
                        left_pose=streams.get("left_pose"), right_pose=streams.get("right_pose"), missing=missing)


@dataclass
class _TopicMessages:
    """One topic's messages as read: payloads, log times (ns) and positions among all messages read."""

    payloads: list[bytes] = field(default_factory=list)
    logs: list[int] = field(default_factory=list)
    positions: list[int] = field(default_factory=list)


def _read_topics(bag: Bag, topic_roles: dict[str, list[str]]) -> dict[str, _TopicMessages]:
    """Every message of the wanted topics, in one pass over the bag."""
    per_topic = {t: _TopicMessages() for t in topic_roles}
    for i, (topic, log_ns, data) in enumerate(bag.read_all({t: bag.chosen[t].msgtype for t in topic_roles})):
        m = per_topic.get(topic)
        if m is not None:
            m.payloads.append(data)
            m.logs.append(log_ns)
            m.positions.append(i)
    return per_topic


def _decode_topics(bag: Bag, topic_roles: dict[str, list[str]], per_topic: dict[str, _TopicMessages],
                   num_taxels: int, strict: bool, calibration: GloveCalibration | None) -> dict[str, TopicStream]:
    """Role -> its decoded stream (a topic serving two roles is decoded once); payloads are released as decoded."""
    streams: dict[str, TopicStream] = {}
    for t, rs in topic_roles.items():
        m = per_topic[t]
        s = _decode(t, bag.chosen[t].msgtype, m.payloads, m.logs, num_taxels, bag, m.positions, strict,
                    required=bool({"left", "right"} & set(rs)), calibration=calibration)
        _count_ignored(s, bag.chosen[t], bag.path)
        for r in rs:
            streams[r] = s
        m.payloads = []
    return streams


def _count_ignored(s: TopicStream, choice: _TopicChoice, path: str | Path) -> None:
    """Count the topic's channels not read (another type, or not in metadata.yaml) as ``ignored_channel`` drops."""
    n = sum(c.count for c in choice.ignored)
    if n:
        s.drops["ignored_channel"] = s.drops.get("ignored_channel", 0) + n
        s.drop_examples.setdefault("ignored_channel", choice.ignored_text(path, s.topic))
        s.ignored_channels = [{"topic": c.topic, "msgtype": c.msgtype, "messages": c.count, "listed": c.listed}
                              for c in choice.ignored]


def _check_topics(bag: Bag, path: str | Path, roles: dict[str, str | None]) -> dict[str, list[str]]:
    """The bag's topics of the wanted roles (topic -> roles); raises when a taxel topic is absent / empty.

    Sets ``bag.chosen``: topic -> the one type read from it (:func:`_choose_type`).
    """
    info = bag.info
    left_topic, right_topic = roles["left"], roles["right"]
    present = {r: t for r, t in roles.items() if t is not None and t in info.topics}
    if "left" not in present and "right" not in present:
        raise NoGloveTopicsError(
            f"bag {path} has none of the glove topics {left_topic}, {right_topic}; it holds: "
            f"{info.describe_topics()} (pass the right topic names, e.g. --left-topic / --right-topic)"
        )
    for r in ("left", "right"):
        if r not in present:
            raise MissingTopicError(
                f"bag {path} has no {r} glove topic {roles[r]}; it holds: {info.describe_topics()}"
            )
        if info.topics[roles[r]].count == 0:
            lost = "; the salvaged part holds none of them" if info.salvaged else ""
            raise MissingTopicError(f"bag {path}: {r} glove topic {roles[r]} has no messages{lost}")
    topic_roles: dict[str, list[str]] = {}
    for r, t in present.items():
        topic_roles.setdefault(t, []).append(r)
    bag.chosen = {t: _choose_type(info, path, t, rs[0]) for t, rs in topic_roles.items()}
    for r in ("left", "right"):
        choice = bag.chosen[roles[r]]
        if choice.count == 0 and choice.ignored:
            raise MissingTopicError(f"bag {path}: {r} glove topic {roles[r]} has no messages of type "
                                    f"{choice.msgtype}; {choice.ignored_text(path, roles[r])}")
    return topic_roles


def _role_types(role: str) -> tuple[str, ...]:
    return POSE_TYPES if role.endswith("_pose") else FRAME_TYPES + INT_FRAME_TYPES if role in ("left", "right") \
        else FRAME_TYPES


def _choose_type(info: BagInfo, path: str | Path, topic: str, role: str) -> _TopicChoice:
    """The one message type of ``topic`` its role can decode; every other channel of it is ignored (and counted).

    Raises:
        UnsupportedMessageTypeError: no type of the topic is one the role decodes.
        AmbiguousTopicTypeError: two or more are (e.g. the topic listed twice in metadata.yaml with two types).
    """
    chans = [c for c in info.channels if c.topic == topic] or [ChannelInfo(topic, *_type_count(info, topic))]
    listed: dict[str, int] = {}
    for c in chans:
        if c.listed:
            listed[c.msgtype] = listed.get(c.msgtype, 0) + c.count
    allowed = _role_types(role)
    usable = [m for m in listed if m in allowed]
    where = f"bag {path}: topic {topic} ({role.replace('_', ' ')})"
    if len(usable) > 1:
        kinds = ", ".join(f"{m} ({listed[m]} msgs)" for m in usable)
        raise AmbiguousTopicTypeError(
            f"{where} carries {len(usable)} message types it could read: {kinds}; expected one type per topic (two "
            "publishers of different types recorded on one topic, or a metadata.yaml listing the topic twice): "
            "which is the glove is not known, the bag is refused -- record each type on its own topic")
    if not usable:
        got = " + ".join(repr(m) for m in listed) or "(none)"
        raise UnsupportedMessageTypeError(f"{where} has message type {got}, expected one of {list(allowed)}")
    msgtype = usable[0]
    ignored = tuple(c for c in chans if not (c.listed and c.msgtype == msgtype))
    return _TopicChoice(msgtype, listed[msgtype], ignored)


def _type_count(info: BagInfo, topic: str) -> tuple[str, int]:
    t = info.topics[topic]
    return t.msgtype, t.count


@dataclass(frozen=True)
class _TopicChoice:
    """The message type read from a wanted topic, its message count, and the topic's channels not read."""

    msgtype: str
    count: int
    ignored: tuple[ChannelInfo, ...] = ()

    def ignored_text(self, path: str | Path, topic: str) -> str:
        """What was not read and why (the drop example of reason ``ignored_channel``)."""
        parts = [f"{c.count} message(s) of type {c.msgtype} " + ("in an MCAP channel that metadata.yaml does not "
                 "list" if not c.listed else f"(read: {self.msgtype})") for c in self.ignored]
        return f"bag {path}, topic {topic}: not read: " + "; ".join(parts)


def _check_calibration(bag: Bag, path: str | Path, topic_roles: dict[str, list[str]],
                       calibration: GloveCalibration | None, num_taxels: int, option: str) -> None:
    """A raw (integer) taxel topic needs a calibration that fits its type and the taxel count C."""
    for t in topic_roles:
        msgtype = bag.chosen[t].msgtype
        if msgtype not in INT_FRAME_TYPES:
            continue
        if calibration is None:
            raise CalibrationError(
                f"bag {path}: topic {t} carries raw ADC counts ({msgtype}); a calibration is needed to turn them "
                f"into the model's input units: pass {option} (a calibration YAML, e.g. "
                "config/calibration_example.yaml) or set calibration_path in the node parameters")
        try:
            calibration.check_input_type(INTEGER_MSG_TYPES[msgtype], f"topic {t}")
        except ConfigError as exc:
            raise CalibrationError(f"bag {path}: {exc}") from None
        if calibration.num_taxels != num_taxels:
            raise CalibrationError(
                f"bag {path}: topic {t}: calibration {calibration.source} gives num_taxels {calibration.num_taxels} "
                f"taxels, expected {num_taxels} (the hand layout's taxel count C)")


__all__ = [
    "DEFAULT_TOPICS",
    "SESSION_KEY",
    "AmbiguousTopicTypeError",
    "Bag",
    "BagError",
    "BagInfo",
    "BagNotFoundError",
    "CalibrationError",
    "ChannelInfo",
    "CorruptBagError",
    "CorruptFrameError",
    "EmptyBagError",
    "GloveStreams",
    "MalformedFrameError",
    "MetadataError",
    "MissingMetadataError",
    "MissingTopicError",
    "NoGloveTopicsError",
    "NonFiniteFrameError",
    "SalvageReport",
    "TaxelWidthError",
    "TopicInfo",
    "TopicStream",
    "UnsupportedBagError",
    "UnsupportedMessageTypeError",
    "WrongEncodingError",
    "bag_info",
    "open_bag",
    "read_glove_streams",
]
