"""What a scan waits for before it is processed: the odometry that brackets its stamp and, for camera models, the
image nearest in stamp. The live node and `lpr replay` share this rule, so a keyframe gets the same pose and the
same image live as offline.

- Odometry: a scan is ready when odometry stamped at or after the end of its sweep (the stamp plus its largest
  per-point time) has arrived, so its pose and the motion that deskews it are interpolated between the same two
  odometry poses whenever it is processed; the node waits at most sync_wait_s of wall time, replay at most
  sync_wait_s of message time. Until the first odometry arrives the first scans wait for it too (the first scan of
  a bag usually comes just before its odometry); once a scan has waited in vain (`odometry_absent()`), scans go on
  without odometry at once, so a user without odometry pays the wait once.
- Camera: a scan is ready once the camera intrinsics and an image stamped at or after the scan arrived; it is
  paired with the nearest image within camera_slop_s.
Poses come out as LiDAR poses: the odometry's child-frame pose times the LiDAR's pose in that frame (identity when
the child frame is the scan's frame).
"""

from __future__ import annotations

import numpy as np

from lpr_core.camera import CameraPairing
from lpr_core.config import DetectorConfig
from lpr_core.queueing import PoseBuffer
from lpr_core.scan import CameraFrame, Scan


def sweep_end_ns(scan: Scan) -> int:
    """The stamp of the scan's last point: the stamp plus its largest per-point time (the stamp without times)."""
    if scan.time is None or len(scan.time) == 0:
        return scan.stamp_ns
    latest = float(np.nanmax(scan.time)) if np.isfinite(scan.time).any() else 0.0
    return scan.stamp_ns + max(0, round(latest * 1e9))


class SensorInputs:
    """Odometry poses and camera images beside the scans, fed by the node's callbacks or the bag reader."""

    def __init__(self, config: DetectorConfig, needs_camera: bool) -> None:
        self.poses = PoseBuffer()
        self.T_child_lidar = config.lidar_pose_in_child()
        self.child_frame = ""
        self.camera = CameraPairing(config.camera_extrinsic, config.camera_slop_s) if needs_camera else None
        self.slop_ns = round(config.camera_slop_s * 1e9)
        self.odom_frame = ""
        self._latest_image_ns: int | None = None
        self.expects_odometry = True

    def odometry_absent(self) -> None:
        """A scan waited sync_wait_s without any odometry ever arriving: stop waiting for it (until one arrives)."""
        if self.poses.latest_stamp_ns() is None:
            self.expects_odometry = False

    def odometry_late(self, scan: Scan) -> bool:
        """Odometry is flowing but none stamped at or after the end of this scan's sweep has arrived yet."""
        latest = self.poses.latest_stamp_ns()
        return latest is not None and latest < sweep_end_ns(scan)

    def add_odometry(self, stamp_ns: int, pose: np.ndarray, frame_id: str, child_frame_id: str) -> None:
        """An odometry pose of child_frame_id in frame_id."""
        self.poses.add(stamp_ns, pose)
        self.odom_frame = frame_id or self.odom_frame
        self.child_frame = child_frame_id

    def odometry_for(self, scan_frame: str) -> PoseBuffer:
        """The odometry as LiDAR poses for scans in scan_frame: the child-frame pose itself when the odometry's
        child frame is the scan's frame, else times lidar_extrinsic."""
        same = bool(scan_frame) and self.child_frame == scan_frame
        self.poses.extrinsic = np.eye(4) if same else self.T_child_lidar
        return self.poses

    def add_image(self, stamp_ns: int, image: np.ndarray) -> None:
        if self.camera is not None:
            self.camera.add_image(stamp_ns, image)
            self._latest_image_ns = stamp_ns if self._latest_image_ns is None else max(self._latest_image_ns, stamp_ns)

    def add_intrinsics(self, K: np.ndarray, D: np.ndarray) -> None:
        if self.camera is not None:
            self.camera.add_intrinsics(K, D)

    def ready(self, scan: Scan) -> bool:
        """Whether everything that can still arrive for this scan has arrived."""
        if self.poses.latest_stamp_ns() is None:
            if self.expects_odometry:
                return False
        elif self.odometry_late(scan):
            return False
        if self.camera is None:
            return True
        latest_image = self._latest_image_ns
        return self.camera.has_intrinsics() and latest_image is not None and latest_image >= scan.stamp_ns

    def camera_frame(self, stamp_ns: int) -> tuple[CameraFrame | None, str]:
        """The image to pair with a scan (None and why when there is none within camera_slop_s)."""
        if self.camera is None:
            return None, ""
        return self.camera.frame_for(stamp_ns)
