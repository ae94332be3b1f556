"""``biview-touch node`` (being moved here from :mod:`biview_touch_ros.ros.inference_node`)."""

from biview_touch_ros.ros.inference_node import add_arguments, main  # noqa: F401
