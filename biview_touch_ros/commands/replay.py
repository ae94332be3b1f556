"""``biview-touch replay`` (being moved here from :mod:`biview_touch_ros.train.replay`)."""

from biview_touch_ros.train.replay import add_arguments, main  # noqa: F401
