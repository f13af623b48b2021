"""Relocalization: a verified loop into an earlier session gives the query's pose in that session's map frame."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def relocalization_pose(T_map_match: np.ndarray, T_match_query: np.ndarray, covariance: np.ndarray
                        ) -> tuple[tuple[np.ndarray, np.ndarray], np.ndarray]:
    """The query LiDAR's pose in the map frame of the stored match keyframe, T_map_match @ T_match_query, as
    (position, quaternion x y z w), and its 6x6 covariance in ROS order expressed in the map frame (the verified
    edge's query-frame covariance moved by the adjoint of that pose; the stored pose is taken as exact)."""
    from lpr_core.verify import covariance_in_match_frame

    T = np.asarray(T_map_match, dtype=np.float64) @ np.asarray(T_match_query, dtype=np.float64)
    return (T[:3, 3].copy(), Rotation.from_matrix(T[:3, :3]).as_quat()), covariance_in_match_frame(covariance, T)
