"""Data: labels, bag I/O, windows and label budgets, synthetic corpus (numpy / rosbags / mcap, no ROS)."""
