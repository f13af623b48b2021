"""ROS messages <-> lpr_core types (numpy); imports without rclpy. File readers live in lpr_core.io.

Decoders are duck-typed: the same code reads rclpy messages and rosbags messages. Encoders take a
MessageKit (msg_adapters.kit.rosbags_kit(), lpr_ros.messages.rclpy_kit()) naming the binding to build.
"""

from msg_adapters.image import CameraIntrinsics, camera_info_to_intrinsics, image_to_rgb, intrinsics_to_camera_info, rgb_to_image
from msg_adapters.odometry import odometry_to_pose, pose_to_odometry
from msg_adapters.pointcloud2 import pointcloud2_to_scan, records_to_pointcloud2, scan_to_pointcloud2

__all__ = [
    "CameraIntrinsics",
    "camera_info_to_intrinsics",
    "image_to_rgb",
    "intrinsics_to_camera_info",
    "odometry_to_pose",
    "pointcloud2_to_scan",
    "pose_to_odometry",
    "records_to_pointcloud2",
    "rgb_to_image",
    "scan_to_pointcloud2",
]
