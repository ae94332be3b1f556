"""ROS parameters of the package's nodes: specs, descriptors, defaults from ``config/node.yaml``, validation.

Every parameter is declared with a ``ParameterDescriptor`` (description, constraints, inclusive
ranges, read-only flag) and its default comes from ``config/node.yaml`` (section
``<node_name>: ros__parameters:``, nested keys flattened with dots: ``sync.slop_ms``). Values given
with ``--params-file`` or ``-p`` override the defaults as usual in ROS.

Validation: :func:`check_value` applies a spec's rule (type, choices, bounds, custom check) and
returns a reason string or ``None``. The node uses it twice: once on the values it starts with
(an invalid value -> :class:`ParamError`, the process exits non-zero with the reason) and in its
on-set-parameters callback, so a bad runtime change is refused with the reason while the node
keeps its old value. ``read_only`` parameters (those needing a restart: topics, QoS, input type,
layout, window, thread count) are enforced by rclpy through the descriptor.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

from biview_touch_ros.resources import config_path, load_settings

NODE_CONFIG = "node.yaml"
INFERENCE_NODE = "inference_node"
GLOVE_SIM_NODE = "glove_sim_node"
_INT_MAX = 2**62
_DEVICE_RE = re.compile(r"^(cpu|cuda(:\d+)?|mps)$")


class ParamError(ValueError):
    """A parameter value (default, file, ``-p`` override) that the node refuses."""


@dataclass(frozen=True)
class ParamSpec:
    """One parameter.

    Attributes:
        name: dotted name, e.g. ``sync.slop_ms``.
        kind: python type of the value: ``str``, ``int``, ``float`` or ``bool``.
        description: what it does, with its unit.
        choices: allowed values (strings), or None.
        minimum, maximum: inclusive bounds (numbers), or None.
        positive: the value must be > 0 (exclusive bound, numbers).
        read_only: fixed after start-up (needs a restart / reconfigure).
        check: extra rule ``value -> reason | None``.
    """

    name: str
    kind: type
    description: str
    choices: tuple[str, ...] | None = None
    minimum: float | None = None
    maximum: float | None = None
    positive: bool = False
    read_only: bool = False
    check: Callable[[Any], str | None] | None = None

    def constraints(self) -> str:
        """Human-readable constraint text for the descriptor."""
        parts = []
        if self.choices:
            parts.append("one of " + ", ".join(self.choices))
        if self.positive:
            parts.append("> 0")
        if self.minimum is not None:
            parts.append(f">= {self.minimum:g}")
        if self.maximum is not None:
            parts.append(f"<= {self.maximum:g}")
        if self.read_only:
            parts.append("read-only after start-up")
        return "; ".join(parts)

    def descriptor(self) -> ParameterDescriptor:
        """The rclpy descriptor (inclusive ranges are also enforced by rclpy itself)."""
        d = ParameterDescriptor(
            name=self.name,
            description=self.description,
            additional_constraints=self.constraints(),
            read_only=self.read_only,
        )
        if self.kind is int and (self.minimum is not None or self.maximum is not None):
            lo = int(self.minimum) if self.minimum is not None else -_INT_MAX
            hi = int(self.maximum) if self.maximum is not None else _INT_MAX
            d.integer_range = [IntegerRange(from_value=lo, to_value=hi, step=0)]
        elif self.kind is float and (self.minimum is not None or self.maximum is not None):
            lo = float(self.minimum) if self.minimum is not None else -math.inf
            hi = float(self.maximum) if self.maximum is not None else math.inf
            d.floating_point_range = [FloatingPointRange(from_value=lo, to_value=hi, step=0.0)]
        return d


# ----------------------------------------------------------------------------- custom checks


def _existing_file_or_empty(value: str) -> str | None:
    if value == "":
        return None
    p = Path(value).expanduser()
    if not p.exists():
        return f"file not found: {p}"
    if not p.is_file():
        return f"not a file: {p}"
    return None


def _device(value: str) -> str | None:
    return None if _DEVICE_RE.match(value) else f"device {value!r} is not cpu, cuda, cuda:N or mps"


def _non_empty(value: str) -> str | None:
    return None if value.strip() else "must not be empty"


def _config_file(value: str) -> str | None:
    try:
        config_path(value, value if os.sep in value else None)
    except FileNotFoundError as exc:
        return str(exc)
    return None


# ----------------------------------------------------------------------------- the nodes' specs

QOS_PROFILES = ("sensor_data", "reliable")
INPUT_TYPES = ("image", "float32_multiarray")
STALE_POLICIES = ("stop", "flag")
DTYPES = ("float32", "bfloat16")

_QOS = (
    ParamSpec("qos.profile", str, "input QoS: sensor_data (best effort, keep last) or reliable (keep last)",
              choices=QOS_PROFILES, read_only=True),
    ParamSpec("qos.depth", int, "history depth of the glove subscriptions / publishers (messages)",
              minimum=1, maximum=10000, read_only=True),
)

INFERENCE_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("model_path", str, "checkpoint file; empty = the shipped models/biview_small.pt. Changing it at "
              "runtime loads the new model off the hot path and swaps it atomically", check=_existing_file_or_empty),
    ParamSpec("layout_path", str, "hand layout file; empty = the shipped config/hand_layout.yaml",
              read_only=True, check=_existing_file_or_empty),
    ParamSpec("device", str, "torch device (changing it reloads the model)", check=_device),
    ParamSpec("dtype", str, "inference precision (changing it reloads the model)", choices=DTYPES),
    ParamSpec("torch_threads", int, "torch intra-op threads, set once at start-up; 0 = torch default",
              minimum=0, maximum=1024, read_only=True),
    ParamSpec("window", int, "T, frames per window; must equal the checkpoint's window", minimum=1,
              maximum=100000, read_only=True),
    ParamSpec("stride", int, "S, paired frames between two inferences", minimum=1, maximum=100000),
    ParamSpec("frame_rate_hz", float, "nominal glove frame rate (Hz): the expected input rate in diagnostics",
              positive=True),
    ParamSpec("input_type", str, "glove message type: image (sensor_msgs/Image 32FC1 1xC, stamped) or "
              "float32_multiarray (std_msgs/Float32MultiArray, stamped on arrival)", choices=INPUT_TYPES,
              read_only=True),
    *_QOS,
    ParamSpec("sync.slop_ms", float, "largest |left - right| stamp difference that pairs (ms, inclusive); "
              "changing it resets the synchronizer", minimum=0.0),
    ParamSpec("sync.queue_size", int, "bound of each side's synchronizer queue (frames)", minimum=1,
              maximum=100000, read_only=True),
    ParamSpec("sync.regression_tolerance_ms", float, "a stamp older than its side's newest by more than this "
              "is a regression (bag loop / clock reset) and resets queues and windows (ms)", minimum=0.0,
              read_only=True),
    ParamSpec("stale.timeout_s", float, "a glove with no frame for this long (steady clock, s) is stale",
              positive=True),
    ParamSpec("stale.policy", str, "stale glove: stop = publish nothing until it returns; flag = keep "
              "predicting with its last frame held and status/<hand>_stale = 1", choices=STALE_POLICIES),
    ParamSpec("stale.check_period_s", float, "how often staleness is checked (s)", positive=True,
              read_only=True),
    ParamSpec("inference.warmup_iterations", int, "forward passes on zeros before the first real one",
              minimum=0, maximum=1000),
    ParamSpec("diagnostics.period_s", float, "/diagnostics publish period (s)", positive=True, read_only=True),
    ParamSpec("diagnostics.latency_samples", int, "latency / inference-time samples kept for p50 / p99",
              minimum=10, maximum=1000000, read_only=True),
    ParamSpec("diagnostics.min_rate_fraction", float, "input rate below this fraction of frame_rate_hz is a "
              "WARN", minimum=0.0, maximum=1.0),
    ParamSpec("markers.enabled", bool, "publish ~/markers"),
    ParamSpec("markers.max_rate_hz", float, "upper bound of the ~/markers publish rate (Hz)", positive=True),
    ParamSpec("markers.frame_id", str, "frame of the markers", check=_non_empty),
    ParamSpec("markers.hand_spacing_m", float, "distance between the two drawn hands (m)", positive=True),
    ParamSpec("markers.intensity_full_scale", float, "reading shown at full colour (sensor units)",
              positive=True),
    ParamSpec("markers.point_size_m", float, "taxel point size (m)", positive=True),
    ParamSpec("markers.region_size_m", float, "region sphere diameter (m)", positive=True),
    ParamSpec("markers.text_height_m", float, "phase text height (m)", positive=True),
    ParamSpec("autostart", bool, "walk the lifecycle to active at start-up (no lifecycle manager needed); "
              "a failed configure then exits non-zero", read_only=True),
    ParamSpec("log_throttle_s", float, "minimum period between repeated warnings of one kind (s)",
              positive=True),
)

GLOVE_SIM_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("corpus_config", str, "corpus config (file name under config/ or a path) whose session "
              "simulation drives the gloves", read_only=True, check=_config_file),
    ParamSpec("rate_hz", float, "glove frame rate (Hz); 0 = the corpus config's rate", minimum=0.0,
              read_only=True),
    ParamSpec("seed", int, "corpus seed; -1 = the corpus config's seed", minimum=-1, read_only=True),
    ParamSpec("tasks", str, "comma-separated task names to simulate; empty = all tasks of the corpus",
              read_only=True),
    ParamSpec("start_session", int, "index of the first simulated session in the corpus plan (then the next "
              "ones, cycling)", minimum=0, read_only=True),
    ParamSpec("input_type", str, "published glove message type", choices=INPUT_TYPES, read_only=True),
    *_QOS,
    ParamSpec("publish_force", bool, "also publish calibrated force (newtons per taxel) on <hand>/force",
              read_only=True),
    ParamSpec("publish_wrist", bool, "also publish the wrist tracker's poses on <hand>/wrist_pose",
              read_only=True),
    ParamSpec("ground_truth_window", int, "T of the ground-truth phase/contact labels on ~/ground_truth (frames)",
              minimum=1, maximum=100000, read_only=True),
    ParamSpec("tick_hz", float, "publishing timer rate (Hz); each tick sends the messages that became due",
              positive=True, read_only=True),
    ParamSpec("max_catchup_messages", int, "messages sent at most per tick; when further behind, the oldest "
              "due messages are skipped (counted)", minimum=1, maximum=1000000, read_only=True),
)


# ----------------------------------------------------------------------------- defaults & checks


def flatten(doc: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested mapping -> ``{"a.b": value}``."""
    out: dict[str, Any] = {}
    for key, value in doc.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, name + "."))
        else:
            out[name] = value
    return out


