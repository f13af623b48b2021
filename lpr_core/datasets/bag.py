"""A ROS 2 bag (sqlite3 or mcap; the bag folder, or its .db3/.mcap file) with sensor_msgs/PointCloud2 scans.

Poses (`poses`, or the default that `set_default_poses` sets for calls that leave it at "gt"):
- "gt": the bag's nav_msgs/Odometry, interpolated at each scan's header stamp (lpr_core.queueing.PoseBuffer:
  SLERP between the bracketing poses, the nearest within 0.2 s at the ends), right-multiplied by the
  `lidar_extrinsic` option (the LiDAR's pose in the odometry's child frame; default identity). Scans without
  odometry around them are left out (counted in `skipped`). The odometry is trusted: `max_positive_gap_s` 0.
- "kiss-icp": pseudo-labels from KISS-ICP (PyPI kiss-icp) run over the bag's scans in order: the LiDAR's poses
  in the frame of its first scan. Odometry drifts, so these sequences carry `max_positive_gap_s` (default
  10 s: training takes positives only from scans this close in time) and `drift_fraction` (0.02: a pair's
  position error can reach this share of the distance driven between them, so negatives should lie beyond
  negative_m plus that). The poses are cached beside the prepared samples (keyed by the bag's files and the
  KISS-ICP settings), so a second run does not redo the odometry.
Options: topic (PointCloud2 topic; default the bag's only one), odom_topic, lidar_extrinsic (6 or 12 numbers),
max_positive_gap_s, kiss_icp (KISS-ICP settings: max_range, min_range, deskew, voxel_size, max_points_per_voxel,
max_num_threads), cache (default true).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from lpr_core.datasets.base import POSE_SOURCES, PlaceSequence
from lpr_core.errors import ConfigError, FileFormatError, MessageFormatError
from lpr_core.files import atomic_write
from lpr_core.scan import Scan

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
BAG_SUFFIXES = (".db3", ".mcap")
OPTIONS = ("topic", "odom_topic", "lidar_extrinsic", "max_positive_gap_s", "kiss_icp", "cache")
KISS_OPTIONS = {"max_range": ("data", float), "min_range": ("data", float), "deskew": ("data", bool),
                "voxel_size": ("mapping", float), "max_points_per_voxel": ("mapping", int),
                "max_num_threads": ("registration", int)}
KISS_GAP_S = 10.0  # positives of pseudo-labelled scans at most this far apart in time
KISS_DRIFT = 0.02  # KISS-ICP's drift on KITTI is ~0.5-1 % of distance; twice that as the margin
ODOM_MAX_GAP_NS = 200_000_000
POSE_CACHE_VERSION = 1  # bump when the pseudo-labels change for the same bag and settings

_default_poses = "gt"


def set_default_poses(name: str) -> None:
    """Where bags opened without an explicit pose source get their poses ("gt" or "kiss-icp"): `lpr train
    --poses` and `lpr eval --poses` set it, so that the other sources (simulator, KITTI...) keep their own."""
    global _default_poses
    if name not in POSE_SOURCES:
        raise ConfigError(f"--poses must be one of {', '.join(POSE_SOURCES)}, not {name!r}")
    _default_poses = name


def bag_folder(spec: str) -> Path | None:
    """The bag folder a spec names (the folder with metadata.yaml, or the folder of a .db3/.mcap file), else None."""
    path = Path(spec)
    if path.is_file() and path.suffix in BAG_SUFFIXES and (path.parent / "metadata.yaml").is_file():
        return path.parent
    if path.is_dir() and (path / "metadata.yaml").is_file():
        return path
    return None


def matches(spec: str) -> bool:
    return bag_folder(spec) is not None


# --- KISS-ICP ---------------------------------------------------------------------------------------------------------
def kiss_icp_config(overrides: dict[str, Any] | None = None) -> Any:  # -> kiss_icp.config.KISSConfig
    """KISS-ICP's default configuration with `overrides` (names of KISS_OPTIONS); voxel size max_range / 100 as
    KISS-ICP's own loader sets it."""
    from kiss_icp.config import KISSConfig

    overrides = dict(overrides or {})
    unknown = sorted(set(overrides) - set(KISS_OPTIONS))
    if unknown:
        raise ConfigError(f"unknown kiss_icp option(s) {', '.join(unknown)}; known: {', '.join(KISS_OPTIONS)}")
    config = KISSConfig()
    for name, value in overrides.items():
        section, kind = KISS_OPTIONS[name]
        setattr(getattr(config, section), name, kind(value))
    if config.mapping.voxel_size is None:
        config.mapping.voxel_size = float(config.data.max_range / 100.0)
    return config


def kiss_icp_frame(scan: Scan) -> tuple[np.ndarray, np.ndarray]:
    """A scan as KISS-ICP takes it: N x 3 float64 points and per-point times (empty without a time field)."""
    times = np.zeros(0) if scan.time is None or len(scan.time) != len(scan) else np.asarray(scan.time, np.float64)
    return np.asarray(scan.points, dtype=np.float64), times


