"""The back-end end to end: a GTSAM pose graph of keyframes, odometry between-factors and verified loop factors.

    graph = build_pose_graph(stamps_ns, odometry_poses, loops, GraphConfig())
    optimized = optimize(graph)              # keyframe poses after Levenberg-Marquardt
    ate_rmse(optimized, stamps_ns, ground_truth_stamps_ns, ground_truth_poses)

Odometry factors join consecutive keyframes with the odometry's relative motion and a noise that grows with the
distance driven; each accepted loop adds BetweenFactor(match, query, T_match_query) with the verification's
covariance (ROS order there; GTSAM orders rotation first) under a robust kernel (Cauchy or Huber), so a wrong loop
that slipped through costs little. ATE is the RMSE of positions after the rigid (SE(3), no scale) alignment that
minimises it (Horn/Umeyama), with keyframes matched to ground truth by nearest stamp.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from lpr_core.errors import ConfigError
from lpr_core.loops import LoopCandidate
from lpr_core.typed import from_values


@dataclass(frozen=True)
class GraphConfig:
    """Noise and robustness of the pose graph (`graph.*` parameters of `lpr graph`)."""

    odometry_sigma_m: float = 0.02  # translation noise per metre driven between keyframes (plus the floor below)
    odometry_sigma_deg: float = 0.2  # rotation noise per metre driven
    odometry_floor_m: float = 0.01  # noise floor of every odometry factor (m; the rotation floor is 0.1 deg)
    robust_kernel: Literal["cauchy", "huber"] = "cauchy"
    kernel_width: float = 1.0  # in whitened units (sigmas)
    min_loop_sigma_m: float = 0.02  # loop covariances are floored at this translation sigma ...
    min_loop_sigma_deg: float = 0.2  # ... and this rotation sigma (ICP's own covariance is optimistic)
    max_iterations: int = 100

    @classmethod
    def from_dict(cls, values: dict[str, object]) -> GraphConfig:
        config = from_values(cls, values, "graph")
        if min(config.odometry_sigma_m, config.odometry_sigma_deg, config.odometry_floor_m, config.kernel_width) <= 0:
            raise ConfigError("graph sigmas and kernel_width must be positive")
        return config


@dataclass
class PoseGraph:
    graph: object  # gtsam.NonlinearFactorGraph
    initial: object  # gtsam.Values
    count: int
    loops_used: int


def _pose3(T: np.ndarray):  # -> gtsam.Pose3
    import gtsam

    return gtsam.Pose3(gtsam.Rot3(np.asarray(T[:3, :3], dtype=np.float64)), np.asarray(T[:3, 3], dtype=np.float64))


def loop_noise(covariance_ros: np.ndarray, config: GraphConfig) -> np.ndarray:
    """A loop's 6x6 covariance in GTSAM's order (rotation first), floored at the configured sigmas."""
    from lpr_core.verify import to_rotation_first

    covariance = to_rotation_first(np.asarray(covariance_ros, dtype=np.float64))
    floor = np.diag([np.radians(config.min_loop_sigma_deg) ** 2] * 3 + [config.min_loop_sigma_m ** 2] * 3)
    if not np.isfinite(covariance).all():
        return floor * 100.0
    return 0.5 * (covariance + covariance.T) + floor


def build_pose_graph(stamps_ns: Sequence[int], odometry: np.ndarray, loops: Sequence[LoopCandidate],
                     ids: Sequence[int], config: GraphConfig) -> PoseGraph:
    """Keyframes (their ids, stamps and odometry LiDAR poses, in order) and accepted loops into a factor graph."""
    import gtsam

    odometry = np.asarray(odometry, dtype=np.float64)
    if len(odometry) != len(stamps_ns) or len(ids) != len(stamps_ns):
        raise ConfigError("build_pose_graph needs one stamp, id and pose per keyframe")
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    node_of = {int(kid): i for i, kid in enumerate(ids)}
    prior = gtsam.noiseModel.Diagonal.Sigmas(np.full(6, 1e-4))
    graph.add(gtsam.PriorFactorPose3(0, _pose3(odometry[0]), prior))
    for i, T in enumerate(odometry):
        initial.insert(i, _pose3(T))
        if i == 0:
            continue
        delta = np.linalg.inv(odometry[i - 1]) @ T
        metres = float(np.linalg.norm(delta[:3, 3]))
        sigma_t = config.odometry_floor_m + config.odometry_sigma_m * metres
        sigma_r = np.radians(0.1 + config.odometry_sigma_deg * metres)
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_r] * 3 + [sigma_t] * 3))
        graph.add(gtsam.BetweenFactorPose3(i - 1, i, _pose3(delta), noise))
    kernel = (gtsam.noiseModel.mEstimator.Cauchy if config.robust_kernel == "cauchy" else gtsam.noiseModel.mEstimator.Huber)
    used = 0
    for loop in loops:
        if not loop.accepted or not loop.verified or loop.query_id not in node_of or loop.match_id not in node_of:
            continue
        base = gtsam.noiseModel.Gaussian.Covariance(loop_noise(loop.covariance, config))
        noise = gtsam.noiseModel.Robust.Create(kernel.Create(config.kernel_width), base)
        graph.add(gtsam.BetweenFactorPose3(node_of[loop.match_id], node_of[loop.query_id], _pose3(loop.T_match_query), noise))
        used += 1
    return PoseGraph(graph, initial, len(odometry), used)


def optimize(pose_graph: PoseGraph, max_iterations: int = 100) -> np.ndarray:
    """The keyframe poses (N x 4 x 4) after Levenberg-Marquardt."""
    import gtsam

    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    result = gtsam.LevenbergMarquardtOptimizer(pose_graph.graph, pose_graph.initial, params).optimize()
    return np.stack([result.atPose3(i).matrix() for i in range(pose_graph.count)])


def align_rigid(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The 4x4 rigid transform T minimising sum |T source_i - target_i|^2 (Horn/Umeyama without scale)."""
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    U, _, Vt = np.linalg.svd((target - mu_t).T @ (source - mu_s))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, mu_t - R @ mu_s
    return T


