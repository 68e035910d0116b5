<launch>
  <!-- ros2 launch dept3r dept3r.launch.xml image:=/camera/image_raw camera_info:=/camera/camera_info -->
  <arg name="image" default="/camera/image_raw" description="sensor_msgs/Image input"/>
  <arg name="camera_info" default="/camera/camera_info" description="sensor_msgs/CameraInfo input"/>
  <arg name="namespace" default="" description="namespace of the node"/>
  <arg name="image_transport" default="raw" description="raw or compressed (subscribes image/compressed)"/>
  <arg name="params" default="$(find-pkg-share dept3r)/launch/dept3r.yaml" description="parameters file"/>
  <arg name="rviz" default="false" description="also start RViz2 with launch/dept3r.rviz"/>
  <node pkg="dept3r" exec="dept3r_node" name="dept3r" namespace="$(var namespace)" output="screen">
    <param from="$(var params)"/>
    <param name="image_transport" value="$(var image_transport)"/>
    <remap from="image" to="$(var image)"/>
    <remap from="camera_info" to="$(var camera_info)"/>
  </node>
  <node pkg="rviz2" exec="rviz2" name="rviz2" args="-d $(find-pkg-share dept3r)/launch/dept3r.rviz" if="$(var rviz)"/>
</launch>