def kiss_icp_poses(scans: Iterable[Scan], config: Any, progress: bool = False, total: int | None = None) -> np.ndarray:
    """LiDAR poses (N x 4 x 4) from KISS-ICP odometry over scans in time order, in the frame of the first scan."""
    from kiss_icp.kiss_icp import KissICP
    from tqdm import tqdm

    odometry = KissICP(config)
    poses: list[np.ndarray] = []
    previous_stamp: int | None = None
    for scan in tqdm(scans, total=total, desc="kiss-icp odometry", unit="scan", file=sys.stderr, disable=not progress,
                     dynamic_ncols=True):
        points, times = kiss_icp_frame(scan)
        motion = np.array(odometry.last_delta, dtype=np.float64)  # the constant-velocity step KISS-ICP deskews with
        odometry.register_frame(points, times)
        pose = np.array(odometry.last_pose, dtype=np.float64)
        deskewed = bool(len(times)) and config.data.deskew and not np.allclose(motion, np.eye(4))
        if deskewed and previous_stamp is not None and scan.stamp_ns > previous_stamp:
            pose = at_stamp(pose, motion, float(times.max()), (scan.stamp_ns - previous_stamp) * 1e-9)
        poses.append(pose)
        previous_stamp = scan.stamp_ns
    return np.array(poses).reshape(-1, 4, 4)


def at_stamp(deskewed_pose: np.ndarray, motion: np.ndarray, latest_time_s: float, period_s: float) -> np.ndarray:
    """The LiDAR pose at a scan's stamp from KISS-ICP's pose of it. KISS-ICP deskews every point to the scan's
    latest point time (stamp + latest_time_s) with `motion`, its step over one scan period: step back that share."""
    from lpr_core.queueing import interpolate_pose

    back = min(max(latest_time_s / period_s, 0.0), 1.0)
    return deskewed_pose @ np.linalg.inv(interpolate_pose(np.eye(4), motion, back))


