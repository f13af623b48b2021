"""`lpr replay`: the node's detector over a ROS 2 bag (sqlite3 or mcap), read with rosbags.

Messages go through the same msg_adapters decoders and the same LoopClosureDetector as the live node, in bag
order, so a bag gives the candidates the node gives when it keeps up.
"""

from __future__ import annotations

import sys
import time
from collections import Counter, deque
from collections.abc import Iterable, Iterator
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.interfaces import Connection
from tqdm import tqdm

from lpr_core.config import NODE_PARAMS, DetectorConfig
from lpr_core.detector import LoopClosureDetector
from lpr_core.errors import LprError, MessageFormatError
from lpr_core.files import atomic_write
from lpr_core.io.bags import POINTCLOUD2, open_bag, points_connection
from lpr_core.loops import LoopCandidate
from lpr_core.scan import Scan, stamp_to_ns
from lpr_core.sync import SensorInputs
from msg_adapters.image import camera_info_to_intrinsics, image_to_rgb
from msg_adapters.loops import edge_values
from msg_adapters.odometry import odometry_to_pose
from msg_adapters.pointcloud2 import pointcloud2_to_scan

ODOMETRY = "nav_msgs/msg/Odometry"
IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
CSV_FIELDS = ("query_stamp", "match_stamp", "query_id", "match_id", "distance")  # the contract's first five columns
POSE_FIELDS = ("x", "y", "z", "qx", "qy", "qz", "qw")
CSV_HEADER = ",".join((*CSV_FIELDS, "query_session", "match_session", "yaw_rad", "fitness", "inlier_rmse", *POSE_FIELDS,
                       *(f"cov_{i}{j}" for i in range(6) for j in range(6)), "accepted", "reason"))


@dataclass
class ReplaySummary:
    bag: str
    topic: str
    scans: int = 0
    keyframes: int = 0
    malformed: Counter[str] = field(default_factory=Counter)  # reason -> count
    rejected: Counter[str] = field(default_factory=Counter)
    candidates: list[LoopCandidate] = field(default_factory=list)  # every judged candidate, accepted or not
    keyframe_stamps_ns: list[int] = field(default_factory=list)
    keyframe_ids: list[int] = field(default_factory=list)
    keyframe_poses: list[np.ndarray | None] = field(default_factory=list)  # odometry LiDAR poses (None without odometry)
    database_path: str = ""
    wall_s: float = 0.0

    @property
    def loops(self) -> list[LoopCandidate]:
        """The accepted loops: what the node publishes."""
        return [c for c in self.candidates if c.accepted]

    def text(self) -> str:
        rate = self.scans / self.wall_s if self.wall_s > 0 else float("nan")
        refused = Counter(c.reason for c in self.candidates if not c.accepted)
        lines = [
            f"replayed {self.bag} ({self.topic}): {self.scans} scans, {self.keyframes} keyframes, "
            f"{len(self.loops)} loop closures ({len(self.candidates)} candidates judged) in {self.wall_s:.1f} s "
            f"({rate:.1f} scans/s)",
            f"candidates rejected: {sum(refused.values())}",
            *(f"  {n} x {reason}" for reason, n in refused.most_common(5)),
            f"malformed messages skipped: {sum(self.malformed.values())}",
            *(f"  {n} x {reason}" for reason, n in self.malformed.most_common()),
            f"scans rejected: {sum(self.rejected.values())}",
            *(f"  {n} x {reason}" for reason, n in self.rejected.most_common(5)),
        ]
        if self.database_path:
            lines.append(f"database {self.database_path}: saved with this run's keyframes")
        return "\n".join(lines)


def replay_bag(bag: str | Path, config: DetectorConfig, topic: str | None = None, progress: bool = True,
               detector: LoopClosureDetector | None = None) -> ReplaySummary:
    """Run every PointCloud2 message of `topic` (found by type when None) through the detector, with the bag's
    odometry (and images, for camera models) paired by the node's rule (lpr_core.sync). `database_path` is
    honoured as in the node: loaded at the start, saved at the end."""
    if detector is None:
        detector, note = LoopClosureDetector.open(config)
        if note:
            print(f"warning: {note}", file=sys.stderr)
    summary = ReplaySummary(str(bag), "")
    t0 = time.perf_counter()
    for scan, inputs in paired_scans(bag, config, detector.model.needs_camera, topic, summary, progress):
        if inputs.camera is not None and scan.camera is None:
            summary.rejected["no camera image within camera_slop_s"] += 1
            continue
        result = detector.process(scan, inputs.odometry_for(scan.frame_id))
        if result.new_session:
            print(f"warning: {result.new_session}", file=sys.stderr)
        if result.rejected:
            summary.rejected[result.rejected.split(" (")[0]] += 1
        elif result.keyframe_id is not None:
            summary.keyframes += 1
            summary.keyframe_stamps_ns.append(scan.stamp_ns)
            summary.keyframe_ids.append(result.keyframe_id)
            summary.keyframe_poses.append(result.pose)
        summary.candidates.extend(result.candidates)
    summary.wall_s = time.perf_counter() - t0
    if config.database_path:
        detector.save()
        summary.database_path = config.database_path
    return summary


