"""``biview-touch demo`` (being moved here from :mod:`biview_touch_ros.ros.demo`)."""

from biview_touch_ros.ros.demo import add_arguments, main  # noqa: F401
