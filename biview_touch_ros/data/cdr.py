"""Fast CDR decoding of glove and wrist messages straight into numpy.

Decodes batches of serialized ROS 2 messages (XCDR1 plain CDR, as rosbag2 stores them) without
building a Python object per message or per field:

* the glove wire types of :data:`~biview_touch_ros.stream.wire_types.WIRE_TYPES`
  (:func:`decode_glove_batch`, per kind): the 32FC1 1 x C Image -> stamps (N,) int64 ns, frames
  (N, C) float32 (:func:`decode_image_batch`); a MultiArray (headerless) -> (N, C) float32 readings
  (:func:`decode_multiarray_batch`) or a raw glove's (N, W) integer counts in wiring order
  (:func:`decode_int_multiarray_batch`; :class:`~biview_touch_ros.stream.glove_input.GloveCalibration`
  turns them into frames)
* ``geometry_msgs/msg/PoseStamped`` -> stamps (N,) int64 ns, poses (N, 7) float64
  ``[x, y, z, qx, qy, qz, qw]`` (metres, unit quaternion)

How: the variable-length prefix of one message (encapsulation, header, frame id, encoding, ...)
is parsed once with :mod:`struct` to find the field offsets. Messages of the same byte length
whose structural bytes equal that reference message share those offsets, so the whole group is
viewed as one (n, length) uint8 matrix and the stamps and payload are sliced out with
``np.frombuffer`` views. Messages that differ structurally (another frame id of the same total
length, say) fall back to a per-message :mod:`struct` parse. Either way each message is validated.

Errors are :class:`CdrError` (a ``ValueError``) carrying the index of the offending message within
the batch and its frame-drop reason (:data:`~biview_touch_ros.core.frame_faults.FRAME_DROP_REASONS`:
``wrong_encoding``, ``wrong_shape``, ``wrong_width``, ``truncated``, ``bad_stamp``, ``undecodable``);
:mod:`biview_touch_ros.data.bagio` adds topic and file. The ``*_batch`` decoders
(:func:`decode_glove_batch`, :func:`decode_image_batch`, :func:`decode_multiarray_batch`,
:func:`decode_int_multiarray_batch`, :func:`decode_pose_batch`) never raise
on a bad message: they decode every good one and return the bad ones with their error
(:class:`Decoded`), so one malformed frame costs that frame only; :func:`decode_images` /
:func:`decode_float32_multiarrays` / :func:`decode_poses` raise the first one instead.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from biview_touch_ros.stream.wire_types import (
    BY_ROS_TYPE,
    IMAGE_ROW,
    IMAGE_WIRE,
    MULTIARRAY,
    WireType,
    WireTypeError,
    implementation,
)

Buffer = bytes | bytearray | memoryview

_ENCAPSULATION_LE = b"\x00\x01"
_ENCAPSULATION_BE = b"\x00\x00"
_CDR_ORIGIN = 4  # CDR alignment is relative to the end of the 4-byte encapsulation header
_NS_PER_S = 1_000_000_000
IMAGE_ENCODING_32FC1 = IMAGE_WIRE.encoding
POSE_FIELDS = ("x", "y", "z", "qx", "qy", "qz", "qw")


def _element(wire: WireType) -> str:
    """A MultiArray wire type's element: numpy dtype kind + size (``"f4"``, ``"u2"``; byte order per message)."""
    return f"{wire.dtype.kind}{wire.dtype.itemsize}"


class CdrError(ValueError):
    """A serialized message could not be decoded.

    Attributes:
        index: position of the offending message in the decoded batch (``None`` if unknown).
        reason: what was wrong, without the position.
        drop_reason: the frame-drop counter it belongs to (``truncated``, ``bad_stamp``,
            ``undecodable``, ...; :data:`~biview_touch_ros.core.frame_faults.FRAME_DROP_REASONS`).
    """

    def __init__(self, reason: str, index: int | None = None, drop_reason: str = "undecodable") -> None:
        self.index = index
        self.reason = reason
        self.drop_reason = drop_reason
        where = f"message #{index}: " if index is not None else ""
        super().__init__(f"{where}{reason}")


class CdrEncodingError(CdrError):
    """An Image's ``encoding`` is not the expected one (e.g. ``mono8`` instead of ``32FC1``)."""

    def __init__(self, got: str, expected: str, index: int | None = None) -> None:
        self.got = got
        self.expected = expected
        super().__init__(f"image encoding is {got!r}, expected {expected!r}", index, "wrong_encoding")


