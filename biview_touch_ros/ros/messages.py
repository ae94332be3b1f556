"""ROS message <-> numpy adapters for glove frames and predictions.

Glove frames (one hand, one sample, C taxels in the layout's canonical order), one codec per kind of
the wire types of :data:`~biview_touch_ros.stream.wire_types.WIRE_TYPES` (:func:`decode_glove_message`,
:func:`glove_message`):

* the image row (``IMAGE_ROW``): an Image with encoding ``32FC1``, height 1, width C, step 4*C,
  ``header.stamp`` = sample time. Big-endian pixel data (``is_bigendian = 1``) is accepted and byte-swapped.
* a MultiArray (``MULTIARRAY``): C readings after ``layout.data_offset``; headerless, so the caller
  stamps it (the node uses the arrival time on its clock). A raw glove's (``needs_calibration``): W
  raw ADC counts in wiring order instead; :func:`int_multiarray_to_raw` returns the counts, which a
  :class:`~biview_touch_ros.stream.glove_input.GloveCalibration` turns into a (C,) frame.

Decoding never trusts the sender: a frame with the wrong encoding, shape or width, a truncated
payload or a NaN/inf value raises :class:`FrameError`, whose ``reason`` is one of
:data:`~biview_touch_ros.core.frame_faults.FRAME_DROP_REASONS` (the vocabulary the node, ``replay`` and
``windows`` share) so drops are counted per reason.

The node's input type (``input_type`` parameter) and the ROS type names it expects on the glove
topics: :data:`INPUT_MSG_TYPES` (their rclpy classes: :data:`INPUT_MSG_CLASSES`);
:func:`type_mismatches` names the publishers of any other type
(their messages never reach the node: DDS does not match them).

Predictions go out as ``sensor_msgs/msg/JointState`` used as named, stamped values:
``name`` = :func:`joint_state_names` (the Predictor's ``prediction_names`` followed by
:data:`STATUS_NAMES`), ``position`` = the values in the same order, ``velocity``/``effort`` empty.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from sensor_msgs.msg import JointState
from std_msgs.msg import MultiArrayDimension

from biview_touch_ros.core.frame_faults import FrameError
from biview_touch_ros.stream.wire_types import (
    IMAGE_ROW,
    IMAGE_WIRE,
    INTEGER_INPUT_TYPES,
    MULTIARRAY,
    RAW_DTYPES,
    WIRE_TYPES,
    WireType,
    WireTypeError,
    implementation,
    wire_type,
)

NS_PER_S = 1_000_000_000
IMAGE_ENCODING = IMAGE_WIRE.encoding
# appended after the model's values in every ~/prediction message: 1.0 while that glove is stale
STATUS_NAMES = ("status/left_stale", "status/right_stale")


def message_class(wire: WireType) -> type:
    """The rclpy message class of ``wire`` (from its package's ``msg`` module)."""
    return getattr(importlib.import_module(f"{wire.package}.msg"), wire.message_name)


#: ``input_type`` parameter -> the ROS type name of the glove messages it subscribes
INPUT_MSG_TYPES: dict[str, str] = {k: w.ros_type for k, w in WIRE_TYPES.items()}
#: ``input_type`` -> the rclpy message class of the glove messages
INPUT_MSG_CLASSES: dict[str, type] = {k: message_class(w) for k, w in WIRE_TYPES.items()}
#: rclpy message class -> its wire type
_WIRE_OF_CLASS: dict[type, WireType] = {INPUT_MSG_CLASSES[k]: w for k, w in WIRE_TYPES.items()}
_IMAGE = INPUT_MSG_CLASSES[IMAGE_WIRE.input_type]
#: the MultiArray of readings :func:`frame_to_multiarray` builds by default
_READINGS_MULTIARRAY = next(w for w in WIRE_TYPES.values() if w.kind == MULTIARRAY and not w.needs_calibration)


# ----------------------------------------------------------------------------- time


def stamp_to_ns(stamp: Time) -> int:
    """``builtin_interfaces/Time`` -> integer nanoseconds."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Time:
    """Integer nanoseconds (>= 0) -> ``builtin_interfaces/Time``."""
    ns = int(ns)
    if ns < 0:
        raise ValueError(f"cannot represent a negative time ({ns} ns) as builtin_interfaces/Time")
    return Time(sec=ns // NS_PER_S, nanosec=ns % NS_PER_S)


def image_stamp_ns(msg: Any, what: str = "frame") -> int:
    """An Image's ``header.stamp`` in ns.

    Raises:
        FrameError: ``bad_stamp`` for a negative stamp (not a sample time; stamp 0 and outliers are the
            stream pipeline's to judge, against the side's other stamps).
    """
    ns = stamp_to_ns(msg.header.stamp)
    if ns < 0:
        raise FrameError("bad_stamp", f"{what}: stamp {msg.header.stamp.sec} s {msg.header.stamp.nanosec} ns "
                                      "is negative; expected the sample time")
    return ns


# ----------------------------------------------------------------------------- graph


def type_mismatches_by_type(expected: str, publishers: Sequence[object]) -> dict[str, list[str]]:
    """The publishers of a topic whose type is not ``expected``, grouped by their type, one line each.

    Args:
        expected: the subscribed ROS type, e.g. ``sensor_msgs/msg/Image``.
        publishers: ``TopicEndpointInfo``-like objects (``topic_type``, ``node_name``, ``node_namespace``),
            as ``Node.get_publishers_info_by_topic`` returns them.

    Returns:
        wrong type -> lines, in the order first seen, e.g. ``{"std_msgs/msg/Float32MultiArray":
        ["std_msgs/msg/Float32MultiArray from /probe (expected sensor_msgs/msg/Image)"]}``; {} if none.
    """
    out: dict[str, list[str]] = {}
    for info in publishers:
        kind = str(getattr(info, "topic_type", ""))
        if kind and kind != expected:
            ns = str(getattr(info, "node_namespace", "") or "/").rstrip("/")
            node = f"{ns}/{getattr(info, 'node_name', '?')}"
            line = f"{kind} from {node} (expected {expected})"
            lines = out.setdefault(kind, [])
            if line not in lines:
                lines.append(line)
    return out


def type_mismatches(expected: str, publishers: Sequence[object]) -> list[str]:
    """:func:`type_mismatches_by_type`'s lines, flat: e.g.
    ``["std_msgs/msg/Float32MultiArray from /probe (expected sensor_msgs/msg/Image)"]``; [] if none."""
    return [line for lines in type_mismatches_by_type(expected, publishers).values() for line in lines]


# ----------------------------------------------------------------------------- frames in


def _check_finite(frame: np.ndarray, what: str) -> np.ndarray:
    if not np.isfinite(frame).all():
        bad = np.flatnonzero(~np.isfinite(frame))
        raise FrameError(
            "non_finite",
            f"{what}: {bad.size} NaN/inf value(s), first at taxel {int(bad[0])}; expected finite readings",
        )
    return frame


def image_to_frame(msg: Any, num_taxels: int, what: str = "frame") -> np.ndarray:
    """Decode one 32FC1 1 x C Image into a (C,) float32 frame (a copy, native byte order).

    Args:
        msg: the received Image.
        num_taxels: C, the taxel count of the layout in use.
        what: a name for the source (topic) used in error messages.

    Raises:
        FrameError: wrong encoding, shape, width, truncated data or NaN/inf values.
    """
    if msg.encoding != IMAGE_ENCODING:
        raise FrameError(
            "wrong_encoding", f"{what}: image encoding is {msg.encoding!r}, expected {IMAGE_ENCODING!r}"
        )
    if msg.height != 1:
        raise FrameError(
            "wrong_shape", f"{what}: image is {msg.height}x{msg.width}, expected 1x{num_taxels} (height 1)"
        )
    if msg.width != num_taxels:
        raise FrameError(
            "wrong_width", f"{what}: image width is {msg.width} taxels, expected {num_taxels} (the hand layout's C)"
        )
    need = 4 * num_taxels
    data = msg.data
    if len(data) < need or msg.step < need:
        raise FrameError(
            "truncated", f"{what}: image carries {len(data)} data bytes (step {msg.step}), expected {need} (4 x C)"
        )
    dtype = ">f4" if msg.is_bigendian else "<f4"
    frame = np.frombuffer(data, dtype=dtype, count=num_taxels).astype(np.float32)
    return _check_finite(frame, what)


def multiarray_to_frame(msg: Any, num_taxels: int, what: str = "frame") -> np.ndarray:
    """Decode one Float32MultiArray (C values after ``layout.data_offset``) into a (C,) float32 frame.

    Raises:
        FrameError: wrong value count or NaN/inf values.
    """
    offset = int(msg.layout.data_offset)
    n = len(msg.data) - offset
    if n != num_taxels:
        raise FrameError(
            "wrong_width",
            f"{what}: array holds {n} values after data_offset {offset}, expected {num_taxels} (the hand layout's C)",
        )
    frame = np.asarray(msg.data, dtype=np.float32)[offset:].copy()
    return _check_finite(frame, what)


def int_multiarray_to_raw(msg: Any, expected_width: int, what: str = "frame") -> np.ndarray:
    """Decode one raw integer glove message (W counts after ``layout.data_offset``) into (W,) counts.

    Args:
        msg: a message of a raw-count wire type (``needs_calibration``).
        expected_width: W, the calibration's ``wiring_width``.
        what: a name for the source (topic) used in error messages.

    Returns:
        (W,) counts in wiring order, the wire type's integer dtype, a copy.

    Raises:
        FrameError: ``wrong_width`` (another count, or ``data_offset`` beyond the data), ``undecodable``
            (not an integer glove message, data that are not integers of its type).
    """
    wire = _WIRE_OF_CLASS.get(type(msg))
    if wire is None or not wire.needs_calibration:
        raise FrameError("undecodable", f"{what}: a {type(msg).__name__} is not a raw integer glove message "
                                        f"(expected one of {', '.join(INTEGER_INPUT_TYPES.values())})")
    offset = int(msg.layout.data_offset)
    total = len(msg.data)
    if offset > total:
        raise FrameError("wrong_width", f"{what}: layout.data_offset {offset} exceeds the {total} data values; "
                                        f"expected {expected_width} counts (the calibration's wiring_width)")
    n = total - offset
    if n != expected_width:
        raise FrameError("wrong_width", f"{what}: array holds {n} counts after data_offset {offset}, expected "
                                        f"{expected_width} (the calibration's wiring_width)")
    dtype = wire.dtype
    try:
        raw = np.asarray(msg.data, dtype=dtype)
    except (TypeError, ValueError, OverflowError) as exc:
        raise FrameError("undecodable", f"{what}: data are not {dtype} counts: {exc}") from None
    return raw[offset:].copy()


def _decode_image_row(msg: Any, wire: WireType, width: int, what: str) -> tuple[np.ndarray, int | None]:
    if wire.dtype != np.float32 or wire.encoding != IMAGE_ENCODING:
        raise WireTypeError(f"ros.messages decodes {IMAGE_ENCODING} float32 Images only, not the {wire.encoding} "
                            f"{wire.dtype} Images of input_type {wire.input_type} ({wire.ros_type})")
    return image_to_frame(msg, width, what), image_stamp_ns(msg, what)


def _decode_multiarray(msg: Any, wire: WireType, width: int, what: str) -> tuple[np.ndarray, int | None]:
    if wire.needs_calibration:
        return int_multiarray_to_raw(msg, width, what), None
    return multiarray_to_frame(msg, width, what), None


#: the decoder of each wire kind (:data:`~biview_touch_ros.stream.wire_types.KINDS`)
GLOVE_DECODERS: dict[str, Callable[[Any, WireType, int, str], tuple[np.ndarray, int | None]]] = {
    IMAGE_ROW: _decode_image_row,
    MULTIARRAY: _decode_multiarray,
}


def decode_glove_message(msg: Any, wire: WireType, width: int, what: str = "frame") -> tuple[np.ndarray, int | None]:
    """Decode one glove message of ``wire`` (a registry wire type).

    Args:
        msg: the received message (``wire``'s rclpy class).
        wire: the subscribed wire type (:func:`~biview_touch_ros.stream.wire_types.wire_type`).
        width: values expected: C readings, or W counts (the calibration's ``wiring_width``) for a raw glove.
        what: a name for the source (topic) used in error messages.

    Returns:
        ``(values, stamp_ns)``: (C,) float32 readings or, ``wire.needs_calibration``, (W,) raw counts of
        ``wire.dtype``; the header stamp (``wire.stamped``) or None (the caller stamps it on arrival).

    Raises:
        FrameError: a message of another type, or one that does not decode (its drop reason).
        WireTypeError: a wire type this module has no decoder for.
    """
    decoder = implementation(GLOVE_DECODERS, wire, "ros.messages")
    if type(msg) is not (INPUT_MSG_CLASSES.get(wire.input_type) or message_class(wire)):
        raise FrameError("undecodable", f"{what}: a {type(msg).__name__} is not a {wire.ros_type} "
                                        f"(input_type {wire.input_type})")
    return decoder(msg, wire, width, what)


# ----------------------------------------------------------------------------- frames out


def frame_to_image(frame: np.ndarray, stamp_ns: int, frame_id: str) -> Any:
    """(C,) frame -> 32FC1 1 x C Image stamped ``stamp_ns`` (little-endian data)."""
    f = np.ascontiguousarray(frame, dtype="<f4")
    if f.ndim != 1:
        raise ValueError(f"frame_to_image: expected a (C,) frame, got shape {f.shape}")
    msg = _IMAGE()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.height = 1
    msg.width = int(f.shape[0])
    msg.encoding = IMAGE_ENCODING
    msg.is_bigendian = 0
    msg.step = 4 * int(f.shape[0])
    msg.data = f.tobytes()
    return msg


def frame_to_multiarray(frame: np.ndarray, label: str = "taxels", input_type: str = "") -> Any:
    """(C,) frame -> the readings MultiArray of ``input_type`` (default: the first such wire type, float32) with
    one dimension named ``label``."""
    f = np.ascontiguousarray(frame, dtype=np.float32)
    if f.ndim != 1:
        raise ValueError(f"frame_to_multiarray: expected a (C,) frame, got shape {f.shape}")
    wire = wire_type(input_type) if input_type else _READINGS_MULTIARRAY
    if wire.kind != MULTIARRAY or wire.needs_calibration:
        raise ValueError(f"frame_to_multiarray: {wire.input_type} ({wire.ros_type}) is not a MultiArray of readings")
    msg = INPUT_MSG_CLASSES[wire.input_type]()
    msg.layout.dim = [MultiArrayDimension(label=label, size=int(f.shape[0]), stride=int(f.shape[0]))]
    msg.data = f.astype(wire.dtype, copy=False)
    return msg


def raw_to_int_multiarray(counts: np.ndarray, input_type: str, label: str = "taxels") -> Any:
    """(W,) raw counts in wiring order -> the integer MultiArray of ``input_type`` (one dimension ``label``).

    Raises:
        ValueError: not an integer input type, not (W,), or counts outside the type's range.
    """
    if input_type not in RAW_DTYPES:
        raise ValueError(f"raw_to_int_multiarray: {input_type!r} is not one of {list(INTEGER_INPUT_TYPES)}")
    c = np.asarray(counts)
    if c.ndim != 1:
        raise ValueError(f"raw_to_int_multiarray: expected (W,) counts, got shape {c.shape}")
    dtype = RAW_DTYPES[input_type]
    info = np.iinfo(dtype)
    if c.size and (int(c.min()) < info.min or int(c.max()) > info.max):
        raise ValueError(f"raw_to_int_multiarray: counts in [{int(c.min())}, {int(c.max())}] do not fit {dtype}")
    msg = INPUT_MSG_CLASSES[input_type]()
    msg.layout.dim = [MultiArrayDimension(label=label, size=int(c.size), stride=int(c.size))]
    msg.data = np.ascontiguousarray(c, dtype=dtype)
    return msg


def _encode_image_row(values: np.ndarray, wire: WireType, stamp_ns: int, frame_id: str) -> Any:
    if wire.dtype != np.float32 or wire.encoding != IMAGE_ENCODING:
        raise WireTypeError(f"ros.messages encodes {IMAGE_ENCODING} float32 Images only, not the {wire.encoding} "
                            f"{wire.dtype} Images of input_type {wire.input_type} ({wire.ros_type})")
    return frame_to_image(values, stamp_ns, frame_id)


def _encode_multiarray(values: np.ndarray, wire: WireType, stamp_ns: int, frame_id: str) -> Any:
    if wire.needs_calibration:
        return raw_to_int_multiarray(values, wire.input_type)
    return frame_to_multiarray(values, input_type=wire.input_type)


#: the encoder of each wire kind (:data:`~biview_touch_ros.stream.wire_types.KINDS`)
GLOVE_ENCODERS: dict[str, Callable[[np.ndarray, WireType, int, str], Any]] = {
    IMAGE_ROW: _encode_image_row,
    MULTIARRAY: _encode_multiarray,
}


def glove_message(values: np.ndarray, wire: WireType, stamp_ns: int = 0, frame_id: str = "") -> Any:
    """The glove message of ``wire`` carrying ``values``: (C,) readings, or (W,) counts for a raw glove.

    ``stamp_ns`` and ``frame_id`` go into the header of a stamped type (ignored for a headerless one).

    Raises:
        ValueError: values of the wrong shape or range (:func:`frame_to_image`, :func:`raw_to_int_multiarray`).
        WireTypeError: a wire type this module has no encoder for.
    """
    return implementation(GLOVE_ENCODERS, wire, "ros.messages")(values, wire, stamp_ns, frame_id)


# ----------------------------------------------------------------------------- predictions


def joint_state_names(prediction_names: Sequence[str]) -> list[str]:
    """Names of a ``~/prediction`` message: the model's ``prediction_names`` then :data:`STATUS_NAMES`."""
    return [*prediction_names, *STATUS_NAMES]


def prediction_to_joint_state(
    names: Sequence[str],
    values: np.ndarray,
    stamp_ns: int,
    stale: tuple[bool, bool] = (False, False),
    frame_id: str = "",
) -> JointState:
    """Named values (F,) + stale flags (left, right) -> JointState stamped ``stamp_ns``.

    Args:
        names: F + 2 names from :func:`joint_state_names`.
        values: (F,) the Prediction's ``values()`` in ``prediction_names`` order.
        stamp_ns: stamp of the window's last frame.
        stale: whether the left / right glove was stale when the window was formed.
        frame_id: header frame id.
    """
    vals = np.asarray(values, dtype=np.float64).ravel()
    if len(names) != vals.size + len(STATUS_NAMES):
        raise ValueError(
            f"prediction_to_joint_state: {len(names)} names for {vals.size} values + {len(STATUS_NAMES)} status"
            " flags; build names with joint_state_names(prediction_names)"
        )
    msg = JointState()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.name = list(names)
    msg.position = [*vals.tolist(), float(stale[0]), float(stale[1])]
    return msg


def joint_state_to_dict(msg: JointState) -> dict[str, float]:
    """``~/prediction`` message -> ``{name: value}`` (for consumers such as the demo and tests)."""
    if len(msg.name) != len(msg.position):
        raise ValueError(f"JointState has {len(msg.name)} names but {len(msg.position)} positions")
    return dict(zip(msg.name, (float(v) for v in msg.position), strict=True))
