"""Ground floor: the settings schema (one ``ConfigError``), finding shipped files, YAML loading, the hand layout
and its builder, frame-fault vocabulary, and the names every floor shares (class names, dtype names).

May import: nothing of the package outside ``core``; no torch, no ROS.
"""