class CdrShapeError(CdrError):
    """A frame's taxel count (``drop_reason`` ``wrong_width``) or image shape (``wrong_shape``) is not as expected."""

    def __init__(self, got: str, expected: str, index: int | None = None, drop_reason: str = "wrong_width") -> None:
        self.got = got
        self.expected = expected
        super().__init__(f"frame shape is {got}, expected {expected}", index, drop_reason)


@dataclass
class Decoded:
    """A decoded batch of N messages and the ones that could not be decoded.

    Attributes:
        stamps: (N,) int64 header stamps (ns), or ``None`` for a headerless type (the MultiArrays).
        values: (N, C) frames (float32), (N, W) raw counts (uint8 / uint16 / int16) or (N, 7) poses
            (float64); the rows of bad messages are zeros.
        bad: message index -> its :class:`CdrError`, ascending by index.
    """

    stamps: np.ndarray | None
    values: np.ndarray
    bad: dict[int, CdrError]

    @property
    def ok(self) -> np.ndarray:
        """(N,) bool: the message decoded."""
        mask = np.ones(self.values.shape[0], dtype=bool)
        if self.bad:
            mask[np.fromiter(self.bad, dtype=np.int64, count=len(self.bad))] = False
        return mask

    def raise_first(self) -> None:
        """Raise the error of the lowest-indexed bad message, if any."""
        if self.bad:
            raise self.bad[min(self.bad)]


# ----------------------------------------------------------------------------- primitive reads


def _align(pos: int, n: int) -> int:
    """Round ``pos`` (an absolute offset) up to a multiple of ``n`` relative to the CDR origin."""
    rel = pos - _CDR_ORIGIN
    return _CDR_ORIGIN + (rel + n - 1) // n * n


def _endian(buf: Buffer, index: int | None) -> str:
    """``'<'`` or ``'>'`` from the encapsulation header; raises on anything but plain CDR."""
    if len(buf) < _CDR_ORIGIN:
        raise CdrError(f"payload is {len(buf)} bytes, shorter than the 4-byte CDR encapsulation header", index,
                       "truncated")
    head = bytes(buf[:2])
    if head == _ENCAPSULATION_LE:
        return "<"
    if head == _ENCAPSULATION_BE:
        return ">"
    raise CdrError(
        f"unsupported CDR encapsulation {head.hex()} (expected 0001 little-endian or 0000 big-endian plain CDR)", index
    )


class _Cursor:
    """Bounds-checked struct reader over one payload (used once per group, or on the slow path)."""

    __slots__ = ("buf", "pos", "end", "index")

    def __init__(self, buf: Buffer, endian: str, index: int | None) -> None:
        self.buf = buf
        self.pos = _CDR_ORIGIN
        self.end = endian
        self.index = index

    def _need(self, n: int, what: str) -> None:
        if self.pos + n > len(self.buf):
            raise CdrError(
                f"payload truncated reading {what}: needs {n} bytes at offset {self.pos}, "
                f"payload is {len(self.buf)} bytes",
                self.index, "truncated",
            )

    def u32(self, what: str) -> int:
        self.pos = _align(self.pos, 4)
        self._need(4, what)
        (v,) = struct.unpack_from(self.end + "I", self.buf, self.pos)
        self.pos += 4
        return int(v)

    def i32(self, what: str) -> int:
        self.pos = _align(self.pos, 4)
        self._need(4, what)
        (v,) = struct.unpack_from(self.end + "i", self.buf, self.pos)
        self.pos += 4
        return int(v)

    def u8(self, what: str) -> int:
        self._need(1, what)
        v = self.buf[self.pos]
        self.pos += 1
        return int(v)

    def string(self, what: str) -> str:
        n = self.u32(f"{what} length")
        if n == 0:
            return ""
        self._need(n, what)
        raw = bytes(self.buf[self.pos : self.pos + n])
        self.pos += n
        if raw[-1:] != b"\x00":
            raise CdrError(f"{what} is not NUL-terminated (corrupt payload)", self.index)
        try:
            return raw[:-1].decode("utf-8")
        except UnicodeDecodeError as exc:
            raise CdrError(f"{what} is not valid UTF-8 (corrupt payload): {exc}", self.index) from None

    def stamp(self) -> int:
        sec = self.i32("header.stamp.sec")
        nsec = self.u32("header.stamp.nanosec")
        if nsec >= _NS_PER_S:
            raise CdrError(f"header.stamp.nanosec is {nsec}, expected < 1e9 (corrupt payload)", self.index, "bad_stamp")
        return sec * _NS_PER_S + nsec