def nearest_stamps(stamps_ns: Sequence[int], reference_ns: np.ndarray) -> np.ndarray:
    """For each stamp, the index of the nearest reference stamp."""
    reference_ns = np.asarray(reference_ns, dtype=np.int64)
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    order = np.argsort(reference_ns)
    ref = reference_ns[order]
    if len(ref) == 1:
        return np.zeros(len(stamps), dtype=np.int64)
    idx = np.clip(np.searchsorted(ref, stamps), 1, len(ref) - 1)
    nearest = np.where(np.abs(stamps - ref[idx - 1]) <= np.abs(ref[idx] - stamps), idx - 1, idx)
    return order[nearest]


def aligned_positions(poses: np.ndarray, stamps_ns: Sequence[int], gt_stamps_ns: np.ndarray, gt_poses: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Keyframe positions rigidly aligned to the ground truth, and the ground-truth positions they are matched to."""
    target = np.asarray(gt_poses)[nearest_stamps(stamps_ns, gt_stamps_ns), :3, 3]
    source = np.asarray(poses)[:, :3, 3]
    T = align_rigid(source, target)
    return source @ T[:3, :3].T + T[:3, 3], target


def ate_rmse(poses: np.ndarray, stamps_ns: Sequence[int], gt_stamps_ns: np.ndarray, gt_poses: np.ndarray) -> float:
    """Absolute trajectory error: RMSE (m) of positions after rigid alignment, keyframes matched by nearest stamp."""
    moved, target = aligned_positions(poses, stamps_ns, gt_stamps_ns, gt_poses)
    return float(np.sqrt(np.mean(np.sum((moved - target) ** 2, axis=1))))
