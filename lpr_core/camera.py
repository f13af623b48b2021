"""Camera geometry for camera models (MMDF): projecting LiDAR points into an image, and pairing each scan with
the image nearest in stamp, the same way in the live node and in `lpr replay`.

There is no tf2 here: the LiDAR-to-camera transform comes from the `camera_extrinsic` parameter (6 numbers,
the camera's pose in the LiDAR frame, or KITTI's 12-number Tr_velo_to_cam), the intrinsics from CameraInfo.
"""

from __future__ import annotations

import bisect
import threading
from dataclasses import dataclass

import numpy as np

from lpr_core.geometry import invert_pose, parse_extrinsic
from lpr_core.scan import CameraFrame

MIN_DEPTH_M = 0.1  # points closer than this in front of the camera are not in view


def project(points: np.ndarray, camera: CameraFrame) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N x 2: u right, v down; plumb_bob distortion applied) of N x 3 LiDAR-frame points in
    metres, and which of them are in view (in front of the camera and inside the image)."""
    p = np.asarray(points, dtype=np.float64) @ camera.T_cam_lidar[:3, :3].T + camera.T_cam_lidar[:3, 3]
    depth = p[:, 2]
    in_front = depth > MIN_DEPTH_M
    safe = np.where(in_front, depth, 1.0)
    x, y = p[:, 0] / safe, p[:, 1] / safe
    D = np.zeros(5)
    D[: min(5, len(camera.D))] = np.asarray(camera.D, dtype=np.float64)[:5]
    if np.any(D):
        k1, k2, p1, p2, k3 = D
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
        x, y = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    K = camera.K
    uv = np.column_stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]])
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
    return uv.astype(np.float32), in_front & inside & np.isfinite(uv).all(axis=1)


@dataclass
class _Image:
    stamp_ns: int
    image: np.ndarray


class CameraPairing:
    """Recent images and the latest intrinsics; frame_for(stamp) gives the CameraFrame of the image nearest in
    stamp within `slop_s` (None when there is none: the scan is skipped and counted). Thread-safe: images arrive
    on the executor, scans are paired on the worker.

    Beyond the newest `maxlen` images, an image is kept while a scan still waiting may pair with it (stamped after
    `hold_from(stamp)`, the oldest scan not yet paired), up to `max_bytes` of images: a slow model that lags behind
    the camera still finds each scan's own image instead of a later one."""

    def __init__(self, extrinsic: tuple[float, ...] | list[float], slop_s: float, maxlen: int = 30,
                 max_bytes: int = 1 << 30) -> None:
        self.T_cam_lidar = invert_pose(parse_extrinsic(extrinsic, "camera_extrinsic"))
        self.slop_ns = round(slop_s * 1e9)
        self.maxlen = maxlen
        self.max_bytes = max_bytes
        self._hold_from_ns: int | None = None
        self._bytes = 0
        self._stamps: list[int] = []
        self._images: list[_Image] = []
        self._K: np.ndarray | None = None
        self._D = np.zeros(5)
        self._lock = threading.Lock()

    def add_intrinsics(self, K: np.ndarray, D: np.ndarray) -> None:
        with self._lock:
            self._K, self._D = np.asarray(K, dtype=np.float64), np.asarray(D, dtype=np.float64)

    def has_intrinsics(self) -> bool:
        return self._K is not None

    def hold_from(self, stamp_ns: int) -> None:
        """The oldest scan still to be paired is stamped stamp_ns: images before it (less the slop) may go."""
        with self._lock:
            self._hold_from_ns = stamp_ns - self.slop_ns
            self._evict()

    def add_image(self, stamp_ns: int, image: np.ndarray) -> None:
        with self._lock:
            i = bisect.bisect_right(self._stamps, stamp_ns)
            self._stamps.insert(i, stamp_ns)
            self._images.insert(i, _Image(stamp_ns, image))
            self._bytes += image.nbytes
            self._evict()

    def _evict(self) -> None:
        while len(self._stamps) > self.maxlen and (self._bytes > self.max_bytes or self._hold_from_ns is None
                                                   or self._stamps[0] < self._hold_from_ns):
            self._bytes -= self._images[0].image.nbytes
            del self._stamps[0], self._images[0]

    def frame_for(self, stamp_ns: int) -> tuple[CameraFrame | None, str]:
        """The CameraFrame to pair with a scan at stamp_ns, or None and why not."""
        with self._lock:
            if self._K is None:
                return None, "no camera_info received yet"
            if not self._stamps:
                return None, "no image received yet"
            i = bisect.bisect_left(self._stamps, stamp_ns)
            nearest = min((j for j in (i - 1, i) if 0 <= j < len(self._stamps)), key=lambda j: abs(self._stamps[j] - stamp_ns))
            gap = abs(self._stamps[nearest] - stamp_ns)
            if gap > self.slop_ns:
                return None, f"no image within camera_slop_s of the scan (nearest {gap * 1e-9:.3f} s away)"
            img = self._images[nearest]
            return CameraFrame(img.image, self._K.copy(), self._D.copy(), self.T_cam_lidar.copy(), img.stamp_ns), ""
