"""Vectorized CDR (little-endian, ROS 2) serialization of fixed-layout messages.

For a topic whose message size never changes (fixed ``frame_id``, fixed image width), every
message has the same byte layout: a template is built once and the per-message fields (stamp,
pixel data, pose) are written into an (N, L) uint8 array with numpy. Layouts follow the XCDR1
rules the ROS 2 RMWs use: 4-byte encapsulation header ``00 01 00 00`` (CDR_LE), then each
primitive aligned to its size relative to the end of that header; strings are a uint32 length
including the terminating NUL, then the bytes. The test suite checks the bytes against
``rosbags`` ``Typestore.serialize_cdr``.
"""

from __future__ import annotations

import numpy as np

from biview_touch_ros.stream.wire_types import IMAGE_WIRE

_ENCAPSULATION = b"\x00\x01\x00\x00"


class _Layout:
    """Builds a message template and records field offsets (absolute, header included)."""

    def __init__(self) -> None:
        self.buf = bytearray(_ENCAPSULATION)
        self.fields: dict[str, int] = {}

    def _align(self, n: int) -> None:
        pad = (-(len(self.buf) - 4)) % n
        self.buf += b"\x00" * pad

    def prim(self, name: str, size: int, value: bytes | None = None) -> None:
        self._align(size)
        self.fields[name] = len(self.buf)
        self.buf += value if value is not None else b"\x00" * size

    def string(self, s: str) -> None:
        data = s.encode() + b"\x00"
        self.prim("_strlen", 4, np.uint32(len(data)).tobytes())
        self.buf += data

    def blob(self, name: str, nbytes: int) -> None:
        self.prim(f"{name}_len", 4, np.uint32(nbytes).tobytes())
        self.fields[name] = len(self.buf)
        self.buf += b"\x00" * nbytes


def _stamp_bytes(stamp_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """builtin_interfaces/Time (sec int32, nanosec uint32) as (N, 4) uint8 arrays."""
    sec = (stamp_ns // 1_000_000_000).astype("<i4")
    nsec = (stamp_ns % 1_000_000_000).astype("<u4")
    return sec.view(np.uint8).reshape(-1, 4), nsec.view(np.uint8).reshape(-1, 4)


class ImageCdr:
    """The image-row glove wire type (:data:`~biview_touch_ros.stream.wire_types.IMAGE_WIRE`: a
    ``sensor_msgs/msg/Image`` with height 1, ``width`` float32 pixels, encoding 32FC1)."""

    def __init__(self, frame_id: str, width: int) -> None:
        if IMAGE_WIRE.dtype != np.float32:
            raise ValueError(f"ImageCdr writes float32 pixels, not the {IMAGE_WIRE.dtype} of {IMAGE_WIRE.input_type}")
        lay = _Layout()
        lay.prim("sec", 4)
        lay.prim("nsec", 4)
        lay.string(frame_id)
        lay.prim("height", 4, np.uint32(1).tobytes())
        lay.prim("width", 4, np.uint32(width).tobytes())
        lay.string(IMAGE_WIRE.encoding)
        lay.prim("is_bigendian", 1, b"\x00")
        lay.prim("step", 4, np.uint32(4 * width).tobytes())
        lay.blob("data", 4 * width)
        self.template = np.frombuffer(bytes(lay.buf), dtype=np.uint8)
        self.fields = lay.fields
        self.width = width

    @property
    def size(self) -> int:
        """Bytes per message."""
        return int(self.template.size)

    def serialize(self, stamp_ns: np.ndarray, frames: np.ndarray) -> np.ndarray:
        """(N, size) uint8 messages for stamps (N,) int64 ns and frames (N, width) float32."""
        n = len(stamp_ns)
        if frames.shape != (n, self.width):
            raise ValueError(f"frames must be ({n}, {self.width}), got {frames.shape}")
        out = np.tile(self.template, (n, 1))
        sec, nsec = _stamp_bytes(np.asarray(stamp_ns, dtype=np.int64))
        f = self.fields
        out[:, f["sec"]:f["sec"] + 4] = sec
        out[:, f["nsec"]:f["nsec"] + 4] = nsec
        data = np.ascontiguousarray(frames, dtype="<f4").view(np.uint8).reshape(n, 4 * self.width)
        out[:, f["data"]:f["data"] + 4 * self.width] = data
        return out


class PoseStampedCdr:
    """``geometry_msgs/msg/PoseStamped`` (poses (N, 7): x, y, z, qx, qy, qz, qw as float64)."""

    def __init__(self, frame_id: str) -> None:
        lay = _Layout()
        lay.prim("sec", 4)
        lay.prim("nsec", 4)
        lay.string(frame_id)
        lay.prim("pose", 8)
        lay.buf += b"\x00" * (7 * 8 - 8)
        self.template = np.frombuffer(bytes(lay.buf), dtype=np.uint8)
        self.fields = lay.fields

    @property
    def size(self) -> int:
        """Bytes per message."""
        return int(self.template.size)

    def serialize(self, stamp_ns: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """(N, size) uint8 messages for stamps (N,) int64 ns and poses (N, 7) float64."""
        n = len(stamp_ns)
        if poses.shape != (n, 7):
            raise ValueError(f"poses must be ({n}, 7), got {poses.shape}")
        out = np.tile(self.template, (n, 1))
        sec, nsec = _stamp_bytes(np.asarray(stamp_ns, dtype=np.int64))
        f = self.fields
        out[:, f["sec"]:f["sec"] + 4] = sec
        out[:, f["nsec"]:f["nsec"] + 4] = nsec
        out[:, f["pose"]:f["pose"] + 56] = np.ascontiguousarray(poses, dtype="<f8").view(np.uint8).reshape(n, 56)
        return out
