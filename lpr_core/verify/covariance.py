"""The covariance of a point-to-plane ICP alignment, in ROS order (x y z rx ry rz), always symmetric positive definite.

For each inlier pair (query point p in the query frame, match point q with normal n in the match frame) the residual
is r = n . (R p + t - q). Perturbing the result on the right, T -> T Exp(xi) with xi = (omega, v) in the query
frame (GTSAM's Pose3 convention), gives dr/d(omega) = p x m and dr/dv = m with m = R^T n. The information is
H = sum J^T J / sigma^2 with sigma^2 the mean squared point-to-plane residual of the pairs, so the covariance grows
with the residual. Neighbouring residuals are not independent (voxel centroids, normals from shared neighbours), so
sigma^2 H^-1 is too confident; a variance scale (covariance_scale) makes up for it, measured on simulated loops
(see VerificationConfig). The inverse is taken through the eigen-decomposition with every variance clamped to
[min_variance, max_variance]: directions the geometry leaves free (a corridor's axis) get max_variance, never an
infinite or negative value. open3d's get_information_matrix_from_point_clouds is the point-to-point version: its
translation block is the pair count times the identity whatever the geometry, blind to such degeneracy.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

ROS_FROM_ROTATION_FIRST = np.array([3, 4, 5, 0, 1, 2])  # ROS index i takes rotation-first (open3d, GTSAM) index [i]


def to_ros_order(matrix: np.ndarray) -> np.ndarray:
    """A 6x6 matrix over (rx ry rz x y z), open3d's and GTSAM's order, re-indexed to ROS's (x y z rx ry rz)."""
    return matrix[np.ix_(ROS_FROM_ROTATION_FIRST, ROS_FROM_ROTATION_FIRST)]


def to_rotation_first(matrix: np.ndarray) -> np.ndarray:
    """A 6x6 matrix in ROS order (x y z rx ry rz) re-indexed to rotation first (rx ry rz x y z), for GTSAM."""
    inverse = np.argsort(ROS_FROM_ROTATION_FIRST)
    return matrix[np.ix_(inverse, inverse)]


def point_to_plane_information(query: np.ndarray, match: np.ndarray, match_normals: np.ndarray, T_match_query: np.ndarray,
                               pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit-noise information sum J^T J (6x6, rotation first, right perturbation) of the (query index, match index)
    pairs, and each pair's point-to-plane residual (m)."""
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    R, t = T_match_query[:3, :3], T_match_query[:3, 3]
    p = np.asarray(query, dtype=np.float64)[pairs[:, 0]]
    q = np.asarray(match, dtype=np.float64)[pairs[:, 1]]
    n = np.asarray(match_normals, dtype=np.float64)[pairs[:, 1]]
    residual = np.einsum("ij,ij->i", n, p @ R.T + t - q)
    m = n @ R  # the normals in the query frame: rows of R^T n
    J = np.hstack([np.cross(p, m), m])
    return J.T @ J, residual


def nearest_pairs(query: np.ndarray, match: np.ndarray, T_match_query: np.ndarray, max_distance_m: float) -> np.ndarray:
    """(query index, match index) of each query point's nearest match point within max_distance_m after T_match_query."""
    moved = np.asarray(query, dtype=np.float64) @ T_match_query[:3, :3].T + T_match_query[:3, 3]
    distance, nearest = cKDTree(match).query(moved, distance_upper_bound=max_distance_m)
    inlier = np.flatnonzero(np.isfinite(distance))
    return np.column_stack([inlier, nearest[inlier]])


def regularised_inverse(information: np.ndarray, min_variance: float, max_variance: float) -> np.ndarray:
    """The inverse of a symmetric information matrix with its eigenvalues clamped to [1/max_variance, 1/min_variance]."""
    symmetric = 0.5 * (information + information.T)
    eigenvalues, vectors = np.linalg.eigh(symmetric)
    variances = 1.0 / np.clip(eigenvalues, 1.0 / max_variance, 1.0 / min_variance)
    covariance = (vectors * variances) @ vectors.T
    return 0.5 * (covariance + covariance.T)


def point_to_plane_covariance(information: np.ndarray, residuals: np.ndarray, scale: float, min_variance: float,
                              max_variance: float) -> np.ndarray:
    """6x6 covariance in ROS order (x y z rx ry rz, query frame) from point_to_plane_information()'s unit-noise
    information and residuals: scale x sigma^2 H^-1 with sigma^2 their mean square, regularised."""
    if len(residuals) == 0:
        return np.diag(np.full(6, max_variance))
    variance = scale * max(float(np.mean(np.square(residuals))), min_variance)
    return to_ros_order(regularised_inverse(information / variance, min_variance, max_variance))


def covariance_in_match_frame(covariance_ros: np.ndarray, T_match_query: np.ndarray) -> np.ndarray:
    """A right-perturbation (query-frame) covariance in ROS order, moved to the match frame (left perturbation):
    Ad_T C Ad_T^T, for a PoseWithCovariance whose header is the match's (or the map's) frame."""
    R, t = T_match_query[:3, :3], T_match_query[:3, 3]
    skew = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    adjoint = np.zeros((6, 6))  # ROS order: rows/cols (x y z, rx ry rz)
    adjoint[:3, :3] = R
    adjoint[:3, 3:] = skew @ R
    adjoint[3:, 3:] = R
    moved = adjoint @ covariance_ros @ adjoint.T
    return 0.5 * (moved + moved.T)
