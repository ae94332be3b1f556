"""``biview-touch play`` (being moved here from :mod:`biview_touch_ros.ros.bag_player`)."""

from biview_touch_ros.ros.bag_player import add_arguments, main  # noqa: F401
