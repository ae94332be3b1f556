"""The inference node with ``config/node.yaml``; the glove topics and the model as launch arguments.

    ros2 launch biview_touch_ros inference.launch.py left_taxels:=/my_glove/left/taxels \
        right_taxels:=/my_glove/right/taxels model_path:=/path/to/checkpoint.pt

Arguments: ``left_taxels`` / ``right_taxels`` (remaps of the node's ``left/taxels`` / ``right/taxels``),
``model_path`` ("" = the shipped model), ``params_file`` (default: the installed ``config/node.yaml``).
"""

from launch import LaunchDescription  # noqa: I001 - the ROS 2 launch package, not this folder
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

PACKAGE = "biview_touch_ros"


def generate_launch_description() -> LaunchDescription:
    node_yaml = PathJoinSubstitution([FindPackageShare(PACKAGE), "config", "node.yaml"])
    return LaunchDescription([
        DeclareLaunchArgument("left_taxels", default_value="/left/taxels", description="left glove topic"),
        DeclareLaunchArgument("right_taxels", default_value="/right/taxels", description="right glove topic"),
        DeclareLaunchArgument("model_path", default_value="", description="checkpoint; empty = the shipped model"),
        DeclareLaunchArgument("params_file", default_value=node_yaml, description="the node's parameters"),
        Node(
            package=PACKAGE,
            executable="inference_node",
            name="inference_node",
            output="screen",
            parameters=[LaunchConfiguration("params_file"), {"model_path": LaunchConfiguration("model_path")}],
            remappings=[("left/taxels", LaunchConfiguration("left_taxels")),
                        ("right/taxels", LaunchConfiguration("right_taxels"))],
        ),
    ])
