"""Loop closures <-> std_msgs/Float64MultiArray: the two messages the node publishes, encoder and decoder together.

- `loop_closures`: exactly [query_stamp, match_stamp] (seconds), LIO-SAM's layout: its
  mapOptimization::loopInfoHandler drops any message whose data.size() != 2.
- `loop_closure_edges`: one labelled layout: each layout.dim entry names a field and its size, in EDGE_LAYOUT
  order; `pose` is T_match_query as x y z qx qy qz qw, `covariance` its 6x6 covariance row-major in ROS order
  (x y z rx ry rz). Verification fields are NaN when verification is off.
Stamps travel as float64 seconds (LIO-SAM's choice): exact to a fraction of a microsecond, so readers match them
to keyframes by nearest stamp; the edge message also carries both keyframe ids.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from lpr_core.errors import MessageFormatError
from lpr_core.loops import LoopCandidate
from msg_adapters.kit import MessageKit

LOOP_FIELDS = ("query_stamp", "match_stamp")
EDGE_LAYOUT: tuple[tuple[str, int], ...] = (
    ("query_stamp", 1), ("match_stamp", 1), ("query_id", 1), ("match_id", 1), ("query_session", 1), ("match_session", 1),
    ("distance", 1), ("fitness", 1), ("inlier_rmse", 1), ("pose", 7), ("covariance", 36),
)
EDGE_SIZE = sum(size for _, size in EDGE_LAYOUT)


def _multiarray(kit: MessageKit, layout: tuple[tuple[str, int], ...], values: list[float]) -> Any:
    dims = [kit.new("std_msgs/msg/MultiArrayDimension", label=label, size=size, stride=size) for label, size in layout]
    return kit.new("std_msgs/msg/Float64MultiArray", layout=kit.new("std_msgs/msg/MultiArrayLayout", dim=dims, data_offset=0),
                   data=kit.float64_array(np.asarray(values, dtype=np.float64)))


def loop_closure_message(candidate: LoopCandidate, kit: MessageKit) -> Any:
    """The `loop_closures` message: [query_stamp, match_stamp], as LIO-SAM reads it."""
    return _multiarray(kit, tuple((name, 1) for name in LOOP_FIELDS), [candidate.query_stamp, candidate.match_stamp])


def edge_values(candidate: LoopCandidate) -> list[float]:
    """The `loop_closure_edges` values in EDGE_LAYOUT order."""
    T = np.asarray(candidate.T_match_query, dtype=np.float64)
    pose = [*T[:3, 3], *Rotation.from_matrix(T[:3, :3]).as_quat()] if np.isfinite(T).all() else [float("nan")] * 7
    return [candidate.query_stamp, candidate.match_stamp, float(candidate.query_id), float(candidate.match_id),
            float(candidate.query_session), float(candidate.match_session), candidate.distance, candidate.fitness,
            candidate.inlier_rmse, *pose, *np.asarray(candidate.covariance, dtype=np.float64).reshape(36)]


def loop_edge_message(candidate: LoopCandidate, kit: MessageKit) -> Any:
    """The `loop_closure_edges` message of an accepted loop."""
    return _multiarray(kit, EDGE_LAYOUT, edge_values(candidate))


def loop_edge_from_message(msg: Any) -> LoopCandidate:
    """Decode a `loop_closure_edges` message (rclpy or rosbags); MessageFormatError when its layout is not ours."""
    layout = tuple((d.label, int(d.size)) for d in msg.layout.dim)
    if layout != EDGE_LAYOUT:
        raise MessageFormatError(f"not a loop_closure_edges layout: {[label for label, _ in layout]}")
    data = np.asarray(msg.data, dtype=np.float64)
    if data.size != EDGE_SIZE:
        raise MessageFormatError(f"loop_closure_edges carries {data.size} values, expected {EDGE_SIZE}")
    return loop_edge_from_values(data)


def loop_edge_from_values(data: np.ndarray) -> LoopCandidate:
    """A LoopCandidate from EDGE_LAYOUT-ordered values."""
    fields: dict[str, np.ndarray] = {}
    start = 0
    for label, size in EDGE_LAYOUT:
        fields[label] = data[start:start + size]
        start += size
    pose = fields["pose"]
    T = np.full((4, 4), np.nan)
    if np.isfinite(pose).all():
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(pose[3:]).as_matrix()
        T[:3, 3] = pose[:3]

    def scalar(name: str) -> float:
        return float(fields[name][0])

    return LoopCandidate(
        query_stamp_ns=round(scalar("query_stamp") * 1e9), match_stamp_ns=round(scalar("match_stamp") * 1e9),
        query_id=int(scalar("query_id")), match_id=int(scalar("match_id")), distance=scalar("distance"),
        query_session=int(scalar("query_session")), match_session=int(scalar("match_session")),
        fitness=scalar("fitness"), inlier_rmse=scalar("inlier_rmse"), T_match_query=T,
        covariance=fields["covariance"].reshape(6, 6).copy(),
    )
