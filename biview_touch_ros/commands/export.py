"""``biview-touch export`` (being moved here from :mod:`biview_touch_ros.serving.export`)."""

from biview_touch_ros.serving.export import add_arguments, main  # noqa: F401
