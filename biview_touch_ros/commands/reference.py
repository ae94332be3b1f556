"""``biview-touch reference`` (being moved here from :mod:`biview_touch_ros.serving.reference`)."""

from biview_touch_ros.serving.reference import add_arguments, main  # noqa: F401
