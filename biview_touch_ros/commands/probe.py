"""``biview-touch probe`` (being moved here from :mod:`biview_touch_ros.train.probe`)."""

from biview_touch_ros.train.probe import add_arguments, main  # noqa: F401
