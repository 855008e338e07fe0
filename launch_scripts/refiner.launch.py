"""Launch the refiner with its inputs remapped (for installs that have ros2 launch / launch_ros).

    ros2 launch dsmnet_ros refiner.launch.py points:=/velodyne_points odom:=/kiss/odometry \
        backend:=gicp params_file:=/path/to/refiner.yaml use_sim_time:=true

launch and launch_ros are not on PyPI, so this file is not exercised by the test suite; the
node it starts is (test/test_node_*.py start the same installed executable).
"""
from __future__ import annotations

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    default_params = os.path.join(get_package_share_directory("dsmnet_ros"), "config", "refiner.yaml")
    arguments = [
        DeclareLaunchArgument("points", default_value="/points", description="input PointCloud2 topic"),
        DeclareLaunchArgument("odom", default_value="/odom", description="input nav_msgs/Odometry topic"),
        DeclareLaunchArgument("params_file", default_value=default_params, description="ros__parameters YAML"),
        DeclareLaunchArgument("backend", default_value="gicp", description="dsmnet, gicp, passthrough, mls, balm"),
        DeclareLaunchArgument("reliability", default_value="best_effort",
                              description="input QoS reliability: best_effort or reliable"),
        DeclareLaunchArgument("use_sim_time", default_value="false", description="follow /clock (bag replay)"),
    ]
    refiner = Node(
        package="dsmnet_ros", executable="refiner", name="refiner", output="screen",
        parameters=[LaunchConfiguration("params_file"), {
            "backend.name": LaunchConfiguration("backend"),
            "input.reliability": LaunchConfiguration("reliability"),
            "use_sim_time": LaunchConfiguration("use_sim_time"),
        }],
        remappings=[("points", LaunchConfiguration("points")), ("odom", LaunchConfiguration("odom"))],
    )
    return LaunchDescription([*arguments, refiner])
