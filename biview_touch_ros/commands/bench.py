"""``biview-touch bench`` (being moved here from :mod:`biview_touch_ros.serving.bench`)."""

from biview_touch_ros.serving.bench import add_arguments, main  # noqa: F401