def load_defaults(node_key: str, specs: Sequence[ParamSpec], path: str | os.PathLike | None = None) -> dict[str, Any]:
    """Defaults of ``node_key`` from ``config/node.yaml`` (or ``path``), checked against ``specs``.

    Raises:
        ParamError: missing section, unknown key, missing key or an invalid default (naming the file).
    """
    p = config_path(NODE_CONFIG, path)
    doc = load_settings(p, ParamError)
    section = doc.get(node_key, {}).get("ros__parameters") if isinstance(doc.get(node_key), Mapping) else None
    if not isinstance(section, Mapping):
        raise ParamError(f"{p}: no '{node_key}: ros__parameters:' section (found top-level keys {sorted(doc)})")
    values = flatten(section)
    known = {s.name for s in specs}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ParamError(f"{p}: unknown parameter(s) {unknown} for {node_key} (known: {sorted(known)})")
    missing = sorted(known - set(values))
    if missing:
        raise ParamError(f"{p}: {node_key} lacks default(s) for {missing}")
    for spec in specs:
        values[spec.name] = coerce_default(spec, values[spec.name], str(p))
    return values


def coerce_default(spec: ParamSpec, value: Any, where: str) -> Any:
    """Check a YAML default (ints are accepted for float parameters) and return it typed."""
    if spec.kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if value is None and spec.kind is str:
        value = ""
    reason = check_value(spec, value)
    if reason:
        raise ParamError(f"{where}: default of '{spec.name}' = {value!r} is invalid: {reason}")
    return value