# ----------------------------------------------------------------------------- per-message layouts


@dataclass(frozen=True)
class ImageLayout:
    """Field offsets and values of one serialized ``sensor_msgs/msg/Image``.

    Attributes:
        endian: ``'<'`` or ``'>'`` (CDR byte order of the fields).
        stamp_ns: header stamp, ns.
        frame_id: header frame id.
        height, width, step: image shape fields (step in bytes per row).
        encoding: pixel encoding string, e.g. ``"32FC1"``.
        data_bigendian: the ``is_bigendian`` flag of the pixel data.
        data_offset: byte offset of the first pixel byte in the payload.
        data_len: number of pixel bytes.
    """

    endian: str
    stamp_ns: int
    frame_id: str
    height: int
    width: int
    step: int
    encoding: str
    data_bigendian: bool
    data_offset: int
    data_len: int


def parse_image_layout(buf: Buffer, index: int | None = None) -> ImageLayout:
    """Parse the fixed and variable-length fields of one serialized Image (no pixel copy)."""
    end = _endian(buf, index)
    cur = _Cursor(buf, end, index)
    stamp = cur.stamp()
    frame_id = cur.string("header.frame_id")
    height = cur.u32("height")
    width = cur.u32("width")
    encoding = cur.string("encoding")
    bigendian = cur.u8("is_bigendian")
    step = cur.u32("step")
    n = cur.u32("data length")
    if cur.pos + n > len(buf):
        raise CdrError(
            f"payload truncated: image data needs {n} bytes at offset {cur.pos}, payload is {len(buf)} bytes", index,
            "truncated",
        )
    return ImageLayout(end, stamp, frame_id, height, width, step, encoding, bool(bigendian), cur.pos, n)


@dataclass(frozen=True)
class MultiArrayLayout:
    """Field offsets of one serialized ``std_msgs/msg/*MultiArray`` (Float32 by default; UInt8, UInt16, Int16).

    Attributes:
        endian: CDR byte order.
        dims: ``(label, size, stride)`` per layout dimension.
        data_offset_field: the ``layout.data_offset`` value (elements skipped at the front of data).
        count: number of elements in ``data``.
        data_start: byte offset of ``data[0]`` in the payload.
    """

    endian: str
    dims: tuple[tuple[str, int, int], ...]
    data_offset_field: int
    count: int
    data_start: int

    @property
    def values(self) -> int:
        """Usable values per message: ``count - data_offset_field``."""
        return self.count - self.data_offset_field


def parse_multiarray_layout(buf: Buffer, index: int | None = None, itemsize: int = 4) -> MultiArrayLayout:
    """Parse the layout prefix of one serialized MultiArray whose elements are ``itemsize`` bytes (4: Float32)."""
    end = _endian(buf, index)
    cur = _Cursor(buf, end, index)
    ndim = cur.u32("layout.dim length")
    if ndim > 64:
        raise CdrError(f"layout.dim has {ndim} entries (corrupt payload?), expected a handful", index)
    dims = []
    for k in range(ndim):
        label = cur.string(f"layout.dim[{k}].label")
        size = cur.u32(f"layout.dim[{k}].size")
        stride = cur.u32(f"layout.dim[{k}].stride")
        dims.append((label, size, stride))
    data_offset = cur.u32("layout.data_offset")
    count = cur.u32("data length")
    start = _align(cur.pos, itemsize)
    if start + itemsize * count > len(buf):
        raise CdrError(
            f"payload truncated: data needs {itemsize * count} bytes at offset {start}, payload is {len(buf)} bytes",
            index, "truncated",
        )
    if data_offset > count:
        raise CdrError(f"layout.data_offset {data_offset} exceeds the {count} data elements", index, "wrong_width")
    return MultiArrayLayout(end, tuple(dims), data_offset, count, start)


@dataclass(frozen=True)
class PoseLayout:
    """Field offsets of one serialized ``geometry_msgs/msg/PoseStamped``.

    Attributes:
        endian: CDR byte order.
        stamp_ns: header stamp, ns.
        frame_id: header frame id.
        pose_offset: byte offset of ``pose.position.x`` (7 float64 follow).
    """

    endian: str
    stamp_ns: int
    frame_id: str
    pose_offset: int