# --- the bag ----------------------------------------------------------------------------------------------------------
class BagSequence(PlaceSequence):
    """The PointCloud2 scans of one bag topic, with odometry or KISS-ICP poses; scans are read on demand."""

    def __init__(self, folder: Path, poses: str, options: dict[str, Any], progress: bool = True) -> None:
        from lpr_core.io.bags import open_bag, points_connection

        self.folder = folder
        self.pose_source = poses
        self.skipped = 0
        self._reader: Any = None
        self._messages: Iterator[tuple[Any, int, bytes]] | None = None
        self._next = -1
        with open_bag(folder) as reader:
            self.connection = points_connection(reader.connections, options.get("topic"), folder)
            self.topic = self.connection.topic
            log_ns, stamps = [], []
            for _, log_time, raw in reader.messages(connections=[self.connection]):
                header = reader.deserialize(raw, POINTCLOUD2).header
                log_ns.append(int(log_time))
                stamps.append(int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec))
            if not stamps:
                raise FileFormatError(f"bag {folder}: topic {self.topic} holds no messages")
            self.log_ns = np.asarray(log_ns, dtype=np.int64)
            all_stamps = np.asarray(stamps, dtype=np.int64)
            if poses == "gt":
                keep, pose_array = self._odometry_poses(reader, all_stamps, options)
            else:
                keep, pose_array = np.arange(len(all_stamps)), None
        self.index = keep  # message number (in topic order) of each scan of the sequence
        self.stamps_ns = all_stamps[keep]
        self.skipped = len(all_stamps) - len(keep)
        if pose_array is None:
            pose_array = self._kiss_icp_poses(options, progress)
        self.poses = pose_array
        default_gap = KISS_GAP_S if poses == "kiss-icp" else 0.0
        self.max_positive_gap_s = float(options.get("max_positive_gap_s", default_gap))
        self.drift_fraction = KISS_DRIFT if poses == "kiss-icp" else 0.0
        self.name = f"bag:{folder.resolve()}{self.topic}@{poses}#{len(keep)}"  # the prepared cache's key
        self.group = f"bag:{folder.resolve()}{self.topic}@{poses}"

    def _odometry_poses(self, reader: Any, stamps: np.ndarray, options: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """(kept scan numbers, their LiDAR poses) from the bag's odometry interpolated at the scan stamps."""
        from lpr_core.geometry import parse_extrinsic
        from lpr_core.queueing import PoseBuffer
        from msg_adapters.odometry import odometry_to_pose

        wanted = options.get("odom_topic")
        odometry = [c for c in reader.connections if c.msgtype == ODOMETRY and (wanted is None or c.topic == wanted)]
        topics = sorted({c.topic for c in odometry})
        if not topics:
            what = f"no Odometry topic {wanted}" if wanted else f"no {ODOMETRY} topic"
            raise ConfigError(f"bag {self.folder} has {what}: use --poses kiss-icp for pseudo-labels from KISS-ICP")
        if len(topics) > 1:
            raise ConfigError(f"bag {self.folder} has several Odometry topics ({', '.join(topics)}): choose one with "
                              "the bag option odom_topic")
        buffer = PoseBuffer(max_gap_ns=ODOM_MAX_GAP_NS, maxlen=sum(c.msgcount for c in odometry) + 1)
        if options.get("lidar_extrinsic") is not None:
            buffer.extrinsic = parse_extrinsic(list(options["lidar_extrinsic"]), "lidar_extrinsic")
        for connection, _, raw in reader.messages(connections=odometry):
            try:
                buffer.add(*odometry_to_pose(reader.deserialize(raw, connection.msgtype)))
            except MessageFormatError:
                continue  # a malformed pose only thins the trajectory, as in the node
        keep, poses = [], []
        for k, stamp in enumerate(stamps):
            pose = buffer.pose_at(int(stamp))
            if pose is not None:
                keep.append(k)
                poses.append(pose)
        if not keep:
            raise FileFormatError(f"bag {self.folder}: no scan of {self.topic} has odometry within "
                                  f"{ODOM_MAX_GAP_NS / 1e9:g} s of its stamp")
        return np.asarray(keep, dtype=np.int64), np.asarray(poses, dtype=np.float64)

    def _kiss_icp_poses(self, options: dict[str, Any], progress: bool) -> np.ndarray:
        config = kiss_icp_config(options.get("kiss_icp"))
        cache = _pose_cache_path(self.folder, self.topic, config) if options.get("cache", True) else None
        if cache is not None and cache.is_file():
            try:
                with np.load(cache, allow_pickle=False) as z:
                    if np.array_equal(z["stamps_ns"], self.stamps_ns):
                        return np.asarray(z["poses"], dtype=np.float64)
            except (OSError, ValueError, KeyError):
                pass  # derived data: recompute
        poses = kiss_icp_poses((self.scan(i) for i in range(len(self))), config, progress, total=len(self))
        self.close()
        if cache is not None:
            with atomic_write(cache) as f:
                np.savez(f, stamps_ns=self.stamps_ns, poses=poses)
        return poses

    def scan(self, i: int) -> Scan:
        """Scan i (read in order when asked in order; a jump seeks by the message's log time)."""
        from msg_adapters.pointcloud2 import pointcloud2_to_scan

        if not 0 <= i < len(self.stamps_ns):
            raise IndexError(f"scan {i} of a {len(self.stamps_ns)}-scan bag sequence")
        number = int(self.index[i])
        if self._reader is None:
            from lpr_core.io.bags import open_bag

            self._context = open_bag(self.folder)
            self._reader = self._context.__enter__()
            # connections belong to their reader: find this topic's in the new one
            self._connection = next(c for c in self._reader.connections if c.topic == self.topic and c.msgtype == POINTCLOUD2)
        if self._messages is None or number != self._next:
            # messages from this one's log time on; ones sharing it come first, so skip those before it
            self._messages = self._reader.messages(connections=[self._connection], start=int(self.log_ns[number]))
            first = int(np.searchsorted(self.log_ns, self.log_ns[number], side="left"))
            for _ in range(number - first):
                next(self._messages)
        _, _, raw = next(self._messages)
        self._next = number + 1
        scan = pointcloud2_to_scan(self._reader.deserialize(raw, POINTCLOUD2))
        if scan.stamp_ns != int(self.stamps_ns[i]):
            raise FileFormatError(f"bag {self.folder}: message {number} of {self.topic} changed while reading it")
        return scan

    def close(self) -> None:
        """Release the open bag reader (reopened by the next scan())."""
        if self._reader is not None:
            self._context.__exit__(None, None, None)
        self._reader, self._messages, self._next = None, None, -1

    def __del__(self) -> None:
        with contextlib.suppress(Exception):  # at interpreter shutdown the reader may be half torn down already
            self.close()

    def describe(self) -> str:
        extra = f" ({self.skipped} scans without odometry left out)" if self.skipped else ""
        return super().describe() + f", poses {self.pose_source}" + extra


def _pose_cache_path(folder: Path, topic: str, config: Any) -> Path:
    """Where the KISS-ICP poses of a bag topic are cached: keyed by the bag files' names, sizes and mtimes."""
    from lpr_core.datasets.cache import default_cache_root

    files = sorted(p for p in folder.iterdir() if p.is_file())
    identity = {"version": POSE_CACHE_VERSION, "bag": str(folder.resolve()), "topic": topic, "config": config.model_dump(),
                "files": [(p.name, p.stat().st_size, p.stat().st_mtime_ns) for p in files]}
    key = hashlib.sha256(json.dumps(identity, sort_keys=True, default=str).encode()).hexdigest()[:16]
    return default_cache_root() / "kiss-icp-poses" / f"{folder.name}-{key}.npz"


def open(spec: str, poses: str, options: dict[str, Any]) -> list[PlaceSequence]:
    unknown = sorted(set(options) - set(OPTIONS))
    if unknown:
        raise ConfigError(f"unknown bag option(s) {', '.join(unknown)}; known: {', '.join(OPTIONS)}")
    folder = bag_folder(spec)
    if folder is None:
        raise FileFormatError(f"{spec} is not a ROS 2 bag (a folder with metadata.yaml, or its .db3/.mcap file)")
    source = _default_poses if poses == "gt" else poses
    return [BagSequence(folder, source, options)]
