"""Start register_node with the package's parameter file; remap the input with `points:=/your/topic`.

    ros2 launch hd2reg_ros register.launch.py points:=/velodyne_points params_file:=/path/to/params.yaml
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    default_params = os.path.join(get_package_share_directory("hd2reg_ros"), "config", "register_node.yaml")
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=default_params, description="node parameter YAML"),
        DeclareLaunchArgument("points", default_value="points", description="input PointCloud2 topic"),
        DeclareLaunchArgument("odom", default_value="odom", description="output nav_msgs/Odometry topic"),
        Node(
            package="hd2reg_ros",
            executable="register_node",
            name="register_node",
            output="screen",
            parameters=[LaunchConfiguration("params_file")],
            remappings=[("points", LaunchConfiguration("points")), ("odom", LaunchConfiguration("odom"))],
        ),
    ])
