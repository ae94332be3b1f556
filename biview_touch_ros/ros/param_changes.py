"""The inference node's runtime parameter changes: validated before they are set, then applied once.

:meth:`ParamChanges.validate` (rclpy's on-set callback) refuses a value that fails its field or
file check, a calibration file that does not load, and values that break a rule across keys
(:meth:`~biview_touch_ros.ros.node_settings.InferenceNodeParams.from_values` on the values as they
would be). :meth:`ParamChanges.apply` (post-set) updates the node's values (parsed into typed
settings once) and then, per what changed: the calibration, a model reload
(:data:`~biview_touch_ros.ros.model_slot.RELOAD_KEYS`), the stream pipeline, the fault limits, the
log throttle, the markers.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from rcl_interfaces.msg import SetParametersResult
from rclpy.parameter import Parameter

from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.ros import params as P
from biview_touch_ros.ros.markers import HandMarkers
from biview_touch_ros.ros.model_slot import RELOAD_KEYS
from biview_touch_ros.stream.glove_input import GloveCalibration, is_integer_input, load_calibration
from biview_touch_ros.stream.settings import STREAM_PARAMS

if TYPE_CHECKING:
    from biview_touch_ros.ros.inference_node import InferenceNode


def calibration_text(cal: GloveCalibration | None) -> str:
    """One line naming a calibration (``none`` without one)."""
    if cal is None:
        return "none"
    return (f"{cal.source} ({cal.name or 'unnamed'}, {cal.model}, {cal.wiring_width} wiring values -> "
            f"{cal.num_taxels} taxels, {len(cal.dead)} dead)")


class ParamChanges:
    """Parameter validation and application for ``node`` (see the module docstring)."""

    def __init__(self, node: InferenceNode) -> None:
        self._node = node
        self._checked_calibration: tuple[str, GloveCalibration | None] | None = None  # validated, not yet applied

    def load_calibration(self, path: str) -> GloveCalibration | None:
        """The calibration ``path`` names for the node's input type (and layout, once configured); None: none.

        Raises:
            ConfigError: required but missing, invalid (naming the file and key path), or not fitting.
        """
        input_type = self._node.p.settings.input_type
        cal = load_calibration(path, input_type=input_type, layout=self._node._layout)
        return cal if is_integer_input(input_type) else None

    def validate(self, params: list[Parameter]) -> SetParametersResult:
        """rclpy's on-set-parameters callback: refuse a bad change with the reason."""
        specs = self._node.param_specs
        for prm in params:
            spec = specs.get(prm.name)
            if spec is None:
                continue  # rclpy's own parameters (use_sim_time, ...)
            reason = P.check_value(spec, prm.value)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
            if prm.name == "calibration_path":
                try:
                    cal = self.load_calibration(str(prm.value))
                except ConfigError as exc:
                    return SetParametersResult(successful=False, reason=str(exc))
                self._checked_calibration = (str(prm.value), cal)
        changed = {prm.name: prm.value for prm in params if prm.name in specs}
        if set(changed) & set(STREAM_PARAMS):  # the rules across keys, on the values as they would be
            try:
                self._node.p.with_changes(changed)
            except ConfigError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def apply(self, params: list[Parameter]) -> None:
        """rclpy's post-set-parameters callback: take the new values and reconfigure what depends on them."""
        node = self._node
        changed = {prm.name for prm in params if prm.name in node.param_specs}
        for prm in params:
            if prm.name in changed:
                node.p[prm.name] = prm.value
        cfg = node.p.settings  # parsed once for this change
        if "calibration_path" in changed and node._layout is not None:
            self._apply_calibration(cfg.calibration_path)
        if changed & set(RELOAD_KEYS) and not node._model.suppress_reload:
            node._model.request_reload()
        stream = sorted(changed & set(STREAM_PARAMS))
        if stream and node._pipeline is not None:
            node.rebuild_pipeline()
            node.get_logger().info(f"pipeline rebuilt after parameter change: {stream}")
        if any(k.startswith("diagnostics.") or k == "stale.timeout_s" for k in changed):
            node._tm.set_limits(cfg)
        if "log_throttle_s" in changed:
            node._log.throttle.period_s = cfg.log_throttle_s
        if any(k.startswith("markers.") for k in changed) and node._layout is not None:
            node._markers = HandMarkers(node._layout, cfg.markers.style)

    def _apply_calibration(self, path: str) -> None:
        node = self._node
        checked, self._checked_calibration = self._checked_calibration, None
        try:
            node._calibration = checked[1] if checked is not None and checked[0] == path else \
                self.load_calibration(path)
            node.get_logger().info(f"calibration now {calibration_text(node._calibration)}")
        except ConfigError as exc:  # validated a moment ago; the file changed since: keep the old one
            node.get_logger().error(f"calibration {path} refused, keeping {calibration_text(node._calibration)}: "
                                    f"{exc}")
