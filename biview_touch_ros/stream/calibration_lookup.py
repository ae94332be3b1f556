"""Which calibration the offline tools (``replay``, ``windows``) use: the option, else the node parameters'.

Sits above :mod:`biview_touch_ros.stream.glove_input` (the calibration itself) and
:mod:`biview_touch_ros.stream.settings` (the node parameter file), so neither imports the other.
No ROS import here.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

from biview_touch_ros.stream.glove_input import GloveCalibration, load_calibration
from biview_touch_ros.stream.settings import INFERENCE_NODE, NodeSettings

if TYPE_CHECKING:
    from biview_touch_ros.core.layout import HandLayout

__all__ = ["node_calibration_path", "offline_calibration"]


def node_calibration_path(node_config: str | os.PathLike | None = None) -> tuple[str, str] | None:
    """The ``inference_node`` ``calibration_path`` of a node parameter file, and that file.

    Args:
        node_config: the node parameter file (None: the shipped ``config/node.yaml``).

    Returns:
        ``(calibration_path, node file)`` (the path may be ``""``: none), or None when the file has no
        ``inference_node`` section.
    """
    node = NodeSettings.load(node_config)
    if getattr(node, INFERENCE_NODE) is None:
        return None
    return str(node.parameters(INFERENCE_NODE).get("calibration_path", "")), str(node.source)


def offline_calibration(path: str | os.PathLike | None, node_config: str | os.PathLike | None = None,
                        layout: HandLayout | None = None) -> GloveCalibration | None:
    """The calibration of ``replay`` / ``windows``: ``--calibration FILE``, else the node's ``calibration_path``.

    Args:
        path: the ``--calibration`` option (None / ``""``: not given).
        node_config: the node parameter file the tool reads (None: the shipped ``config/node.yaml``);
            its ``inference_node`` ``calibration_path`` is used when ``path`` is not given, so one file
            serves node, replay and window cache.
        layout: checked against (:meth:`GloveCalibration.check_layout`).

    Returns:
        the calibration, or None when neither names one (raw topics in a bag are then refused).

    Raises:
        ConfigError: an invalid or missing file (naming it, the key path and the option it came from).
    """
    if path not in (None, ""):
        return load_calibration(path, layout=layout, option="--calibration")
    from_node = node_calibration_path(node_config)
    if from_node is None:
        return None
    cal_path, source = from_node
    return load_calibration(cal_path, layout=layout, option=f"calibration_path of {source}")