def parse_pose_layout(buf: Buffer, index: int | None = None) -> PoseLayout:
    """Parse the header of one serialized PoseStamped and locate its 7 float64 values."""
    end = _endian(buf, index)
    cur = _Cursor(buf, end, index)
    stamp = cur.stamp()
    frame_id = cur.string("header.frame_id")
    off = _align(cur.pos, 8)
    if off + 56 > len(buf):
        raise CdrError(f"payload truncated: pose needs 56 bytes at offset {off}, payload is {len(buf)} bytes", index,
                       "truncated")
    return PoseLayout(end, stamp, frame_id, off)


# ----------------------------------------------------------------------------- batch machinery


def _lengths(payloads: Sequence[Buffer]) -> np.ndarray:
    return np.fromiter((len(p) for p in payloads), dtype=np.int64, count=len(payloads))


def _groups(lengths: np.ndarray) -> list[np.ndarray]:
    """Indices of the messages of each distinct byte length, in first-seen order (stable)."""
    order = np.argsort(lengths, kind="stable")
    sorted_len = lengths[order]
    cuts = np.flatnonzero(np.diff(sorted_len)) + 1
    return sorted(np.split(order, cuts), key=lambda g: int(g[0]))


def _matrix(payloads: Sequence[Buffer], idx: np.ndarray, length: int) -> np.ndarray:
    """(len(idx), length) uint8 view over the concatenated payloads of one group."""
    joined = b"".join(payloads[int(i)] for i in idx)
    return np.frombuffer(joined, dtype=np.uint8).reshape(len(idx), length)


def _same_as_first(mat: np.ndarray, spans: Sequence[tuple[int, int]]) -> np.ndarray:
    """(n,) bool: rows whose bytes in every ``[a, b)`` span equal row 0's."""
    ok = np.ones(mat.shape[0], dtype=bool)
    for a, b in spans:
        if b > a:
            ok &= (mat[:, a:b] == mat[0, a:b]).all(axis=1)
    return ok


def _stamps_from(mat: np.ndarray, endian: str, index: np.ndarray, bad: dict[int, CdrError]) -> np.ndarray:
    """(n,) int64 ns from the header stamp at bytes 4..12 of each row; a nanosec >= 1e9 is recorded in ``bad``."""
    sec = mat[:, 4:8].copy().view(endian + "i4").reshape(-1).astype(np.int64)
    nsec = mat[:, 8:12].copy().view(endian + "u4").reshape(-1).astype(np.int64)
    for k in np.flatnonzero(nsec >= _NS_PER_S).tolist():
        i = int(index[k])
        bad[i] = CdrError(f"header.stamp.nanosec is {int(nsec[k])}, expected < 1e9 (corrupt payload)", i, "bad_stamp")
    return sec * _NS_PER_S + nsec


def _first_good(payloads: Sequence[Buffer], check: Callable[[Buffer, int], int], bad: dict[int, CdrError]) -> int:
    """The value count of the first message that passes ``check`` (earlier ones go to ``bad``); 0 if none."""
    for i, raw in enumerate(payloads):
        try:
            return check(raw, i)
        except CdrError as exc:
            bad[i] = exc
    return 0


def _floats_from(mat: np.ndarray, start: int, count: int, dtype: str) -> np.ndarray:
    """(n, count) values of ``dtype`` starting at byte ``start`` of each row (copied)."""
    size = np.dtype(dtype).itemsize
    block = np.ascontiguousarray(mat[:, start : start + size * count])
    return block.view(dtype).reshape(mat.shape[0], count)


# ----------------------------------------------------------------------------- Image


def _check_image(lay: ImageLayout, encoding: str, width: int | None, index: int) -> int:
    """Validate one Image layout; returns its taxel count."""
    if lay.encoding != encoding:
        raise CdrEncodingError(lay.encoding, encoding, index)
    if lay.height != 1:
        raise CdrShapeError(f"{lay.height}x{lay.width} (height x width)", f"1x{width if width else 'C'}", index,
                            "wrong_shape")
    if width is not None and lay.width != width:
        raise CdrShapeError(f"1x{lay.width} ({lay.width} taxels)", f"1x{width} ({width} taxels)", index)
    if lay.step < 4 * lay.width:
        raise CdrError(
            f"image step {lay.step} too small for width {lay.width} float32 (expected step >= {4 * lay.width})",
            index, "wrong_shape",
        )
    if lay.data_len < lay.step * lay.height:
        raise CdrError(
            f"image data length {lay.data_len} shorter than step * height = {lay.step * lay.height} bytes "
            f"(expected {4 * lay.width} data bytes for width {lay.width} float32)",
            index, "truncated",
        )
    return lay.width


