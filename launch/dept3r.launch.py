"""ros2 launch dept3r dept3r.launch.py image:=/camera/image_raw camera_info:=/camera/camera_info [rviz:=true]"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    share = get_package_share_directory("dept3r")
    return LaunchDescription([
        DeclareLaunchArgument("image", default_value="/camera/image_raw"),
        DeclareLaunchArgument("camera_info", default_value="/camera/camera_info"),
        DeclareLaunchArgument("namespace", default_value=""),
        DeclareLaunchArgument("image_transport", default_value="raw",
                              description="raw or compressed (subscribes image/compressed)"),
        DeclareLaunchArgument("params", default_value=os.path.join(share, "launch", "dept3r.yaml")),
        DeclareLaunchArgument("rviz", default_value="false",
                              description="also start RViz2 with launch/dept3r.rviz"),
        Node(
            package="dept3r",
            executable="dept3r_node",
            name="dept3r",
            namespace=LaunchConfiguration("namespace"),
            parameters=[LaunchConfiguration("params"),
                        {"image_transport": LaunchConfiguration("image_transport")}],
            remappings=[
                ("image", LaunchConfiguration("image")),
                ("camera_info", LaunchConfiguration("camera_info")),
            ],
            output="screen",
        ),
        Node(
            package="rviz2",
            executable="rviz2",
            name="rviz2",
            arguments=["-d", os.path.join(share, "launch", "dept3r.rviz")],
            condition=IfCondition(LaunchConfiguration("rviz")),
        ),
    ])
