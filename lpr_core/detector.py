"""LoopClosureDetector: the one object the live node and `lpr replay` both drive.

    scan -> keyframe policy -> preprocess -> describe -> query the database (older than the exclusion window)
         -> re-rank with the model's distance -> candidates under the threshold -> add the keyframe

Time is message time: the exclusion window compares header stamps, never the wall clock, so a bag replayed
faster than real time gives what the live node gave.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from lpr_core.config import DetectorConfig
from lpr_core.database import DatabaseSchema, KeyframeDatabase, open_database
from lpr_core.errors import ConfigError
from lpr_core.models import DescriptorModel, load_model
from lpr_core.scan import Scan

# The loop_closures message (std_msgs/Float64MultiArray): data[i] is LOOP_FIELDS[i]; the first two as LIO-SAM reads them.
LOOP_FIELDS = ("query_stamp", "match_stamp", "query_id", "match_id", "distance", "yaw_rad")


@dataclass(frozen=True)
class LoopCandidate:
    """A reported loop closure: the query keyframe matched an older keyframe at this descriptor distance.
    yaw_rad: the query's heading minus the match's, where the model gives it (Scan Context), else NaN."""

    query_stamp_ns: int
    match_stamp_ns: int
    query_id: int
    match_id: int
    distance: float
    yaw_rad: float = float("nan")

    @property
    def query_stamp(self) -> float:
        return self.query_stamp_ns * 1e-9

    @property
    def match_stamp(self) -> float:
        return self.match_stamp_ns * 1e-9

    def to_data(self) -> list[float]:
        """The values of the loop_closures message, in LOOP_FIELDS order."""
        return [self.query_stamp, self.match_stamp, float(self.query_id), float(self.match_id), self.distance, self.yaw_rad]

    @classmethod
    def from_data(cls, data: list[float] | tuple[float, ...]) -> LoopCandidate:
        """A candidate from a loop_closures message (stamps as float seconds: exact to a fraction of a microsecond)."""
        if len(data) < 5:
            raise ValueError(f"a loop_closures message has at least 5 values ({', '.join(LOOP_FIELDS[:5])}), got {len(data)}")
        yaw = float(data[5]) if len(data) > 5 else float("nan")
        return cls(round(data[0] * 1e9), round(data[1] * 1e9), int(data[2]), int(data[3]), float(data[4]), yaw)


@dataclass
class ScanResult:
    """What one scan produced. keyframe_id is None when the policy skipped the scan or it was rejected."""

    keyframe_id: int | None = None
    candidates: list[LoopCandidate] = field(default_factory=list)
    rejected: str | None = None  # why the scan could not be used
    seconds: dict[str, float] = field(default_factory=dict)  # per stage


class KeyframePolicy:
    """Every n-th scan is a keyframe; once odometry poses arrive (and keyframe_distance_m > 0), a scan is a
    keyframe when the sensor moved keyframe_distance_m or turned keyframe_rotation_deg since the last one."""

    def __init__(self, config: DetectorConfig) -> None:
        self.every_n = config.keyframe_every_n
        self.distance_m = config.keyframe_distance_m
        self.rotation_rad = np.radians(config.keyframe_rotation_deg)
        self.count = 0
        self.last_pose: np.ndarray | None = None

    def is_keyframe(self, pose: np.ndarray | None) -> bool:
        self.count += 1
        if pose is not None and self.distance_m > 0:
            if self.last_pose is None:
                return True
            moved = np.linalg.norm(pose[:3, 3] - self.last_pose[:3, 3])
            turn = np.arccos(np.clip((np.trace(self.last_pose[:3, :3].T @ pose[:3, :3]) - 1) / 2, -1, 1))
            return bool(moved >= self.distance_m or (self.rotation_rad > 0 and turn >= self.rotation_rad))
        return (self.count - 1) % self.every_n == 0

    def accepted(self, pose: np.ndarray | None) -> None:
        """Record that the scan became a keyframe (a rejected scan does not reset the distance)."""
        self.last_pose = pose


def _stderr(text: str) -> None:
    print(f"warning: {text}", file=sys.stderr)


def distance_threshold(config: DetectorConfig, model: DescriptorModel) -> float:
    """The threshold a candidate's descriptor distance must stay under: the configured one, or (0 configured)
    the one calibrated on validation data and recorded in the learned model's checkpoint."""
    if config.distance_threshold > 0:
        return config.distance_threshold
    calibrated = getattr(model, "calibrated_threshold", None)
    if calibrated is None:
        raise ConfigError(f"model {model.name} has no calibrated distance_threshold in its checkpoint "
                          f"({getattr(model, 'weights', None) or 'no weights'}): set distance_threshold")
    return calibrated


