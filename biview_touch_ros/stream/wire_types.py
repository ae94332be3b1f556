"""The glove input wire types: the one table of what a glove taxel topic may carry.

Each :class:`WireType` names an ``input_type`` (the node's and simulator's parameter value), the
ROS type of its messages, how the message lays out its values (:attr:`WireType.kind`), the numpy
dtype of those values, whether the message carries its sample time (``header.stamp``) or is
stamped on arrival (live: the node's clock; offline: the bag's log time), and whether its values
are raw ADC counts that need a :class:`~biview_touch_ros.stream.glove_input.GloveCalibration`.

Every consumer reads this table and implements each :data:`KINDS` entry its own way, looked up with
:func:`implementation` (an unimplemented kind fails naming the wire type):

* :mod:`biview_touch_ros.ros.messages`: rclpy message <-> numpy (the node, the graph probe);
* :mod:`biview_touch_ros.data.cdr` and :mod:`biview_touch_ros.data.bagio`: serialized CDR in bags;
* :mod:`biview_touch_ros.ros.glove_sim_node`: what the simulator publishes;
* :mod:`biview_touch_ros.stream.settings`: the ``input_type`` choices.

Adding a wire type of an existing kind (say ``std_msgs/msg/Int32MultiArray`` counts) is one row of
:data:`WIRE_TYPES`; a new kind needs an implementation in each consumer. No ROS import here.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

__all__ = ["BY_ROS_TYPE", "IMAGE_ROW", "IMAGE_WIRE", "INPUT_TYPES", "INTEGER_INPUT_TYPES", "INTEGER_MSG_TYPES",
           "KINDS", "MULTIARRAY", "RAW_DTYPES", "SAMPLE_STAMPED", "WIRE_TYPES", "WireType", "WireTypeError",
           "implementation", "is_integer_input", "wire_of_ros_type", "wire_type"]

#: kind: ``sensor_msgs/msg/Image`` of height 1 and width C, one pixel per taxel (``encoding``)
IMAGE_ROW = "image_row"
#: kind: a ``std_msgs/msg/*MultiArray``, its values after ``layout.data_offset``
MULTIARRAY = "multiarray"
KINDS: tuple[str, ...] = (IMAGE_ROW, MULTIARRAY)


class WireTypeError(ValueError):
    """An unknown wire type, or one a consumer has no implementation for (the message names it)."""


@dataclass(frozen=True)
class WireType:
    """One glove input wire type.

    Attributes:
        input_type: the ``input_type`` parameter value, e.g. ``"uint16_multiarray"``.
        ros_type: the ROS type name of its messages, e.g. ``"std_msgs/msg/UInt16MultiArray"``.
        kind: how the message holds its values: :data:`IMAGE_ROW` or :data:`MULTIARRAY`.
        dtype: the numpy dtype of one value on the wire (float32 readings or integer counts).
        stamped: True: ``header.stamp`` is the sample time; False: headerless, stamped on arrival
            (the node's clock) or with the bag's log time.
        needs_calibration: the values are raw ADC counts in wiring order (W per message), turned into
            (C,) readings by a calibration; False: C readings in the model's input units.
        encoding: the Image pixel encoding (:data:`IMAGE_ROW` only, else ``""``).
    """

    input_type: str
    ros_type: str
    kind: str
    dtype: np.dtype
    stamped: bool
    needs_calibration: bool
    encoding: str = ""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise WireTypeError(f"wire type {self.input_type}: kind {self.kind!r}, expected one of {list(KINDS)}")
        if self.needs_calibration != (self.dtype.kind in "iu"):
            raise WireTypeError(f"wire type {self.input_type}: raw counts (needs_calibration) are integers and "
                                f"readings are floats, got dtype {self.dtype} with needs_calibration "
                                f"{self.needs_calibration}")

    @property
    def stamp_source(self) -> str:
        """``"header"`` (stamped) or ``"log_time"`` (arrival / bag log time)."""
        return "header" if self.stamped else "log_time"

    @property
    def package(self) -> str:
        """The ROS package of the message, e.g. ``"std_msgs"``."""
        return self.ros_type.split("/")[0]

    @property
    def message_name(self) -> str:
        """The message's class name, e.g. ``"UInt16MultiArray"``."""
        return self.ros_type.split("/")[-1]


def _row(input_type: str, ros_type: str, kind: str, dtype: type, stamped: bool, encoding: str = "") -> WireType:
    dt = np.dtype(dtype)
    return WireType(input_type, ros_type, kind, dt, stamped, dt.kind in "iu", encoding)


#: ``input_type`` -> its wire type, in the order the ``input_type`` choices are listed
WIRE_TYPES: dict[str, WireType] = {w.input_type: w for w in (
    _row("image", "sensor_msgs/msg/Image", IMAGE_ROW, np.float32, stamped=True, encoding="32FC1"),
    _row("float32_multiarray", "std_msgs/msg/Float32MultiArray", MULTIARRAY, np.float32, stamped=False),
    _row("uint8_multiarray", "std_msgs/msg/UInt8MultiArray", MULTIARRAY, np.uint8, stamped=False),
    _row("uint16_multiarray", "std_msgs/msg/UInt16MultiArray", MULTIARRAY, np.uint16, stamped=False),
    _row("int16_multiarray", "std_msgs/msg/Int16MultiArray", MULTIARRAY, np.int16, stamped=False),
)}

#: the wire type of the synthetic corpus and the simulator's pre-serialized frames (32FC1 Image)
IMAGE_WIRE: WireType = next(w for w in WIRE_TYPES.values() if w.kind == IMAGE_ROW)
#: ROS type name -> its wire type
BY_ROS_TYPE: dict[str, WireType] = {w.ros_type: w for w in WIRE_TYPES.values()}
#: the ``input_type`` choices
INPUT_TYPES: tuple[str, ...] = tuple(WIRE_TYPES)
#: input types whose frames carry their sample time (``header.stamp``)
SAMPLE_STAMPED: tuple[str, ...] = tuple(k for k, w in WIRE_TYPES.items() if w.stamped)
#: ``input_type`` of a raw integer glove -> the ROS type name of its messages
INTEGER_INPUT_TYPES: dict[str, str] = {k: w.ros_type for k, w in WIRE_TYPES.items() if w.needs_calibration}
#: ROS type name -> ``input_type`` (bag topics of these types are raw counts)
INTEGER_MSG_TYPES: dict[str, str] = {v: k for k, v in INTEGER_INPUT_TYPES.items()}
#: ``input_type`` of a raw integer glove -> the numpy dtype of its counts
RAW_DTYPES: dict[str, np.dtype] = {k: w.dtype for k, w in WIRE_TYPES.items() if w.needs_calibration}

Impl = TypeVar("Impl")


def wire_type(input_type: str) -> WireType:
    """The wire type of ``input_type``.

    Raises:
        WireTypeError: not in :data:`WIRE_TYPES` (the message lists the known ones).
    """
    try:
        return WIRE_TYPES[input_type]
    except KeyError:
        raise WireTypeError(f"unknown input_type {input_type!r}, expected one of {list(WIRE_TYPES)}") from None


def wire_of_ros_type(ros_type: str) -> WireType:
    """The wire type whose messages are of ROS type ``ros_type``.

    Raises:
        WireTypeError: no glove wire type has that ROS type.
    """
    try:
        return BY_ROS_TYPE[ros_type]
    except KeyError:
        raise WireTypeError(f"{ros_type!r} is not a glove input type, expected one of {list(BY_ROS_TYPE)}") from None


def is_integer_input(input_type: str) -> bool:
    """Whether ``input_type`` carries raw integer counts (and so needs a calibration)."""
    w = WIRE_TYPES.get(input_type)
    return w is not None and w.needs_calibration


def implementation(impls: Mapping[str, Impl], wire: WireType, consumer: str) -> Impl:
    """A consumer's implementation for ``wire``'s kind (``impls``: kind -> implementation).

    Raises:
        WireTypeError: ``consumer`` implements no such kind (the message names the wire type).
    """
    try:
        return impls[wire.kind]
    except KeyError:
        raise WireTypeError(f"{consumer} has no implementation for the {wire.kind!r} messages of input_type "
                            f"{wire.input_type} ({wire.ros_type}); it implements {sorted(impls)}") from None
