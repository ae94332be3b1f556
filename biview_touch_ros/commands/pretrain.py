"""``biview-touch pretrain`` (being moved here from :mod:`biview_touch_ros.train.pretrain`)."""

from biview_touch_ros.train.pretrain import add_arguments, main  # noqa: F401