def check_value(spec: ParamSpec, value: Any) -> str | None:
    """Reason why ``value`` is not acceptable for ``spec``, or ``None`` when it is."""
    kind_ok = isinstance(value, spec.kind) and not (spec.kind is not bool and isinstance(value, bool))
    if not kind_ok:
        return f"expected a {spec.kind.__name__}, got {type(value).__name__} {value!r}"
    if spec.choices is not None and value not in spec.choices:
        return f"{value!r} is not one of {', '.join(spec.choices)}"
    if spec.kind in (int, float):
        if spec.kind is float and not math.isfinite(value):
            return f"{value!r} is not a finite number"
        if spec.positive and not value > 0:
            return f"{value!r} must be > 0"
        if spec.minimum is not None and value < spec.minimum:
            return f"{value!r} is below the minimum {spec.minimum:g}"
        if spec.maximum is not None and value > spec.maximum:
            return f"{value!r} is above the maximum {spec.maximum:g}"
    if spec.check is not None:
        return spec.check(value)
    return None


def declare_params(node: Node, specs: Sequence[ParamSpec], defaults: Mapping[str, Any]) -> dict[str, Any]:
    """Declare every spec on ``node`` (defaults overridden by the node's parameter overrides) and validate.

    Returns:
        ``{name: value}`` of the values in effect.

    Raises:
        ParamError: an override of the wrong type, out of range, or failing its rule, naming it.
    """
    values: dict[str, Any] = {}
    for spec in specs:
        try:
            param = node.declare_parameter(spec.name, defaults[spec.name], spec.descriptor())
        except (InvalidParameterTypeException, InvalidParameterValueException) as exc:
            raise ParamError(f"parameter '{spec.name}': {exc} ({spec.description}; {spec.constraints()})") from None
        value = param.value
        reason = check_value(spec, value)
        if reason:
            raise ParamError(f"parameter '{spec.name}' = {value!r} is invalid: {reason} ({spec.description})")
        values[spec.name] = value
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