class LoopClosureDetector:
    """Keyframe database + model + preprocessing, configured by one DetectorConfig."""

    def __init__(self, config: DetectorConfig, database: KeyframeDatabase | None = None,
                 model: DescriptorModel | None = None, warn: Callable[[str], None] = _stderr) -> None:
        self.config = config
        self.model: DescriptorModel = load_model(config, warn) if model is None else model
        self.threshold = distance_threshold(config, self.model)
        self.policy = KeyframePolicy(config)
        self.use_database(database if database is not None else KeyframeDatabase(self.schema(), index=config.database_index))

    @classmethod
    def open(cls, config: DetectorConfig, warn: Callable[[str], None] = _stderr) -> tuple[LoopClosureDetector, str | None]:
        """A detector with the database at config.database_path loaded (empty when the file does not exist).
        A corrupt file is moved aside and the detector starts empty: the returned note says so. A database of
        another model or preprocessing raises DatabaseError rather than being discarded."""
        detector = cls(config, warn=warn)
        if not config.database_path:
            return detector, None
        database, note = open_database(config.database_path, detector.schema(), index=config.database_index)
        detector.use_database(database)
        return detector, note

    def use_database(self, database: KeyframeDatabase) -> None:
        """Match against (and add to) this database; keyframe ids continue after its largest."""
        self.database = database
        self._index_of_id = {database.keyframe(i).keyframe_id: i for i in range(len(database))}
        self.next_id = database.next_keyframe_id()

    def schema(self) -> DatabaseSchema:
        """What a database must have been built with to be usable by this detector."""
        return DatabaseSchema(
            model=self.model.name,
            descriptor_shape=tuple(self.model.descriptor_shape),
            key_dim=self.model.key_dim,
            preprocessing_hash=self.model.schema_digest(),
        )

    def save(self, path: str | None = None) -> None:
        """Write the database atomically to path (default: config.database_path)."""
        target = path or self.config.database_path
        if target:
            self.database.save(target)

    def process(self, scan: Scan, pose: np.ndarray | None = None) -> ScanResult:
        """Run one scan through the pipeline. pose: the sensor's odometry pose at the scan stamp, if known."""
        if not self.policy.is_keyframe(pose):
            return ScanResult()
        result = ScanResult()
        if self.model.needs_camera and scan.camera is None:
            result.rejected = f"model {self.model.name} needs a camera image with the scan, and none arrived"
            return result
        t0 = time.perf_counter()
        prepared = self.model.prepare(scan)
        t1 = time.perf_counter()
        result.seconds["preprocess"] = t1 - t0
        if len(prepared.points) < self.config.min_points:
            invalid = f", {scan.dropped_invalid} NaN/inf dropped" if scan.dropped_invalid else ""
            result.rejected = (f"only {len(prepared.points)} valid points after preprocessing "
                               f"(min_points is {self.config.min_points}; {len(scan)} decoded{invalid})")
            return result
        descriptor = self.model.describe([prepared])[0]
        key = self.model.key(descriptor[None])[0]
        t2 = time.perf_counter()
        result.seconds["describe"] = t2 - t1
        keyframe_id = self.next_id
        result.candidates = self.find_loops(descriptor, key, scan.stamp_ns, keyframe_id)
        self._index_of_id[keyframe_id] = self.database.add(descriptor, scan.stamp_ns, keyframe_id, pose=pose, key=key)
        result.seconds["query"] = time.perf_counter() - t2
        self.next_id += 1
        self.policy.accepted(pose)
        result.keyframe_id = keyframe_id
        return result

    def pose_of(self, keyframe_id: int) -> np.ndarray | None:
        """The odometry pose stored with a keyframe, if it had one."""
        index = self._index_of_id.get(keyframe_id)
        return None if index is None else self.database.keyframe(index).pose

    def find_loops(self, descriptor: np.ndarray, key: np.ndarray, stamp_ns: int, keyframe_id: int) -> list[LoopCandidate]:
        """Candidates older than the exclusion window, re-ranked by the model's distance, under the threshold."""
        before_ns = stamp_ns - round(self.config.exclusion_window_s * 1e9)
        shortlist = self.model.shortlist_size(self.config.top_k)
        matches = self.database.query(key, shortlist, before_stamp_ns=before_ns)
        if not matches:
            return []
        stored = self.database.descriptors([m.index for m in matches])
        distances, yaws = self.model.distance(descriptor, stored)
        order = np.argsort(distances, kind="stable")
        candidates = []
        for i in order[: self.config.top_k]:
            if distances[i] >= self.threshold:
                break
            m = matches[i]
            yaw = float(yaws[i]) if yaws is not None else float("nan")
            candidates.append(LoopCandidate(stamp_ns, m.stamp_ns, keyframe_id, m.keyframe_id, float(distances[i]), yaw))
        return candidates