def decode_image_batch(
    payloads: Sequence[Buffer], *, encoding: str = IMAGE_ENCODING_32FC1, width: int | None = None
) -> Decoded:
    """Decode serialized 1 x C float Images; a bad message is reported, not raised.

    Args:
        payloads: N serialized ``sensor_msgs/msg/Image`` messages.
        encoding: the required pixel encoding (only ``"32FC1"`` decodes to float32).
        width: the required taxel count C; ``None`` takes the first good message's width.

    Returns:
        :class:`Decoded` with stamps (N,) int64 and frames (N, C) float32 in input order, and the
        bad messages (wrong encoding / shape / width, truncated, bad stamp, undecodable).
    """
    if encoding != IMAGE_ENCODING_32FC1:
        raise ValueError(f"decode_images decodes only {IMAGE_ENCODING_32FC1!r} images, got encoding={encoding!r}")
    n = len(payloads)
    bad: dict[int, CdrError] = {}
    if width is None:
        width = _first_good(payloads, lambda b, i: _check_image(parse_image_layout(b, i), encoding, None, i), bad)
    stamps = np.empty(n, np.int64)
    frames = np.empty((n, width), np.float32)
    if n == 0:
        return Decoded(stamps, frames, bad)

    def one(i: int) -> None:
        try:
            lay = parse_image_layout(payloads[i], i)
            _check_image(lay, encoding, width, i)
        except CdrError as exc:
            bad[i] = exc
            return
        stamps[i] = lay.stamp_ns
        dt = (">" if lay.data_bigendian else "<") + "f4"
        frames[i] = np.frombuffer(payloads[i], dtype=dt, count=width, offset=lay.data_offset)

    lengths = _lengths(payloads)
    for idx in _groups(lengths):
        i0 = int(idx[0])
        try:
            lay = parse_image_layout(payloads[i0], i0)
            _check_image(lay, encoding, width, i0)
        except CdrError:  # the reference is bad: judge every message of the group on its own
            for i in idx.tolist():
                if i not in bad:
                    one(i)
            continue
        mat = _matrix(payloads, idx, int(lengths[i0]))
        same = _same_as_first(mat, [(0, 4), (12, lay.data_offset)])
        fast, slow = idx[same], idx[~same]
        if fast.size:
            sub = mat[same] if slow.size else mat
            stamps[fast] = _stamps_from(sub, lay.endian, fast, bad)
            dt = (">" if lay.data_bigendian else "<") + "f4"
            frames[fast] = _floats_from(sub, lay.data_offset, width, dt)
        for i in slow.tolist():
            one(i)
    return _finish(stamps, frames, bad)


def _finish(stamps: np.ndarray | None, values: np.ndarray, bad: dict[int, CdrError]) -> Decoded:
    """Zero the rows of the bad messages; sort ``bad`` by index."""
    if bad:
        rows = np.fromiter(bad, dtype=np.int64, count=len(bad))
        values[rows] = 0
        if stamps is not None:
            stamps[rows] = 0
    return Decoded(stamps, values, dict(sorted(bad.items())))


