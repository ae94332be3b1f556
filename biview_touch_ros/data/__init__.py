"""Data: rosbag2 I/O (CDR, MCAP / sqlite3), labels and their alignment, window caches and label budgets, the
synthetic bimanual corpus.

May import: ``core``, ``stream``, ``model`` (config only). No ROS client library (bags go through rosbags / mcap).
"""
