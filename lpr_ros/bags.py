"""ROS 2 bags through rosbags (no ROS install needed): writing a simulated drive.

A drive bag holds, per scan and at the scan's stamp: /points (sensor_msgs/PointCloud2: x y z intensity ring time;
intensity float32 on the drive's SimConfig.intensity_max scale, 0-255 unless set or randomised), /image
(sensor_msgs/Image rgb8) and /camera_info (sensor_msgs/CameraInfo) when the camera is on, and /odom
(nav_msgs/Odometry of the LiDAR frame in `odom`, drifting like wheel odometry). The LiDAR-to-camera extrinsic is
not a topic (there is no /tf): `lpr sim` writes it to params.yaml beside the bag.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from lpr_core.errors import ConfigError, LprError

if TYPE_CHECKING:
    from collections.abc import Iterable

    from lpr_core.sim import Drive, Frame

TOPIC_POINTS = "/points"
TOPIC_IMAGE = "/image"
TOPIC_CAMERA_INFO = "/camera_info"
TOPIC_ODOM = "/odom"
ODOM_FRAME = "odom"
BAG_VERSION = 8
STORAGES = ("sqlite3", "mcap")
_MSGTYPES = {
    TOPIC_POINTS: "sensor_msgs/msg/PointCloud2",
    TOPIC_IMAGE: "sensor_msgs/msg/Image",
    TOPIC_CAMERA_INFO: "sensor_msgs/msg/CameraInfo",
    TOPIC_ODOM: "nav_msgs/msg/Odometry",
}


class BagExistsError(LprError):
    """The output bag directory already holds files; bags are never overwritten."""


@dataclass(frozen=True)
class BagWriteStats:
    path: Path
    scans: int
    messages: int
    size_bytes: int


def bag_size_bytes(bag_dir: Path) -> int:
    return sum(f.stat().st_size for f in Path(bag_dir).rglob("*") if f.is_file())


def write_drive_bag(drive: Drive, bag_dir: str | Path, storage: str = "sqlite3", progress: bool = False,
                    frames: Iterable[Frame] | None = None) -> BagWriteStats:
    """Render every frame of the drive into a new ROS 2 bag (rosbag2 version 8, sqlite3 or mcap storage).

    frames: frames already rendered from this drive (default: render them all, in order).
    """
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from msg_adapters.image import CameraIntrinsics, intrinsics_to_camera_info, rgb_to_image
    from msg_adapters.kit import rosbags_kit
    from msg_adapters.odometry import pose_to_odometry
    from msg_adapters.pointcloud2 import scan_to_pointcloud2

    if storage not in STORAGES:
        raise ConfigError(f"unknown bag storage {storage!r}; choose from {', '.join(STORAGES)}")
    bag_dir = Path(bag_dir)
    if bag_dir.exists():
        if not bag_dir.is_dir() or any(bag_dir.iterdir()):
            raise BagExistsError(f"{bag_dir} already exists and is not an empty directory; refusing to overwrite it")
        bag_dir.rmdir()  # rosbags creates the directory itself
    bag_dir.parent.mkdir(parents=True, exist_ok=True)

    typestore = get_typestore(Stores.ROS2_JAZZY)
    kit = rosbags_kit()
    topics = [TOPIC_POINTS, TOPIC_ODOM] + ([TOPIC_IMAGE, TOPIC_CAMERA_INFO] if drive.camera is not None else [])
    dt = drive.sensor.sweep_s
    frames = iter(drive) if frames is None else frames
    if progress:
        from tqdm import tqdm

        frames = tqdm(frames, total=len(drive), unit="scan", desc="lpr sim", dynamic_ncols=True)
    messages = scans = 0
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(bag_dir, version=BAG_VERSION, storage_plugin=plugin) as writer:
        conns = {t: writer.add_connection(t, _MSGTYPES[t], typestore=typestore) for t in topics}

        def write(topic: str, msg: object, stamp_ns: int) -> None:
            nonlocal messages
            writer.write(conns[topic], stamp_ns, typestore.serialize_cdr(msg, _MSGTYPES[topic]))
            messages += 1

        for frame in frames:
            scans += 1
            scan, stamp = frame.scan, frame.scan.stamp_ns
            write(TOPIC_POINTS, scan_to_pointcloud2(scan, kit), stamp)
            if scan.camera is not None and drive.camera is not None:
                cam = scan.camera
                write(TOPIC_IMAGE, rgb_to_image(cam.image, kit, cam.stamp_ns, drive.camera.frame_id), stamp)
                intrinsics = CameraIntrinsics(K=cam.K, D=cam.D, width=cam.width, height=cam.height)
                write(TOPIC_CAMERA_INFO, intrinsics_to_camera_info(intrinsics, kit, cam.stamp_ns, drive.camera.frame_id), stamp)
            linear, angular = _odom_twist(drive.odom_poses, frame.index, dt)
            odom = pose_to_odometry(frame.odom_pose, kit, stamp, ODOM_FRAME, scan.frame_id, linear, angular)
            write(TOPIC_ODOM, odom, stamp)
    return BagWriteStats(bag_dir, scans, messages, bag_size_bytes(bag_dir))


def _odom_twist(odom_poses: np.ndarray, i: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Velocity in the child frame, from the odometry step that ends at scan i (or starts there, for the first)."""
    a, b = (i - 1, i) if i > 0 else (0, min(1, len(odom_poses) - 1))
    if a == b:
        return np.zeros(3), np.zeros(3)
    step = np.linalg.inv(odom_poses[a]) @ odom_poses[b]
    yaw_rate = np.arctan2(step[1, 0], step[0, 0]) / dt
    return step[:3, 3] / dt, np.array([0.0, 0.0, yaw_rate])
