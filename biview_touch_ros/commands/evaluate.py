"""``biview-touch evaluate`` (being moved here from :mod:`biview_touch_ros.train.evaluate`)."""

from biview_touch_ros.train.evaluate import add_arguments, main  # noqa: F401
