"""The shipped Foxglove layout (``config/foxglove/biview_touch.json``) names only what the inference node publishes.

What the node publishes is read from a real :class:`InferenceNode` (in this process, configured with
the shipped model and activated, no traffic needed): its publishers (topic -> message type), its
``~/prediction`` names in order (a plot path ``.position[i]`` must carry the label it shows), its
``/diagnostics`` status names and hardware id (``build_diagnostics(node.health())``), its
``markers.frame_id``. Nothing here is a copied list.
"""

from __future__ import annotations

import functools
import json
import re
from typing import Any

import pytest

from biview_touch_ros.core.resources import config_path

pytestmark = pytest.mark.ros
LAYOUT = "foxglove/biview_touch.json"
PLOT_PATH = re.compile(r"^(?P<topic>/[A-Za-z0-9_/]+)\.(?P<field>[a-z_]+)\[(?P<index>\d+)\]$")


def block_domain(k: int) -> int:
    """The ``k``-th id from the end of this pytest worker's ROS_DOMAIN_ID block (conftest: disjoint per worker)."""
    from conftest import _DOMAIN_BLOCK, _DOMAIN_FIRST, _worker

    return _DOMAIN_FIRST + _worker * _DOMAIN_BLOCK + (_DOMAIN_BLOCK - 1 - k) % _DOMAIN_BLOCK


@functools.lru_cache(maxsize=1)
def published_by_the_node() -> dict[str, Any]:
    """The real node's interface (on a domain id of this worker's block): ``publishers`` / ``subscriptions``
    ({topic: ROS type}), ``names`` (the ``~/prediction`` names), ``statuses`` ({name: hardware id}),
    ``frame_id``, ``node`` (its name)."""
    import rclpy
    from rclpy.context import Context
    from rclpy.lifecycle import TransitionCallbackReturn
    from rclpy.signals import SignalHandlerOptions

    from biview_touch_ros.ros.diagnostics import build_diagnostics
    from biview_touch_ros.ros.inference_node import InferenceNode

    def ros_type(cls: type) -> str:
        return f"{cls.__module__.split('.')[0]}/msg/{cls.__name__}"

    ctx = Context()
    rclpy.init(context=ctx, domain_id=block_domain(1), signal_handler_options=SignalHandlerOptions.NO)
    node = InferenceNode(context=ctx)
    try:
        assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS
        names = list(node._model.current()[1])  # noqa: SLF001 - the names the worker publishes with
        diag = build_diagnostics(node.health())
        return {"publishers": {p.topic_name: ros_type(p.msg_type) for p in node.publishers},
                "subscriptions": {s.topic_name: ros_type(s.msg_type) for s in node.subscriptions},
                "names": names, "statuses": {s.name: s.hardware_id for s in diag.status},
                "frame_id": node.get_parameter("markers.frame_id").value, "node": node.get_name()}
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def _layout() -> dict[str, Any]:
    return json.loads(config_path(LAYOUT).read_text())


def _panels(layout_tree: Any) -> set[str]:
    if isinstance(layout_tree, str):
        return {layout_tree}
    return _panels(layout_tree["first"]) | _panels(layout_tree["second"])


def test_every_plot_series_is_a_published_prediction_value_with_its_label() -> None:
    pub = published_by_the_node()
    from sensor_msgs.msg import JointState

    fields = JointState.get_fields_and_field_types()
    plots = {k: v for k, v in _layout()["configById"].items() if k.startswith("Plot!")}
    assert plots
    seen = set()
    for panel, cfg in plots.items():
        for series in cfg["paths"]:
            m = PLOT_PATH.match(series["value"])
            assert m, (panel, series["value"])
            topic, field, i = m["topic"], m["field"], int(m["index"])
            assert pub["publishers"].get(topic) == "sensor_msgs/msg/JointState", (panel, topic, pub["publishers"])
            assert fields.get(field) == "sequence<double>", (panel, field)
            assert i < len(pub["names"]) and pub["names"][i] == series["label"], (panel, series, pub["names"][i:i + 1])
            seen.add(series["label"])
    hands = {"left", "right"}
    assert {f"{h}/contact" for h in hands} <= seen and {f"{h}/phase/onset" for h in hands} <= seen


def test_markers_and_diagnostics_panels_name_what_the_node_publishes() -> None:
    pub = published_by_the_node()
    doc = _layout()
    cfg = doc["configById"]
    assert _panels(doc["layout"]) == set(cfg)  # every configured panel is placed, every placed one configured
    three_d = [v for k, v in cfg.items() if k.startswith("3D!")]
    assert three_d
    for panel in three_d:
        assert panel["topics"]
        for topic in panel["topics"]:
            assert pub["publishers"].get(topic) == "visualization_msgs/msg/MarkerArray", (topic, pub["publishers"])
        assert panel["followTfFrame"] == pub["frame_id"]
    diag = [v for k, v in cfg.items() if k.startswith("Diagnostic")]
    assert len(diag) >= 2
    for panel in diag:
        assert pub["publishers"].get(panel["topicToRender"]) == "diagnostic_msgs/msg/DiagnosticArray"
        if "selectedName" in panel:
            assert pub["statuses"].get(panel["selectedName"]) == panel["selectedHardwareId"], pub["statuses"]

