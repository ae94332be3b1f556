"""The demo the ROS way: simulated gloves + the inference node + the browser view.

    ros2 launch biview_touch_ros demo.launch.py view_port:=8765 model_path:=/path/to/checkpoint.pt

then open http://127.0.0.1:8765/. Arguments: ``model_path`` ("" = the shipped model), ``view_port``,
``view_host``. The simulator and the node read the installed ``config/node.yaml``; the simulator
plays ``corpus_small.yaml`` with wrist motion (as ``config/demo.yaml`` does for ``biview-touch demo``).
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
        DeclareLaunchArgument("model_path", default_value="", description="checkpoint; empty = the shipped model"),
        DeclareLaunchArgument("view_port", default_value="8765", description="TCP port of the browser view"),
        DeclareLaunchArgument("view_host", default_value="127.0.0.1", description="interface of the browser view"),
        Node(
            package=PACKAGE,
            executable="glove_sim_node",
            name="glove_sim_node",
            output="screen",
            parameters=[node_yaml, {"corpus_config": "corpus_small.yaml", "publish_wrist": True}],
        ),
        Node(
            package=PACKAGE,
            executable="inference_node",
            name="inference_node",
            output="screen",
            parameters=[node_yaml, {"model_path": LaunchConfiguration("model_path")}],
            remappings=[("left/taxels", "/left/taxels"), ("right/taxels", "/right/taxels")],
        ),
        Node(
            package=PACKAGE,
            executable="view_node",
            name="biview_view",
            output="screen",
            arguments=["--host", LaunchConfiguration("view_host"), "--port", LaunchConfiguration("view_port")],
        ),
    ])
