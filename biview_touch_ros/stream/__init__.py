"""Stream path: raw glove input decoding (counts -> model units), the timestamp synchronizer, rolling windows and
the one frames -> pairs -> windows pipeline (with its settings) that the node, ``replay`` and the window cache use.

May import: ``core``. No torch, no ROS.
"""
