<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>biview_touch_ros</name>
  <version>0.1.0</version>
  <description>
    BiView-Touch for ROS 2: self-supervised bimanual tactile representations learned by
    cross-hand latent completion; online inference node, synthetic glove corpus, training and
    evaluation tools.
  </description>
  <maintainer email="maintainers@biview-touch.invalid">BiView-Touch maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- also needs the pip package openvino (inference runtime, biview_touch_ros/serving/runtimes.py), pinned in
       requirements.txt: no rosdep key for it was verified, so none is declared here -->
  <depend>rclpy</depend>
  <depend>std_msgs</depend>
  <depend>std_srvs</depend>
  <depend>sensor_msgs</depend>
  <depend>geometry_msgs</depend>
  <depend>diagnostic_msgs</depend>
  <depend>visualization_msgs</depend>
  <depend>lifecycle_msgs</depend>
  <depend>rosgraph_msgs</depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
