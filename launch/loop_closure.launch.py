"""Launch loop_closure_node with a model's parameter file (and optionally rviz2).

    ros2 launch lpr_ros loop_closure.launch.py                                  # Scan Context, config/scan_context.yaml
    ros2 launch lpr_ros loop_closure.launch.py params_file:=fgf_net.yaml        # FGF-Net: the model comes from the file
    ros2 launch lpr_ros loop_closure.launch.py model:=fgf_net points:=/velodyne_points odom:=/lio_sam/mapping/odometry rviz:=true
    ros2 launch lpr_ros loop_closure.launch.py namespace:=robot1 use_sim_time:=true params_file:=/path/to/mine.yaml

Arguments:
  model          descriptor model; "" (default): the params file's, else scan_context. Given, it overrides the file's.
  params_file    a params file path, or the name of one in share/lpr_ros/config ("" : config/<model>.yaml)
  namespace      the node's namespace ("" : none)
  use_sim_time   true when a bag is played with --clock (or a simulator publishes /clock)
  points, odom, image, camera_info, loop_closures, loop_closure_edges   topic remaps
  large_data     true (default): load config/fastdds_large_data.xml into the node (FASTRTPS_DEFAULT_PROFILES_FILE,
                 unless already set); export it in the LiDAR driver's shell too, where it matters most
  rviz           true: also start rviz2 with config/lpr_ros.rviz (the cloud, the loop markers, the trajectory)
"""

import os

PROFILE_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"
DEFAULT_MODEL = "scan_context"
REMAPS = ("points", "odom", "image", "camera_info", "loop_closures", "loop_closure_edges")


def node_parameters(model: str, params_file: str, config_dir: str, use_sim_time: bool = False) -> list:
    """The node's `parameters` list: the params file first, then what the launch arguments set. The model comes
    from the params file unless `model` is given; without a params file, config/<model or scan_context>.yaml."""
    if params_file:
        named = os.path.join(config_dir, params_file)
        path = params_file if os.path.isfile(params_file) or not os.path.isfile(named) else named
    else:
        path = os.path.join(config_dir, f"{model or DEFAULT_MODEL}.yaml")
    overrides = {"use_sim_time": bool(use_sim_time)}
    if model:
        overrides["model"] = model
    return [path, overrides]


def _is_true(text: str) -> bool:
    return str(text).strip().lower() in ("true", "1", "yes", "on")


def _actions(context: object, *args: object, **kwargs: object) -> list:
    from ament_index_python.packages import get_package_share_directory
    from launch.actions import SetEnvironmentVariable
    from launch.substitutions import LaunchConfiguration
    from launch_ros.actions import Node

    share = get_package_share_directory("lpr_ros")
    config_dir = os.path.join(share, "config")

    def arg(name: str) -> str:
        return LaunchConfiguration(name).perform(context)

    namespace = arg("namespace")
    use_sim_time = _is_true(arg("use_sim_time"))
    remappings = [(name, arg(name)) for name in REMAPS]
    actions = []
    if _is_true(arg("large_data")) and not os.environ.get(PROFILE_ENV):
        actions.append(SetEnvironmentVariable(PROFILE_ENV, os.path.join(config_dir, "fastdds_large_data.xml")))
    actions.append(Node(
        package="lpr_ros",
        executable="loop_closure_node",
        name="loop_closure_node",
        namespace=namespace,
        output="screen",
        parameters=node_parameters(arg("model"), arg("params_file"), config_dir, use_sim_time),
        remappings=remappings,
    ))
    if _is_true(arg("rviz")):
        prefix = f"/{namespace.strip('/')}" if namespace.strip("/") else ""

        def absolute(topic: str) -> str:
            return topic if topic.startswith("/") else f"{prefix}/{topic}"

        actions.append(Node(
            package="rviz2",
            executable="rviz2",
            name="rviz2",
            arguments=["-d", os.path.join(config_dir, "lpr_ros.rviz")],
            parameters=[{"use_sim_time": use_sim_time}],
            remappings=[("/points", absolute(arg("points"))), ("/odom", absolute(arg("odom"))),
                        ("/loop_closure_node/markers", f"{prefix}/loop_closure_node/markers")],
        ))
    return actions


def generate_launch_description() -> object:
    from launch.actions import DeclareLaunchArgument, OpaqueFunction

    from launch import LaunchDescription

    arguments = [
        DeclareLaunchArgument("model", default_value="", description="descriptor model ('': the params file's)"),
        DeclareLaunchArgument("params_file", default_value="",
                              description="params file path or config/ name ('': config/<model>.yaml)"),
        DeclareLaunchArgument("namespace", default_value="", description="namespace of the node"),
        DeclareLaunchArgument("use_sim_time", default_value="false", description="use /clock (bags played with --clock)"),
        DeclareLaunchArgument("points", default_value="points", description="sensor_msgs/PointCloud2 topic"),
        DeclareLaunchArgument("odom", default_value="odom", description="nav_msgs/Odometry topic"),
        DeclareLaunchArgument("image", default_value="image", description="sensor_msgs/Image topic (camera models)"),
        DeclareLaunchArgument("camera_info", default_value="camera_info", description="sensor_msgs/CameraInfo topic"),
        DeclareLaunchArgument("loop_closures", default_value="loop_closures",
                              description="output: [query_stamp, match_stamp] (LIO-SAM: /lio_loop/loop_closure_detection)"),
        DeclareLaunchArgument("loop_closure_edges", default_value="loop_closure_edges", description="output: verified edges"),
        DeclareLaunchArgument("large_data", default_value="true",
                              description="load the Fast DDS large-data profile (config/fastdds_large_data.xml)"),
        DeclareLaunchArgument("rviz", default_value="false", description="also start rviz2 with config/lpr_ros.rviz"),
    ]
    return LaunchDescription([*arguments, OpaqueFunction(function=_actions)])
