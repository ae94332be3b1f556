"""``biview-touch corpus`` (being moved here from :mod:`biview_touch_ros.data.corpus.generate`)."""

from biview_touch_ros.data.corpus.generate import add_arguments, main  # noqa: F401
