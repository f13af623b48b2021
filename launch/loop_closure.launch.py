"""Launch loop_closure_node with a model's parameter file.

    ros2 launch lpr_ros loop_closure.launch.py model:=scan_context points:=/velodyne_points
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from launch import LaunchDescription


def _node(context, *args, **kwargs):
    model = LaunchConfiguration("model").perform(context)
    params = LaunchConfiguration("params_file").perform(context) or os.path.join(
        get_package_share_directory("lpr_ros"), "config", f"{model}.yaml"
    )
    return [
        Node(
            package="lpr_ros",
            executable="loop_closure_node",
            name="loop_closure_node",
            output="screen",
            parameters=[params, {"model": model}],
            remappings=[
                ("points", LaunchConfiguration("points")),
                ("odom", LaunchConfiguration("odom")),
                ("loop_closures", LaunchConfiguration("loop_closures")),
            ],
        )
    ]


def generate_launch_description():
    return LaunchDescription(
        [
            DeclareLaunchArgument("model", default_value="scan_context", description="descriptor model"),
            DeclareLaunchArgument("params_file", default_value="", description="params file (default: config/<model>.yaml)"),
            DeclareLaunchArgument("points", default_value="points", description="PointCloud2 topic"),
            DeclareLaunchArgument("odom", default_value="odom", description="nav_msgs/Odometry topic"),
            DeclareLaunchArgument("loop_closures", default_value="loop_closures", description="output topic"),
            OpaqueFunction(function=_node),
        ]
    )
