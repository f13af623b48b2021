"""Rigid-transform helpers and the TUM trajectory format (stamp x y z qx qy qz qw)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from lpr_core.errors import ConfigError, FileFormatError
from lpr_core.files import atomic_write


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform from a 3x3 rotation and a translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def yaw_matrix(yaw: float) -> np.ndarray:
    """3x3 float32 rotation by yaw (radians) about +z, for turning N x 3 float32 points (`points @ R.T`)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=np.float32)


def yaw_pose(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    """4x4 transform at (x, y, z) turned by yaw (radians) about +z."""
    return make_pose(Rotation.from_euler("z", yaw).as_matrix(), np.array([x, y, z]))


def parse_extrinsic(values: tuple[float, ...] | list[float], name: str = "extrinsic") -> np.ndarray:
    """The pose (4x4) of a target frame in the LiDAR frame, from an extrinsic parameter: 6 numbers
    `x y z roll pitch yaw` (metres, radians; R = Rz(yaw) Ry(pitch) Rx(roll), as static_transform_publisher's
    --x --y --z --roll --pitch --yaw), or 12 numbers, a row-major 3x4 matrix mapping LiDAR points into the target
    frame (KITTI's Tr_velo_to_cam), whose inverse is that pose."""
    v = np.asarray(values, dtype=np.float64).ravel()
    if not np.all(np.isfinite(v)):
        raise ConfigError(f"{name}: every value must be a finite number, got {list(values)}")
    if len(v) == 6:
        return make_pose(Rotation.from_euler("xyz", v[3:]).as_matrix(), v[:3])
    if len(v) == 12:
        T = np.vstack([v.reshape(3, 4), [0.0, 0.0, 0.0, 1.0]])
        R = T[:3, :3]
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-3) or np.linalg.det(R) <= 0:
            raise ConfigError(f"{name}: the 3x4 matrix's left 3x3 block is not a rotation")
        return invert_pose(T)
    raise ConfigError(f"{name} takes 6 numbers (x y z roll pitch yaw) or 12 (a row-major 3x4 matrix), got {len(v)}")


def invert_pose(T: np.ndarray) -> np.ndarray:
    """The inverse of a rigid 4x4 transform."""
    inv = np.eye(4)
    inv[:3, :3] = T[:3, :3].T
    inv[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return inv


def pose_yaw(T: np.ndarray) -> float:
    """Heading (radians) of a 4x4 transform's x axis in the xy plane."""
    return float(np.arctan2(T[1, 0], T[0, 0]))


def azimuth_coverage_deg(points: np.ndarray, bin_deg: float = 5.0, min_range_m: float = 1.0) -> float:
    """How much of the horizon a scan sees: degrees of azimuth (sensor frame, about z) in bins of bin_deg that hold
    at least 0.05% of its points beyond min_range_m (the vehicle's own body left out). A whole spinning sweep gives
    320-360 (KITTI, NCLT, nine of the samples in ../shared/data/real/sensors), a Livox Avia 75-80, a Hesai AT128 120;
    the hesai_xt32m, hesai_ot128 and velodyne_vlp32 samples are part sweeps (110, 175, 190)."""
    xy = np.asarray(points, dtype=np.float64)[:, :2]
    xy = xy[np.isfinite(xy).all(axis=1) & (np.hypot(xy[:, 0], xy[:, 1]) > min_range_m)]
    if not len(xy):
        return 0.0
    bins = max(1, round(360.0 / bin_deg))
    counts = np.histogram(np.degrees(np.arctan2(xy[:, 1], xy[:, 0])), bins=bins, range=(-180.0, 180.0))[0]
    return float((counts >= max(1.0, 0.0005 * len(xy))).sum() * 360.0 / bins)


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Angle(s) wrapped into [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def poses_to_tum(stamps_ns: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """N stamps + N 4x4 poses -> N x 8 rows (stamp_s x y z qx qy qz qw)."""
    quat = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x y z w
    return np.column_stack([np.asarray(stamps_ns, dtype=np.float64) * 1e-9, poses[:, :3, 3], quat])


def write_tum(path: str | Path, stamps_ns: np.ndarray, poses: np.ndarray) -> None:
    """Write a TUM trajectory atomically (temporary file, then rename)."""
    path = Path(path)
    rows = poses_to_tum(stamps_ns, poses)
    with atomic_write(path, "w") as f:
        for stamp_ns, row in zip(np.asarray(stamps_ns, dtype=np.int64).tolist(), rows, strict=True):
            sec, nsec = divmod(stamp_ns, 1_000_000_000)  # exact: the header stamps, not a float64 rounding of them
            f.write(f"{sec}.{nsec:09d} " + " ".join(f"{v:.9g}" for v in row[1:]) + "\n")


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory -> (stamps_ns int64 [N], poses [N, 4, 4])."""
    path = Path(path)
    try:
        rows = np.loadtxt(path, comments="#", ndmin=2)
    except (OSError, ValueError) as exc:
        raise FileFormatError(f"{path}: not a TUM trajectory ({exc})") from exc
    if rows.shape[1] != 8:
        raise FileFormatError(f"{path}: TUM rows need 8 columns (stamp x y z qx qy qz qw), found {rows.shape[1]}")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(rows[:, 4:8]).as_matrix()
    poses[:, :3, 3] = rows[:, 1:4]
    stamps_ns = np.array([_stamp_ns(line.split()[0]) for line in path.read_text().splitlines()
                          if line.strip() and not line.startswith("#")], dtype=np.int64)
    return stamps_ns, poses


def _stamp_ns(text: str) -> int:
    """A decimal seconds string to integer nanoseconds without float rounding."""
    whole, _, frac = text.partition(".")
    sign = -1 if whole.startswith("-") else 1
    return int(whole) * 1_000_000_000 + sign * int((frac + "000000000")[:9])
