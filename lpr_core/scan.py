"""The one in-memory scan type that flows from the message adapters through preprocessing to the models."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class CameraFrame:
    """A camera image taken with a scan, with what is needed to project LiDAR points into it.

    image: H x W x 3 uint8 RGB. K: 3x3 intrinsics. D: distortion coefficients (plumb_bob order).
    T_cam_lidar: 4x4 transform taking LiDAR-frame points into the camera (optical) frame.
    """

    image: np.ndarray
    K: np.ndarray
    D: np.ndarray = field(default_factory=lambda: np.zeros(5))
    T_cam_lidar: np.ndarray = field(default_factory=lambda: np.eye(4))
    stamp_ns: int = 0

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    @property
    def height(self) -> int:
        return int(self.image.shape[0])


@dataclass
class Scan:
    """One LiDAR sweep.

    points: N x 3 float32 (x, y, z in the sensor frame, metres). stamp_ns: header stamp in integer
    nanoseconds (exact; `stamp` gives seconds). Optional per-point fields have length N: intensity float32,
    ring uint16 (laser index), time float32 (seconds relative to the stamp). dropped_invalid counts NaN/inf
    points removed while decoding.
    """

    points: np.ndarray
    stamp_ns: int = 0
    frame_id: str = ""
    intensity: np.ndarray | None = None
    ring: np.ndarray | None = None
    time: np.ndarray | None = None
    camera: CameraFrame | None = None
    dropped_invalid: int = 0

    @property
    def stamp(self) -> float:
        """Header stamp in seconds."""
        return self.stamp_ns * 1e-9

    def __len__(self) -> int:
        return int(self.points.shape[0])


def stamp_to_ns(sec: int, nanosec: int) -> int:
    """builtin_interfaces/Time (sec, nanosec) to integer nanoseconds."""
    return int(sec) * 1_000_000_000 + int(nanosec)


def ns_to_stamp(stamp_ns: int) -> tuple[int, int]:
    """Integer nanoseconds to builtin_interfaces/Time (sec, nanosec)."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return sec, nanosec
