"""``biview-touch layout`` (being moved here from :mod:`biview_touch_ros.core.layout_builder`)."""

from biview_touch_ros.core.layout_builder import add_arguments, main  # noqa: F401
