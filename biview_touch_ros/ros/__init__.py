"""ROS 2 adapters (rclpy): inference node, simulated glove driver, bag player. Only this subpackage imports rclpy."""