def paired_scans(bag: str | Path, config: DetectorConfig, needs_camera: bool, topic: str | None = None,
                 summary: ReplaySummary | None = None, progress: bool = False) -> Iterator[tuple[Scan, SensorInputs]]:
    """Every decodable scan of the bag's PointCloud2 topic in order, once the node's rule says its odometry (and
    image) have arrived (or sync_wait_s of message time passed), with its paired camera frame attached (None when
    there is none) and the sensor inputs holding the odometry. Malformed messages are counted in `summary`."""
    summary = summary if summary is not None else ReplaySummary(str(bag), "")
    with open_bag(bag) as reader:
        points = points_connection(reader.connections, topic, Path(bag))
        summary.topic = points.topic
        inputs = SensorInputs(config, needs_camera)
        inputs.expects_odometry = any(c.msgtype == ODOMETRY for c in reader.connections)
        others = [c for c in reader.connections if c.msgtype in (ODOMETRY,) or
                  (inputs.camera is not None and c.msgtype in (IMAGE, CAMERA_INFO))]
        bar = _progress(points.msgcount, progress)
        wait_ns = round(float(NODE_PARAMS["sync_wait_s"]) * 1e9)
        pending: deque[Scan] = deque()

        def paired(scan: Scan) -> tuple[Scan, SensorInputs]:
            scan.camera = inputs.camera_frame(scan.stamp_ns)[0]
            return scan, inputs

        for connection, _, raw in reader.messages(connections=[points, *others]):
            if connection.msgtype != POINTCLOUD2:
                _feed(inputs, reader, connection, raw)
            else:
                summary.scans += 1
                bar.update(1)
                try:
                    pending.append(pointcloud2_to_scan(reader.deserialize(raw, POINTCLOUD2)))
                except MessageFormatError as exc:
                    summary.malformed[str(exc)] += 1
                except Exception as exc:  # CDR that does not deserialise as PointCloud2
                    summary.malformed[f"undecodable CDR ({type(exc).__name__}: {exc})"] += 1
            newest = pending[-1].stamp_ns if pending else 0
            while pending:
                if not inputs.ready(pending[0]):
                    if newest - pending[0].stamp_ns <= wait_ns:
                        break  # its odometry (or image) may still come
                    inputs.odometry_absent()  # waited sync_wait_s of message time
                yield paired(pending.popleft())
        while pending:
            yield paired(pending.popleft())
        bar.close()


def _feed(inputs: SensorInputs, reader: AnyReader, connection: Connection, raw: bytes) -> None:
    """One odometry, image or camera_info message into the sensor inputs; a malformed one is skipped (it only
    shapes poses and pairing, as in the node)."""
    msg = reader.deserialize(raw, connection.msgtype)
    with suppress(MessageFormatError):
        if connection.msgtype == ODOMETRY:
            stamp_ns, pose = odometry_to_pose(msg)
            inputs.add_odometry(stamp_ns, pose, msg.header.frame_id, msg.child_frame_id)
        elif connection.msgtype == IMAGE:
            inputs.add_image(stamp_to_ns(msg.header.stamp.sec, msg.header.stamp.nanosec), image_to_rgb(msg))
        else:
            intrinsics = camera_info_to_intrinsics(msg)
            inputs.add_intrinsics(intrinsics.K, intrinsics.D)


def _progress(total: int, enabled: bool) -> tqdm:
    return tqdm(total=total, unit="scan", desc="replay", file=sys.stderr, disable=not enabled, dynamic_ncols=True)


def write_candidates_csv(path: str | Path, candidates: Iterable[LoopCandidate]) -> None:
    """The contract's CSV: its five first columns, then the edge fields, `accepted` and `reason`; one row per
    judged candidate (rejected ones too), written atomically."""
    with atomic_write(path, "w") as f:
        f.write(CSV_HEADER + "\n")
        for c in candidates:
            values = edge_values(c)
            pose, covariance = values[9:16], values[16:]
            numbers = [c.query_session, c.match_session, c.yaw_rad, c.fitness, c.inlier_rmse, *pose, *covariance]
            reason = c.reason.replace(",", ";").replace("\n", " ")
            f.write(f"{c.query_stamp:.9f},{c.match_stamp:.9f},{c.query_id},{c.match_id},{c.distance:.9g},"
                    + ",".join(f"{v:.9g}" for v in numbers) + f",{int(c.accepted)},{reason}\n")


def read_candidates_csv(path: str | Path, accepted_only: bool = False) -> list[tuple[float, float, int, int, float]]:
    """Rows of a candidates CSV as (query_stamp, match_stamp, query_id, match_id, distance); any further columns
    are allowed (and, with accepted_only, an `accepted` column filters the rows)."""
    lines = Path(path).read_text().splitlines()
    header = lines[0].split(",") if lines else []
    if tuple(header[: len(CSV_FIELDS)]) != CSV_FIELDS:
        raise LprError(f"{path}: not a loop-candidate CSV (expected a header starting {','.join(CSV_FIELDS)})")
    accepted = header.index("accepted") if "accepted" in header else None
    rows = []
    for line in lines[1:]:
        cells = line.split(",")
        if accepted_only and accepted is not None and cells[accepted] != "1":
            continue
        q, m, qi, mi, d = cells[:5]
        rows.append((float(q), float(m), int(qi), int(mi), float(d)))
    return rows
