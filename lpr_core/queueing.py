"""Hand-off between the ROS executor and the detector's worker thread, and the odometry pose lookup."""

from __future__ import annotations

import bisect
import threading
from collections import deque
from collections.abc import Callable
from typing import Generic, TypeVar

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

T = TypeVar("T")


class LatestQueue(Generic[T]):
    """A bounded queue that keeps the newest items: putting into a full queue drops (and counts) the oldest,
    so latency stays bounded and memory flat when scans arrive faster than they are processed.
    Retained items come out oldest first, so processing stays in stamp order."""

    def __init__(self, maxsize: int) -> None:
        if maxsize < 1:
            raise ValueError(f"queue size must be >= 1, got {maxsize}")
        self._items: deque[T] = deque()
        self._maxsize = maxsize
        self._cond = threading.Condition()
        self.dropped = 0
        self._closed = False

    def put(self, item: T) -> None:
        with self._cond:
            if len(self._items) >= self._maxsize:
                self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self._cond.notify()

    def get(self, timeout: float | None = None) -> T | None:
        """The oldest retained item, or None after `timeout` seconds or once closed and empty."""
        with self._cond:
            if not self._items and not self._closed:
                self._cond.wait(timeout)
            return self._items.popleft() if self._items else None

    def resize(self, maxsize: int) -> None:
        """Keep at most maxsize items from now on; the oldest beyond it are dropped (and counted) at once."""
        if maxsize < 1:
            raise ValueError(f"queue size must be >= 1, got {maxsize}")
        with self._cond:
            self._maxsize = maxsize
            while len(self._items) > maxsize:
                self._items.popleft()
                self.dropped += 1

    @property
    def maxsize(self) -> int:
        return self._maxsize

    def wake(self) -> None:
        """Make a waiting get() return now (with None when the queue is empty): the worker has other work."""
        with self._cond:
            self._cond.notify_all()

    def clear(self) -> int:
        """Drop every retained item (not counted as dropped); returns how many there were."""
        with self._cond:
            n = len(self._items)
            self._items.clear()
            return n

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


class PoseBuffer:
    """Recent odometry poses by stamp. pose_at(stamp) interpolates between the two poses that bracket it (SLERP for
    the rotation, linear for the translation), or takes the nearest one within max_gap_ns at either end; None when
    odometry is too far away in time. Poses come out right-multiplied by `extrinsic` (the LiDAR's pose in the
    odometry's child frame), so they are LiDAR poses."""

    def __init__(self, max_gap_ns: int = 200_000_000, maxlen: int = 2000) -> None:
        self.extrinsic = np.eye(4)
        self.max_gap_ns = max_gap_ns
        self.maxlen = maxlen
        self._stamps: list[int] = []
        self._poses: list[np.ndarray] = []
        self._lock = threading.Lock()

    def add(self, stamp_ns: int, pose: np.ndarray) -> None:
        with self._lock:
            i = bisect.bisect_right(self._stamps, stamp_ns)
            if i > 0 and self._stamps[i - 1] == stamp_ns:
                self._poses[i - 1] = pose  # a repeated stamp replaces the pose
                return
            self._stamps.insert(i, stamp_ns)
            self._poses.insert(i, pose)
            if len(self._stamps) > self.maxlen:
                del self._stamps[0], self._poses[0]

    def latest_stamp_ns(self) -> int | None:
        with self._lock:
            return self._stamps[-1] if self._stamps else None

    def clear(self) -> None:
        with self._lock:
            self._stamps.clear()
            self._poses.clear()

    def pose_at(self, stamp_ns: int) -> np.ndarray | None:
        with self._lock:
            pose = self._pose_at(stamp_ns)
        return None if pose is None else pose @ self.extrinsic

    def _pose_at(self, stamp_ns: int) -> np.ndarray | None:
        if not self._stamps:
            return None
        i = bisect.bisect_left(self._stamps, stamp_ns)
        if i < len(self._stamps) and self._stamps[i] == stamp_ns:
            return self._poses[i]
        if 0 < i < len(self._stamps):
            t0, t1 = self._stamps[i - 1], self._stamps[i]
            if t1 - t0 <= 2 * self.max_gap_ns:
                return interpolate_pose(self._poses[i - 1], self._poses[i], (stamp_ns - t0) / (t1 - t0))
        nearest = min((j for j in (i - 1, i) if 0 <= j < len(self._stamps)), key=lambda j: abs(self._stamps[j] - stamp_ns))
        return self._poses[nearest] if abs(self._stamps[nearest] - stamp_ns) <= self.max_gap_ns else None

    def motion_during(self, stamp_ns: int) -> Callable[[np.ndarray], np.ndarray] | None:
        """For deskewing a sweep stamped stamp_ns: times (s, relative to the stamp) -> the LiDAR's poses relative
        to its pose at the stamp (T_stamp_t); None without odometry around the stamp."""
        with self._lock:
            reference = self._pose_at(stamp_ns)
            if reference is None:
                return None
            stamps, poses = list(self._stamps), list(self._poses)
        extrinsic = self.extrinsic
        inverse = np.linalg.inv(reference @ extrinsic)
        other = PoseBuffer(self.max_gap_ns, self.maxlen)
        other._stamps, other._poses = stamps, poses

        def relative(times_s: np.ndarray) -> np.ndarray:
            out = np.empty((len(times_s), 4, 4))
            for k, t in enumerate(np.asarray(times_s, dtype=np.float64)):
                pose = other._pose_at(stamp_ns + round(t * 1e9))
                out[k] = np.eye(4) if pose is None else inverse @ pose @ extrinsic
            return out

        return relative

    def __len__(self) -> int:
        return len(self._stamps)


def interpolate_pose(T0: np.ndarray, T1: np.ndarray, alpha: float) -> np.ndarray:
    """The pose a fraction alpha of the way from T0 to T1: SLERP between the rotations, linear in translation."""
    rotations = Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]]))
    out = np.eye(4)
    out[:3, :3] = Slerp([0.0, 1.0], rotations)([float(alpha)]).as_matrix()[0]
    out[:3, 3] = (1 - alpha) * T0[:3, 3] + alpha * T1[:3, 3]
    return out
