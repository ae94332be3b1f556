"""ROS message <-> numpy adapters for glove frames and predictions.

Glove frames (one hand, one sample, C taxels in the layout's canonical order):

* ``sensor_msgs/msg/Image``: encoding ``32FC1``, height 1, width C, step 4*C, ``header.stamp`` =
  sample time. Big-endian pixel data (``is_bigendian = 1``) is accepted and byte-swapped.
* ``std_msgs/msg/Float32MultiArray``: C values after ``layout.data_offset``; headerless, so the
  caller stamps it (the node uses the arrival time on its clock).
* ``std_msgs/msg/UInt8MultiArray``, ``UInt16MultiArray``, ``Int16MultiArray`` (raw gloves): W raw
  ADC counts in wiring order after ``layout.data_offset``, headerless too;
  :func:`int_multiarray_to_raw` returns the counts, which a
  :class:`~biview_touch_ros.stream.glove_input.GloveCalibration` turns into a (C,) frame.

Decoding never trusts the sender: a frame with the wrong encoding, shape or width, a truncated
payload or a NaN/inf value raises :class:`FrameError`, whose ``reason`` is one of
:data:`~biview_touch_ros.core.frame_faults.FRAME_DROP_REASONS` (the vocabulary the node, ``replay`` and
``windows`` share) so drops are counted per reason.

The node's input type (``input_type`` parameter) and the ROS type names it expects on the glove
topics: :data:`INPUT_MSG_TYPES`; :func:`type_mismatches` names the publishers of any other type
(their messages never reach the node: DDS does not match them).

Predictions go out as ``sensor_msgs/msg/JointState`` used as named, stamped values:
``name`` = :func:`joint_state_names` (the Predictor's ``prediction_names`` followed by
:data:`STATUS_NAMES`), ``position`` = the values in the same order, ``velocity``/``effort`` empty.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Float32MultiArray, Int16MultiArray, MultiArrayDimension, UInt8MultiArray, UInt16MultiArray

from biview_touch_ros.core.frame_faults import FrameError
from biview_touch_ros.stream.glove_input import INTEGER_INPUT_TYPES, RAW_DTYPES

NS_PER_S = 1_000_000_000
IMAGE_ENCODING = "32FC1"
# appended after the model's values in every ~/prediction message: 1.0 while that glove is stale
STATUS_NAMES = ("status/left_stale", "status/right_stale")


#: ``input_type`` parameter -> the ROS type name of the glove messages it subscribes
INPUT_MSG_TYPES = {"image": "sensor_msgs/msg/Image", "float32_multiarray": "std_msgs/msg/Float32MultiArray",
                   **INTEGER_INPUT_TYPES}
#: ``input_type`` -> the rclpy message class of the glove messages
INPUT_MSG_CLASSES: dict[str, type] = {"image": Image, "float32_multiarray": Float32MultiArray,
                                      "uint8_multiarray": UInt8MultiArray, "uint16_multiarray": UInt16MultiArray,
                                      "int16_multiarray": Int16MultiArray}
#: integer message class -> its ``input_type``
_INT_INPUT_OF: dict[type, str] = {UInt8MultiArray: "uint8_multiarray", UInt16MultiArray: "uint16_multiarray",
                                  Int16MultiArray: "int16_multiarray"}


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


def image_stamp_ns(msg: Image, what: str = "frame") -> int:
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


def image_to_frame(msg: Image, num_taxels: int, what: str = "frame") -> np.ndarray:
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


def multiarray_to_frame(msg: Float32MultiArray, num_taxels: int, what: str = "frame") -> np.ndarray:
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


def int_multiarray_to_raw(msg: UInt8MultiArray | UInt16MultiArray | Int16MultiArray, expected_width: int,
                          what: str = "frame") -> np.ndarray:
    """Decode one raw integer glove message (W counts after ``layout.data_offset``) into (W,) counts.

    Args:
        msg: a UInt8MultiArray, UInt16MultiArray or Int16MultiArray.
        expected_width: W, the calibration's ``wiring_width``.
        what: a name for the source (topic) used in error messages.

    Returns:
        (W,) counts in wiring order, the message's integer dtype (uint8 / uint16 / int16), a copy.

    Raises:
        FrameError: ``wrong_width`` (another count, or ``data_offset`` beyond the data), ``undecodable``
            (not an integer glove message, data that are not integers of its type).
    """
    input_type = _INT_INPUT_OF.get(type(msg))
    if input_type is None:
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
    dtype = RAW_DTYPES[input_type]
    try:
        raw = np.asarray(msg.data, dtype=dtype)
    except (TypeError, ValueError, OverflowError) as exc:
        raise FrameError("undecodable", f"{what}: data are not {dtype} counts: {exc}") from None
    return raw[offset:].copy()


# ----------------------------------------------------------------------------- frames out


def frame_to_image(frame: np.ndarray, stamp_ns: int, frame_id: str) -> Image:
    """(C,) frame -> 32FC1 1 x C Image stamped ``stamp_ns`` (little-endian data)."""
    f = np.ascontiguousarray(frame, dtype="<f4")
    if f.ndim != 1:
        raise ValueError(f"frame_to_image: expected a (C,) frame, got shape {f.shape}")
    msg = Image()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.height = 1
    msg.width = int(f.shape[0])
    msg.encoding = IMAGE_ENCODING
    msg.is_bigendian = 0
    msg.step = 4 * int(f.shape[0])
    msg.data = f.tobytes()
    return msg


def frame_to_multiarray(frame: np.ndarray, label: str = "taxels") -> Float32MultiArray:
    """(C,) frame -> Float32MultiArray with one dimension named ``label``."""
    f = np.ascontiguousarray(frame, dtype=np.float32)
    if f.ndim != 1:
        raise ValueError(f"frame_to_multiarray: expected a (C,) frame, got shape {f.shape}")
    msg = Float32MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=label, size=int(f.shape[0]), stride=int(f.shape[0]))]
    msg.data = f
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
    data = np.ascontiguousarray(c, dtype=dtype)
    msg.data = data.tobytes() if input_type == "uint8_multiarray" else data
    return msg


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
