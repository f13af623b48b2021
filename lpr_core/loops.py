"""What the detector reports: a loop candidate, verified or not, with the edge a SLAM back-end adds.

A LoopCandidate links a query keyframe to an older keyframe found by descriptor distance. Verification (ICP)
fills the relative pose T_match_query (the query keyframe's LiDAR pose in the match keyframe's LiDAR frame), its
6x6 covariance in ROS order (x y z rx ry rz, as geometry_msgs/PoseWithCovariance), the fitness and inlier RMSE,
and decides `accepted` with a `reason`. With verification off, those fields are NaN and every candidate under the
descriptor threshold is accepted.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

NAN_POSE = np.full((4, 4), np.nan)
NAN_COVARIANCE = np.full((6, 6), np.nan)


@dataclass(frozen=True)
class LoopCandidate:
    """A loop candidate. yaw_rad: the query's heading minus the match's where the model gives it (Scan Context)."""

    query_stamp_ns: int
    match_stamp_ns: int
    query_id: int
    match_id: int
    distance: float
    yaw_rad: float = float("nan")
    query_session: int = 0
    match_session: int = 0
    fitness: float = float("nan")
    inlier_rmse: float = float("nan")
    T_match_query: np.ndarray = field(default_factory=lambda: NAN_POSE.copy())
    covariance: np.ndarray = field(default_factory=lambda: NAN_COVARIANCE.copy())
    accepted: bool = True
    reason: str = "ok"

    @property
    def query_stamp(self) -> float:
        return self.query_stamp_ns * 1e-9

    @property
    def match_stamp(self) -> float:
        return self.match_stamp_ns * 1e-9

    @property
    def verified(self) -> bool:
        """Whether geometric verification gave this candidate a relative pose."""
        return bool(np.isfinite(self.T_match_query).all())
