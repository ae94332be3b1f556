"""``biview-touch sim-glove`` (being moved here from :mod:`biview_touch_ros.ros.glove_sim_node`)."""

from biview_touch_ros.ros.glove_sim_node import add_arguments, main  # noqa: F401
