"""nav_msgs/Odometry <-> (stamp_ns, 4x4 pose of the child frame in the header frame)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from lpr_core.errors import MessageFormatError
from lpr_core.geometry import make_pose
from lpr_core.scan import stamp_to_ns
from msg_adapters.kit import MessageKit

ROTATION_TOLERANCE = 1e-3  # how far R^T R may stray from identity (poses from text files are rounded: KITTI has 6 digits)


def odometry_to_pose(msg: Any) -> tuple[int, np.ndarray]:
    """Odometry (rclpy or rosbags) -> (stamp_ns, 4x4 pose); the quaternion is normalised, a zero or non-finite one raises."""
    position, q = msg.pose.pose.position, msg.pose.pose.orientation
    t = np.array([position.x, position.y, position.z], dtype=np.float64)
    quat = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
    if not (np.isfinite(t).all() and np.isfinite(quat).all()) or np.linalg.norm(quat) < 1e-9:
        raise MessageFormatError(f"Odometry pose is not a rigid transform: position {t.tolist()}, "
                                 f"orientation (x, y, z, w) {quat.tolist()}")
    return stamp_to_ns(msg.header.stamp.sec, msg.header.stamp.nanosec), make_pose(Rotation.from_quat(quat).as_matrix(), t)


def pose_to_odometry(pose: np.ndarray, kit: MessageKit, stamp_ns: int, frame_id: str = "odom",
                     child_frame_id: str = "base_link", twist_linear: Sequence[float] = (0.0, 0.0, 0.0),
                     twist_angular: Sequence[float] = (0.0, 0.0, 0.0)) -> Any:
    """4x4 pose of child_frame_id in frame_id -> Odometry (covariances zero, i.e. unknown)."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        raise MessageFormatError(f"expected a finite 4x4 pose, got shape {pose.shape}")
    R = pose[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > ROTATION_TOLERANCE or np.linalg.det(R) <= 0:
        raise MessageFormatError("the pose's upper-left 3x3 block is not a rotation matrix")
    qx, qy, qz, qw = (float(v) for v in Rotation.from_matrix(R).as_quat())
    x, y, z = pose[:3, 3]

    def vector(type_name: str, values: Sequence[float]) -> Any:
        vx, vy, vz = (float(v) for v in values)
        return kit.new(type_name, x=vx, y=vy, z=vz)

    geometry_pose = kit.new("geometry_msgs/msg/Pose", position=vector("geometry_msgs/msg/Point", (x, y, z)),
                            orientation=kit.new("geometry_msgs/msg/Quaternion", x=qx, y=qy, z=qz, w=qw))
    twist = kit.new("geometry_msgs/msg/Twist", linear=vector("geometry_msgs/msg/Vector3", twist_linear),
                    angular=vector("geometry_msgs/msg/Vector3", twist_angular))
    return kit.new(
        "nav_msgs/msg/Odometry", header=kit.header(stamp_ns, frame_id), child_frame_id=child_frame_id,
        pose=kit.new("geometry_msgs/msg/PoseWithCovariance", pose=geometry_pose, covariance=np.zeros(36)),
        twist=kit.new("geometry_msgs/msg/TwistWithCovariance", twist=twist, covariance=np.zeros(36)),
    )
