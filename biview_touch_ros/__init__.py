"""BiView-Touch for ROS 2: bimanual tactile representations by cross-hand latent completion.

The ML core (``model``, ``data``, ``train``, ``inference``, ``sync``, ``window``, ``layout``)
imports no ROS; ``biview_touch_ros.ros`` adapts ROS messages to it.
"""

__version__ = "0.1.0"
