"""BiView-Touch for ROS 2: bimanual tactile representations by cross-hand latent completion.

Floors, bottom to top (each imports only the floors below it; ``test/test_layering.py`` checks it):
``core`` -> ``stream`` | ``model`` -> ``data`` -> ``serving`` -> ``train`` | ``ros`` -> ``commands`` -> ``cli``.
Everything outside ``ros`` and ``commands`` imports no ROS. The public entry points are importable from here
(``from biview_touch_ros import Predictor, HandLayout``); they are loaded on first use, so importing the package
imports neither torch nor rclpy.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

#: public name -> defining module
_PUBLIC = {
    "HandLayout": "biview_touch_ros.core.layout",
    "PHASE_CLASSES": "biview_touch_ros.core.vocab",
    "WRIST_CLASSES": "biview_touch_ros.core.vocab",
    "Predictor": "biview_touch_ros.serving.inference",
    "Prediction": "biview_touch_ros.serving.inference",
}
__all__ = ["__version__", *_PUBLIC]


def __getattr__(name: str) -> Any:
    if name in _PUBLIC:
        return getattr(importlib.import_module(_PUBLIC[name]), name)
    raise AttributeError(f"module 'biview_touch_ros' has no attribute {name!r}")
