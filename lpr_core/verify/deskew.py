"""Motion compensation: points measured while the sensor moved, re-expressed in the sensor frame at the scan stamp.

A spinning LiDAR measures each point from the pose the sensor had at that point's time; at 10 m/s a 0.1 s sweep
ends 1 m from where it began. Given per-point times (seconds relative to the stamp) and the sensor's pose at those
times relative to its pose at the stamp (odometry, T_stamp_t), each point p_t becomes p_0 = T_stamp_t @ p_t.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from lpr_core.errors import LprError

DEFAULT_TIME_BINS = 128  # one pose per slice of the sweep: at 10 m/s and 30 deg/s, < 1 cm and 0.03 deg within a slice

PoseAt = Callable[[np.ndarray], np.ndarray]


def deskew(points: np.ndarray, time_s: np.ndarray, pose_at: PoseAt, bins: int = DEFAULT_TIME_BINS) -> np.ndarray:
    """The points (N x 3, each in the sensor frame at its own time) in the sensor frame at the stamp (t = 0).

    pose_at(times) -> (T, 4, 4) sensor poses at those times relative to the pose at the stamp (T_stamp_t). The
    sweep's time span is cut into `bins` equal slices, each moved by the pose at its centre (one pose_at call).
    """
    points = np.asarray(points)
    time_s = np.asarray(time_s, dtype=np.float64).reshape(-1)
    if points.ndim != 2 or points.shape[1] != 3:
        raise LprError(f"deskew needs N x 3 points, got shape {points.shape}")
    if time_s.shape[0] != points.shape[0]:
        raise LprError(f"deskew needs one time per point: {time_s.shape[0]} times for {points.shape[0]} points")
    if bins < 1:
        raise LprError(f"deskew needs at least one time bin, got {bins}")
    if len(points) == 0:
        return points.astype(np.float32)
    if not np.isfinite(time_s).all():
        raise LprError("deskew: point times contain NaN or inf")
    t_min, t_max = float(time_s.min()), float(time_s.max())
    width = (t_max - t_min) / bins
    if width <= 0.0:
        slot = np.zeros(len(time_s), dtype=np.int64)
        centres = np.array([t_min])
    else:
        slot = np.minimum(((time_s - t_min) / width).astype(np.int64), bins - 1)
        centres = t_min + (np.arange(bins) + 0.5) * width
    poses = np.asarray(pose_at(centres), dtype=np.float64)
    if poses.shape != (len(centres), 4, 4):
        raise LprError(f"pose_at returned shape {poses.shape} for {len(centres)} times; expected ({len(centres)}, 4, 4)")
    R, t = poses[slot, :3, :3], poses[slot, :3, 3]
    moved = np.einsum("nij,nj->ni", R, points.astype(np.float64)) + t
    return moved.astype(np.float32)


def relative_motion_poses(T0: np.ndarray, T1: np.ndarray, dt_s: float) -> PoseAt:
    """pose_at for deskew() under constant velocity: T0 the sensor pose at the stamp, T1 its pose dt_s later.

    Both are poses in one fixed frame (e.g. odom <- LiDAR); dt_s may be negative (T1 before the stamp). The motion
    T0^-1 T1 is scaled by t / dt_s: rotation by SLERP (its rotation vector scaled), translation linearly; times
    outside [0, dt_s] extrapolate at the same velocity.
    """
    if not np.isfinite(dt_s) or dt_s == 0.0:
        raise LprError(f"relative_motion_poses needs a non-zero finite dt_s, got {dt_s}")
    delta = np.linalg.inv(np.asarray(T0, dtype=np.float64)) @ np.asarray(T1, dtype=np.float64)
    rotvec = Rotation.from_matrix(delta[:3, :3]).as_rotvec()
    translation = delta[:3, 3].copy()

    def pose_at(times_s: np.ndarray) -> np.ndarray:
        s = np.asarray(times_s, dtype=np.float64).reshape(-1) / dt_s
        poses = np.tile(np.eye(4), (len(s), 1, 1))
        poses[:, :3, :3] = Rotation.from_rotvec(s[:, None] * rotvec).as_matrix()
        poses[:, :3, 3] = s[:, None] * translation
        return poses

    return pose_at
