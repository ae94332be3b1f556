"""ROS parameters of the package's nodes: the settings tables of ``config/node.yaml`` as ROS parameter descriptors.

Every parameter, its meaning, unit and bounds is declared once, in the ML core
(:mod:`biview_touch_ros.stream.settings`: :data:`~biview_touch_ros.stream.settings.NODE_TABLES`,
read from ``config/node.yaml`` by :class:`~biview_touch_ros.stream.settings.NodeSettings`, which
also gives the defaults). This module only maps those fields to ROS: a :class:`ParamSpec` per
dotted name (``sync.slop_ms``) with its ``ParameterDescriptor`` (description, constraints,
inclusive ranges, read-only flag), plus the checks that need the file system (a model / layout /
corpus config file must exist). Values given with ``--params-file`` or ``-p`` override the
defaults as usual in ROS.

Validation: :func:`check_value` applies a spec's field (:func:`biview_touch_ros.core.schema.check`: type,
choices, bounds, pattern) and its file check, and returns a reason string or ``None``. The node
uses it twice: once on the values it starts with (an invalid value ->
:class:`~biview_touch_ros.core.schema.ConfigError`, the process exits non-zero with the reason) and in
its on-set-parameters callback, so a bad runtime change is refused with the reason while the node
keeps its old value. Rules across parameters (``sync.jitter_ms`` below the period of
``frame_rate_hz`` when ``sync.rate_aware``) are :meth:`~biview_touch_ros.stream.settings.StreamSettings.from_params`'s;
the node applies them at start-up and to every change of a stream parameter, on the values as they
would be. ``read_only`` parameters (those needing a restart: topics, QoS, input type,
layout, window, thread count) are enforced by rclpy through the descriptor.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

from biview_touch_ros.core.resources import config_path
from biview_touch_ros.core.schema import ConfigError, Field, check, interval
from biview_touch_ros.stream.settings import (
    GLOVE_SIM_NODE,
    INFERENCE_NODE,
    INPUT_TYPES,
    NODE_TABLES,
    QOS_PROFILES,
    NodeSettings,
    flat_table,
)

__all__ = ["GLOVE_SIM_NODE", "GLOVE_SIM_SPECS", "INFERENCE_NODE", "INFERENCE_SPECS", "INPUT_TYPES", "NODE_CONFIG",
           "QOS_PROFILES", "ParamSpec", "check_value", "config_path", "declare_params", "load_defaults", "make_qos",
           "node_specs", "spec_table"]

NODE_CONFIG = "node.yaml"
_INT_MAX = 2**62
_PY_TYPES: dict[str, type] = {"str": str, "int": int, "float": float, "bool": bool}


@dataclass(frozen=True)
class ParamSpec:
    """One ROS parameter: a settings field under its dotted name, plus what only ROS needs.

    Attributes:
        name: dotted name, e.g. ``sync.slop_ms``.
        field: its declaration (type, bounds, choices, description) in ``stream_settings.NODE_TABLES``.
        read_only: fixed after start-up (needs a restart / reconfigure).
        check: extra rule ``value -> reason | None`` (a file that must exist).
    """

    name: str
    field: Field
    read_only: bool = False
    check: Callable[[Any], str | None] | None = None

    @property
    def kind(self) -> type:
        """Python type of the value: ``str``, ``int``, ``float`` or ``bool`` (choices: their type)."""
        if self.field.kind == "choice":
            return type(self.field.choices[0])
        return _PY_TYPES[self.field.kind]

    @property
    def description(self) -> str:
        """What it does, with its unit."""
        return self.field.doc

    def constraints(self) -> str:
        """Human-readable constraint text for the descriptor."""
        f = self.field
        parts = []
        if f.choices:
            parts.append("one of " + ", ".join(map(str, f.choices)))
        if interval(f):
            parts.append(f"in {interval(f)}")
        if f.pattern:
            parts.append(f"matching {f.pattern}")
        if self.read_only:
            parts.append("read-only after start-up")
        return "; ".join(parts)

    def descriptor(self) -> ParameterDescriptor:
        """The rclpy descriptor; closed bounds become ranges, enforced by rclpy itself too (open ones: by us)."""
        f = self.field
        d = ParameterDescriptor(name=self.name, description=self.description,
                                additional_constraints=self.constraints(), read_only=self.read_only)
        closed = (f.lo is not None or f.hi is not None) and not f.lo_open and not f.hi_open
        if closed and f.kind == "int":
            lo = int(f.lo) if f.lo is not None else -_INT_MAX
            hi = int(f.hi) if f.hi is not None else _INT_MAX
            d.integer_range = [IntegerRange(from_value=lo, to_value=hi, step=0)]
        elif closed and f.kind == "float":
            lo = float(f.lo) if f.lo is not None else -math.inf
            hi = float(f.hi) if f.hi is not None else math.inf
            d.floating_point_range = [FloatingPointRange(from_value=lo, to_value=hi, step=0.0)]
        return d


# ----------------------------------------------------------------------------- what only ROS adds


def _existing_file_or_empty(value: str) -> str | None:
    if value == "":
        return None
    p = Path(value).expanduser()
    if not p.exists():
        return f"file not found: {p}"
    if not p.is_file():
        return f"not a file: {p}"
    return None


def _config_file(value: str) -> str | None:
    try:
        config_path(value, value if os.sep in value else None)
    except FileNotFoundError as exc:
        return str(exc)
    return None


#: parameters fixed after start-up, per node
READ_ONLY: dict[str, frozenset[str]] = {
    INFERENCE_NODE: frozenset({
        "layout_path", "torch_threads", "window", "input_type", "qos.profile", "qos.depth", "sync.queue_size",
        "sync.regression_tolerance_ms", "stale.check_period_s", "diagnostics.period_s", "diagnostics.latency_samples",
        "autostart",
    }),
    GLOVE_SIM_NODE: frozenset({
        "corpus_config", "rate_hz", "seed", "tasks", "start_session", "input_type", "qos.profile", "qos.depth",
        "publish_force", "publish_wrist", "ground_truth_window", "tick_hz", "max_catchup_messages",
    }),
}
#: file checks, per parameter name
CHECKS: dict[str, Callable[[Any], str | None]] = {
    "model_path": _existing_file_or_empty,
    "layout_path": _existing_file_or_empty,
    "corpus_config": _config_file,
}


def node_specs(node: str) -> tuple[ParamSpec, ...]:
    """Every parameter of ``node`` (``inference_node`` / ``glove_sim_node``), in ``node.yaml`` order."""
    ro = READ_ONLY[node]
    return tuple(ParamSpec(name, f, read_only=name in ro, check=CHECKS.get(name))
                 for name, f in flat_table(NODE_TABLES[node]).items())


INFERENCE_SPECS: tuple[ParamSpec, ...] = node_specs(INFERENCE_NODE)
GLOVE_SIM_SPECS: tuple[ParamSpec, ...] = node_specs(GLOVE_SIM_NODE)


# ----------------------------------------------------------------------------- defaults & checks


def load_defaults(node_key: str, path: str | os.PathLike | None = None) -> dict[str, Any]:
    """Defaults of ``node_key`` (dotted names) from ``config/node.yaml`` (or ``path``).

    Raises:
        ConfigError: unknown, missing or invalid values (naming the file and the key path).
    """
    return NodeSettings.load(path).parameters(node_key)


def check_value(spec: ParamSpec, value: Any) -> str | None:
    """Reason why ``value`` is not acceptable for ``spec`` (``"<name>: ..."``), or ``None`` when it is."""
    try:
        check(value, spec.field, spec.name)
    except ConfigError as exc:
        return str(exc)
    if spec.check is not None:
        reason = spec.check(value)
        return None if reason is None else f"{spec.name}: {reason}"
    return None


def declare_params(node: Node, specs: Sequence[ParamSpec], defaults: Mapping[str, Any]) -> dict[str, Any]:
    """Declare every spec on ``node`` (defaults overridden by the node's parameter overrides) and validate.

    Returns:
        ``{name: value}`` of the values in effect.

    Raises:
        ConfigError: an override of the wrong type, out of range, or failing its rule, naming it.
    """
    values: dict[str, Any] = {}
    for spec in specs:
        try:
            param = node.declare_parameter(spec.name, defaults[spec.name], spec.descriptor())
        except (InvalidParameterTypeException, InvalidParameterValueException) as exc:
            raise ConfigError(f"parameter '{spec.name}': {exc} ({spec.description}; {spec.constraints()})") from None
        reason = check_value(spec, param.value)
        if reason:
            raise ConfigError(f"parameter {reason} ({spec.description})")
        values[spec.name] = param.value
    return values


def make_qos(profile: str, depth: int) -> QoSProfile:
    """``sensor_data`` (best effort, keep last ``depth``) or ``reliable`` (reliable, keep last ``depth``)."""
    if profile == "sensor_data":
        q = QoSProfile(depth=depth)
        q.history = HistoryPolicy.KEEP_LAST
        q.reliability = qos_profile_sensor_data.reliability
        q.durability = qos_profile_sensor_data.durability
        return q
    if profile == "reliable":
        return QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)
    raise ValueError(f"unknown QoS profile {profile!r}; expected one of {QOS_PROFILES}")


def spec_table(specs: Sequence[ParamSpec]) -> dict[str, ParamSpec]:
    """``{name: spec}``."""
    return {s.name: s for s in specs}
