"""ROS 2 adapters (rclpy): the inference node, the simulated glove driver, the bag player, the graph probe and the
demo; they only adapt messages to the floors below.

May import: ``core``, ``stream``, ``model``, ``data``, ``serving``. Not ``train`` (independent of it).
"""
