"""`lpr replay`: the node's detector over a ROS 2 bag (sqlite3 or mcap), read with rosbags.

Messages go through the same msg_adapters decoders and the same LoopClosureDetector as the live node, in bag
order, so a bag gives the candidates the node gives when it keeps up.
"""

from __future__ import annotations

import sys
import time
from collections import Counter
from collections.abc import Iterable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path

from rosbags.highlevel import AnyReader
from rosbags.interfaces import Connection
from rosbags.typesys import Stores, get_typestore
from tqdm import tqdm

from lpr_core.config import DetectorConfig
from lpr_core.detector import LoopCandidate, LoopClosureDetector
from lpr_core.errors import LprError, MessageFormatError
from lpr_core.files import atomic_write
from lpr_core.queueing import PoseBuffer
from msg_adapters.odometry import odometry_to_pose
from msg_adapters.pointcloud2 import pointcloud2_to_scan

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
CSV_HEADER = "query_stamp,match_stamp,query_id,match_id,distance"


class BagError(LprError):
    """A bag that cannot be opened or has no usable PointCloud2 topic."""


@dataclass
class ReplaySummary:
    bag: str
    topic: str
    scans: int = 0
    keyframes: int = 0
    malformed: Counter[str] = field(default_factory=Counter)  # reason -> count
    rejected: Counter[str] = field(default_factory=Counter)
    candidates: list[LoopCandidate] = field(default_factory=list)
    keyframe_stamps_ns: list[int] = field(default_factory=list)
    wall_s: float = 0.0

    def text(self) -> str:
        rate = self.scans / self.wall_s if self.wall_s > 0 else float("nan")
        lines = [
            f"replayed {self.bag} ({self.topic}): {self.scans} scans, {self.keyframes} keyframes, "
            f"{len(self.candidates)} loop candidates in {self.wall_s:.1f} s ({rate:.1f} scans/s)",
            f"malformed messages skipped: {sum(self.malformed.values())}",
            *(f"  {n} x {reason}" for reason, n in self.malformed.most_common()),
            f"scans rejected: {sum(self.rejected.values())}",
            *(f"  {n} x {reason}" for reason, n in self.rejected.most_common(5)),
        ]
        return "\n".join(lines)


def replay_bag(bag: str | Path, config: DetectorConfig, topic: str | None = None, progress: bool = True,
               detector: LoopClosureDetector | None = None) -> ReplaySummary:
    """Run every PointCloud2 message of `topic` (found by type when None) through the detector."""
    detector = detector or LoopClosureDetector(config)
    with open_bag(bag) as reader:
        points = points_connection(reader.connections, topic, Path(bag))
        odom = [c for c in reader.connections if c.msgtype == ODOMETRY]
        summary = ReplaySummary(str(bag), points.topic)
        poses = PoseBuffer()
        bar = _progress(points.msgcount, progress)
        t0 = time.perf_counter()
        for connection, _, raw in reader.messages(connections=[points, *odom]):
            if connection.msgtype == ODOMETRY:
                with suppress(MessageFormatError):  # odometry only shapes the keyframe policy: a bad one is skipped
                    poses.add(*odometry_to_pose(reader.deserialize(raw, ODOMETRY)))
                continue
            summary.scans += 1
            bar.update(1)
            try:
                scan = pointcloud2_to_scan(reader.deserialize(raw, POINTCLOUD2))
            except MessageFormatError as exc:
                summary.malformed[str(exc)] += 1
                continue
            except Exception as exc:  # CDR that does not deserialise as PointCloud2
                summary.malformed[f"undecodable CDR ({type(exc).__name__}: {exc})"] += 1
                continue
            result = detector.process(scan, poses.pose_at(scan.stamp_ns))
            if result.rejected:
                summary.rejected[result.rejected.split(" (")[0]] += 1
            elif result.keyframe_id is not None:
                summary.keyframes += 1
                summary.keyframe_stamps_ns.append(scan.stamp_ns)
            summary.candidates.extend(result.candidates)
        summary.wall_s = time.perf_counter() - t0
        bar.close()
        return summary


@contextmanager
def open_bag(bag: str | Path) -> Iterator[AnyReader]:
    """An open rosbags AnyReader (ROS 2 Jazzy types for bags without stored definitions); BagError if unreadable."""
    bag = Path(bag)
    if not bag.exists():
        raise BagError(f"bag {bag} does not exist")
    reader = AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY))
    try:
        reader.open()
    except Exception as exc:  # rosbags raises several unrelated types for unreadable bags
        raise BagError(f"cannot open bag {bag}: {exc}") from exc
    try:
        yield reader
    finally:
        reader.close()


def points_connection(connections: Iterable[Connection], topic: str | None, bag: Path) -> Connection:
    """The PointCloud2 connection to read: `topic`, or the bag's only PointCloud2 topic; BagError otherwise."""
    clouds = [c for c in connections if c.msgtype == POINTCLOUD2]
    if topic is not None:
        named = [c for c in connections if c.topic == topic]
        if not named:
            raise BagError(f"bag {bag} has no topic {topic}; PointCloud2 topics: {', '.join(c.topic for c in clouds) or 'none'}")
        if named[0].msgtype != POINTCLOUD2:
            raise BagError(f"topic {topic} in {bag} carries {named[0].msgtype}, not {POINTCLOUD2}")
        return named[0]
    if not clouds:
        raise BagError(f"bag {bag} has no {POINTCLOUD2} topic")
    if len({c.topic for c in clouds}) > 1:
        raise BagError(f"bag {bag} has several PointCloud2 topics ({', '.join(sorted({c.topic for c in clouds}))}): "
                       "choose one with --topic")
    return clouds[0]


def _progress(total: int, enabled: bool) -> tqdm:
    return tqdm(total=total, unit="scan", desc="replay", file=sys.stderr, disable=not enabled, dynamic_ncols=True)


def write_candidates_csv(path: str | Path, candidates: Iterable[LoopCandidate]) -> None:
    """The contract's CSV (query_stamp,match_stamp,query_id,match_id,distance), written atomically."""
    with atomic_write(path, "w") as f:
        f.write(CSV_HEADER + "\n")
        for c in candidates:
            f.write(f"{c.query_stamp:.9f},{c.match_stamp:.9f},{c.query_id},{c.match_id},{c.distance:.9g}\n")


def read_candidates_csv(path: str | Path) -> list[tuple[float, float, int, int, float]]:
    """Rows of a candidates CSV as (query_stamp, match_stamp, query_id, match_id, distance)."""
    lines = Path(path).read_text().splitlines()
    if not lines or lines[0] != CSV_HEADER:
        raise LprError(f"{path}: not a loop-candidate CSV (expected header {CSV_HEADER})")
    rows = []
    for line in lines[1:]:
        q, m, qi, mi, d = line.split(",")
        rows.append((float(q), float(m), int(qi), int(mi), float(d)))
    return rows