def decode_images(
    payloads: Sequence[Buffer], *, encoding: str = IMAGE_ENCODING_32FC1, width: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Decode serialized 1 x C float Images, raising on the first bad one (see :func:`decode_image_batch`).

    Returns:
        ``(stamps_ns (N,) int64, frames (N, C) float32)`` in input order.

    Raises:
        CdrEncodingError, CdrShapeError, CdrError: naming the index of the first bad message.
    """
    d = decode_image_batch(payloads, encoding=encoding, width=width)
    d.raise_first()
    assert d.stamps is not None
    return d.stamps, d.values


# ----------------------------------------------------------------------------- Float32MultiArray


def _check_multiarray(lay: MultiArrayLayout, width: int | None, index: int, per: str = "one per taxel") -> int:
    if width is not None and lay.values != width:
        extra = f" (data has {lay.count}, layout.data_offset {lay.data_offset_field})" if lay.data_offset_field else ""
        raise CdrShapeError(f"{lay.values} values{extra}", f"{width} values ({per})", index)
    return lay.values


def decode_multiarray_batch(payloads: Sequence[Buffer], *, width: int | None = None) -> Decoded:
    """Decode serialized Float32MultiArray frames (``data[data_offset:]`` is the frame); bad ones are reported.

    Args:
        payloads: N serialized ``std_msgs/msg/Float32MultiArray`` messages.
        width: required values per message C (``None``: the first good message's count).

    Returns:
        :class:`Decoded` with ``stamps`` None (the message has no stamp; use the log time) and
        frames (N, C) float32 in input order.
    """
    return _decode_multiarrays(payloads, "f4", width, "one per taxel")


def decode_int_multiarray_batch(payloads: Sequence[Buffer], msgtype: str, *, width: int | None = None) -> Decoded:
    """Decode serialized raw-glove integer MultiArrays (``data[data_offset:]``: W counts); bad ones are reported.

    Args:
        payloads: N serialized messages of ``msgtype``.
        msgtype: the ROS type of a raw-count wire type (``needs_calibration`` in
            :data:`~biview_touch_ros.stream.wire_types.WIRE_TYPES`), e.g. ``std_msgs/msg/UInt16MultiArray``.
        width: required counts per message W (a calibration's ``wiring_width``; ``None``: the first good
            message's count).

    Returns:
        :class:`Decoded` with ``stamps`` None (headerless: use the log time) and counts (N, W) of the
        type's dtype (native byte order) in wiring order; the drop reasons are those of the
        Float32MultiArray (``wrong_width``, ``truncated``, ``undecodable``).

    Raises:
        ValueError: ``msgtype`` is not a raw-count MultiArray.
    """
    wire = BY_ROS_TYPE.get(msgtype)
    if wire is None or wire.kind != MULTIARRAY or not wire.needs_calibration:
        raw = [w.ros_type for w in BY_ROS_TYPE.values() if w.kind == MULTIARRAY and w.needs_calibration]
        raise ValueError(f"decode_int_multiarray_batch decodes {raw}, got {msgtype!r}")
    return _decode_multiarrays(payloads, _element(wire), width, _PER[True])


#: what a MultiArray's value count must match, by ``needs_calibration`` (error messages)
_PER = {False: "one per taxel", True: "raw counts per message: the calibration's wiring_width"}


def _image_wire(payloads: Sequence[Buffer], wire: WireType, width: int | None) -> Decoded:
    if wire.dtype != np.float32 or wire.encoding != IMAGE_ENCODING_32FC1:
        raise WireTypeError(f"data.cdr decodes {IMAGE_ENCODING_32FC1} float32 Images only, not the {wire.encoding} "
                            f"{wire.dtype} Images of input_type {wire.input_type} ({wire.ros_type})")
    return decode_image_batch(payloads, encoding=wire.encoding, width=width)


def _multiarray_wire(payloads: Sequence[Buffer], wire: WireType, width: int | None) -> Decoded:
    return _decode_multiarrays(payloads, _element(wire), width, _PER[wire.needs_calibration])


#: the batch decoder of each wire kind (:data:`~biview_touch_ros.stream.wire_types.KINDS`)
GLOVE_DECODERS: dict[str, Callable[[Sequence[Buffer], WireType, int | None], Decoded]] = {
    IMAGE_ROW: _image_wire,
    MULTIARRAY: _multiarray_wire,
}


def decode_glove_batch(payloads: Sequence[Buffer], wire: WireType, *, width: int | None = None) -> Decoded:
    """Decode serialized glove messages of ``wire`` (one of the registry's wire types); bad ones are reported.

    Args:
        payloads: N serialized messages of ``wire.ros_type``.
        wire: their wire type (:func:`~biview_touch_ros.stream.wire_types.wire_of_ros_type`).
        width: values per message: C readings, or W counts for a raw glove (``None``: the first good message's).

    Returns:
        :class:`Decoded`: stamps (N,) int64 when ``wire.stamped`` else None; values (N, width) of
        ``wire.dtype`` (native byte order).

    Raises:
        WireTypeError: a wire type this module has no decoder for.
    """
    return implementation(GLOVE_DECODERS, wire, "data.cdr")(payloads, wire, width)


def _decode_multiarrays(payloads: Sequence[Buffer], elem: str, width: int | None, per: str) -> Decoded:
    """The MultiArray batch decoder for elements ``elem`` (``"f4"``, ``"u1"``, ``"u2"``, ``"i2"``)."""
    size = int(elem[1:])
    n = len(payloads)
    bad: dict[int, CdrError] = {}
    if width is None:
        width = _first_good(
            payloads, lambda b, i: _check_multiarray(parse_multiarray_layout(b, i, size), None, i, per), bad)
    out = np.empty((n, width), np.dtype(elem).newbyteorder("="))
    if n == 0:
        return Decoded(None, out, bad)

    def one(i: int) -> None:
        try:
            lay = parse_multiarray_layout(payloads[i], i, size)
            _check_multiarray(lay, width, i, per)
        except CdrError as exc:
            bad[i] = exc
            return
        off = lay.data_start + size * lay.data_offset_field
        out[i] = np.frombuffer(payloads[i], dtype=lay.endian + elem, count=width, offset=off)

    lengths = _lengths(payloads)
    for idx in _groups(lengths):
        i0 = int(idx[0])
        try:
            lay = parse_multiarray_layout(payloads[i0], i0, size)
            _check_multiarray(lay, width, i0, per)
        except CdrError:
            for i in idx.tolist():
                if i not in bad:
                    one(i)
            continue
        mat = _matrix(payloads, idx, int(lengths[i0]))
        same = _same_as_first(mat, [(0, lay.data_start)])
        fast, slow = idx[same], idx[~same]
        start = lay.data_start + size * lay.data_offset_field
        if fast.size:
            sub = mat[same] if slow.size else mat
            out[fast] = _floats_from(sub, start, width, lay.endian + elem)
        for i in slow.tolist():
            one(i)
    return _finish(None, out, bad)


def decode_float32_multiarrays(payloads: Sequence[Buffer], *, width: int | None = None) -> np.ndarray:
    """Decode serialized Float32MultiArray frames, raising on the first bad one (:func:`decode_multiarray_batch`).

    Returns:
        frames (N, C) float32 in input order (the message has no stamp; use the log time).
    """
    d = decode_multiarray_batch(payloads, width=width)
    d.raise_first()
    return d.values


# ----------------------------------------------------------------------------- PoseStamped


def decode_pose_batch(payloads: Sequence[Buffer]) -> Decoded:
    """Decode serialized PoseStamped messages; bad ones are reported.

    Returns:
        :class:`Decoded` with stamps (N,) int64 and poses (N, 7) float64 ``[x, y, z, qx, qy, qz, qw]``.
    """
    n = len(payloads)
    bad: dict[int, CdrError] = {}
    stamps = np.empty(n, np.int64)
    poses = np.empty((n, 7), np.float64)
    if n == 0:
        return Decoded(stamps, poses, bad)

    def one(i: int) -> None:
        try:
            lay = parse_pose_layout(payloads[i], i)
        except CdrError as exc:
            bad[i] = exc
            return
        stamps[i] = lay.stamp_ns
        poses[i] = np.frombuffer(payloads[i], dtype=lay.endian + "f8", count=7, offset=lay.pose_offset)

    lengths = _lengths(payloads)
    for idx in _groups(lengths):
        i0 = int(idx[0])
        try:
            lay = parse_pose_layout(payloads[i0], i0)
        except CdrError:
            for i in idx.tolist():
                one(i)
            continue
        mat = _matrix(payloads, idx, int(lengths[i0]))
        same = _same_as_first(mat, [(0, 4), (12, lay.pose_offset)])
        fast, slow = idx[same], idx[~same]
        if fast.size:
            sub = mat[same] if slow.size else mat
            stamps[fast] = _stamps_from(sub, lay.endian, fast, bad)
            poses[fast] = _floats_from(sub, lay.pose_offset, 7, lay.endian + "f8")
        for i in slow.tolist():
            one(i)
    return _finish(stamps, poses, bad)


def decode_poses(payloads: Sequence[Buffer]) -> tuple[np.ndarray, np.ndarray]:
    """Decode serialized PoseStamped messages, raising on the first bad one (:func:`decode_pose_batch`).

    Returns:
        ``(stamps_ns (N,) int64, poses (N, 7) float64 [x, y, z, qx, qy, qz, qw])`` in input order.
    """
    d = decode_pose_batch(payloads)
    d.raise_first()
    assert d.stamps is not None
    return d.stamps, d.values
