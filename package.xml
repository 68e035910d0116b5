<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>dept3r</name>
  <version>0.1.0</version>
  <description>
    DePT3R: dense 3D reconstruction and 3D point tracking of dynamic scenes (VGGT + motion head)
    as a ROS 2 node, dept3r_node. Pure Rust (ros2-client / RustDDS): no rclcpp, no RMW library.
  </description>
  <maintainer email="maintainers@dept3r.invalid">dept3r maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- Built by cargo through cargo-ament-build (colcon-ros-cargo); no ROS build dependencies. -->
  <buildtool_depend>cargo</buildtool_depend>

  <!-- Message packages the node's topics use; needed by tools (ros2 topic echo, RViz), not by
       the node itself, which carries its own serializers. -->
  <exec_depend>dept3r_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>launch_ros</exec_depend>

  <export>
    <build_type>ament_cargo</build_type>
  </export>
</package>
