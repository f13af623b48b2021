"""Hand-off between the ROS executor and the detector's worker thread, and the odometry pose lookup."""

from __future__ import annotations

import bisect
import threading
from collections import deque
from typing import Generic, TypeVar

import numpy as np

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

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


class PoseBuffer:
    """Recent odometry poses by stamp; pose_at() gives the one nearest a scan stamp within max_gap_ns."""

    def __init__(self, max_gap_ns: int = 200_000_000, maxlen: int = 2000) -> None:
        self.max_gap_ns = max_gap_ns
        self.maxlen = maxlen
        self._stamps: list[int] = []
        self._poses: list[np.ndarray] = []
        self._lock = threading.Lock()

    def add(self, stamp_ns: int, pose: np.ndarray) -> None:
        with self._lock:
            i = bisect.bisect_right(self._stamps, stamp_ns)
            self._stamps.insert(i, stamp_ns)
            self._poses.insert(i, pose)
            if len(self._stamps) > self.maxlen:
                del self._stamps[0], self._poses[0]

    def pose_at(self, stamp_ns: int) -> np.ndarray | None:
        with self._lock:
            if not self._stamps:
                return None
            i = bisect.bisect_left(self._stamps, stamp_ns)
            nearest = min((j for j in (i - 1, i) if 0 <= j < len(self._stamps)), key=lambda j: abs(self._stamps[j] - stamp_ns))
            return self._poses[nearest] if abs(self._stamps[nearest] - stamp_ns) <= self.max_gap_ns else None

    def __len__(self) -> int:
        return len(self._stamps)
