"""Geometric verification of a loop candidate: register the query keyframe's cloud onto the match's, accept or reject.

    config = VerificationConfig()
    query, match = downsample_cloud(scan_a, config.voxel_size_m), downsample_cloud(scan_b, config.voxel_size_m)
    result = verify_candidate(query, match, config, yaw_hint=yaw)   # yaw: Scan Context's, or None
    result.accepted, result.reason, result.T_match_query, result.covariance

Point-to-plane ICP (open3d) refines an initial guess, coarse to fine: the descriptor's yaw when there is one, else
the best of FPFH + RANSAC global registration and a few yaw seeds. A candidate is accepted when three measures of the
final alignment pass their thresholds: fitness (the share of query points with a match point within
max_correspondence_m: overlap), the point-to-plane RMSE of those pairs (surfaces coincide) and the structure fitness
(the share of the query's non-ground points that lie within structure_distance_m of a match surface). The last one
is what tells a wrong place apart: the ground fits anywhere, walls and poles only where they are. The covariance is
the point-to-plane ICP's, see covariance.py.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from lpr_core.errors import ConfigError, LprError
from lpr_core.geometry import yaw_pose
from lpr_core.typed import from_values
from lpr_core.verify.covariance import point_to_plane_covariance, point_to_plane_information

reg = o3d.pipelines.registration


class VerificationError(LprError):
    """A cloud handed to verification that is not an N x 3 array of finite numbers."""


@dataclass(frozen=True)
class VerificationConfig:
    """Parameters `verification.*`: downsampling, ICP, global registration, acceptance and covariance.

    Defaults measured on 121 right and 83 wrong pairs (KITTI 00-08, HKU Livox, MulRan Riverside, simulated VLP-16 and
    HDL-64 loops): right pairs aligned within 0.2 m had fitness >= 0.53, point-to-plane RMSE <= 0.23 m and structure
    fitness >= 0.33 (>= 0.40 but one); wrong pairs had structure fitness <= 0.30 (KITTI <= 0.12) and none passed all
    three. A 0.75 m voxel (7.7k points for a KITTI scan instead of 12.9k) cost 30 % less CPU but put 4 right pairs
    outside 0.2 m or below threshold.
    """

    voxel_size_m: float = 0.5  # stored keyframe clouds and queries: one point (the centroid) per voxel
    normal_radius_m: float = 1.5  # normals from neighbours within this radius ...
    normal_max_nn: int = 30  # ... at most this many
    coarse_voxel_m: float = 1.0  # coarse ICP stages, FPFH and RANSAC run on clouds downsampled to this voxel size
    icp_correspondence_m: tuple[float, ...] = (3.0, 1.5)  # coarse ICP stages: max correspondence distance of each
    max_correspondence_m: float = 1.0  # final ICP stage (full clouds); fitness, RMSE and covariance use pairs closer
    icp_iterations: int = 30  # ICP iterations per stage at most (each stops earlier once it converges)
    icp_relative_change: float = 1e-4  # ... converged when fitness and RMSE change by less than this (relative)
    seed_iterations: int = 10  # several seeds: each gets this many coarse iterations at the first stage; the best goes on
    min_fitness: float = 0.5  # accept: at least this share of query points has a match point within max_correspondence_m
    max_rmse_m: float = 0.3  # accept: ... the point-to-plane RMSE of those pairs is at most this (m)
    min_structure_fitness: float = 0.35  # accept: ... and at least this share of the query's structure points fits
    max_translation_m: float = 8.0  # accept: ... and the keyframes lie at most this far apart (a loop is the same place:
    #   a narrow-FOV sensor aligns scans 20 m apart along a street, a valid edge but not a revisit)
    structure_max_normal_z: float = 0.6  # structure points: |normal z| below this in the query frame (not ground)
    structure_distance_m: float = 0.1  # a structure point fits when within this of a match surface (point-to-plane)
    yaw_seeds: int = 8  # without a yaw hint: also try ICP from this many evenly spaced yaws (0: FPFH + RANSAC only)
    global_registration: bool = True  # without a yaw hint: try FPFH + RANSAC's alignment too
    global_fallback: bool = False  # with a yaw hint that fails: try the global seeds as well (slower on wrong candidates)
    fpfh_radius_m: float = 5.0  # FPFH feature radius (~5 x coarse_voxel_m) ...
    fpfh_max_nn: int = 100  # ... at most this many neighbours
    ransac_distance_m: float = 1.5  # RANSAC inlier distance (~1.5 x coarse_voxel_m)
    ransac_iterations: int = 3000  # RANSAC hypotheses at most ...
    ransac_confidence: float = 0.999  # ... fewer when this confidence is reached
    ransac_edge_ratio: float = 0.9  # prune hypotheses whose edge lengths differ by more than this ratio
    min_points: int = 100  # a cloud with fewer points is rejected without registration
    covariance_scale: float = 10.0  # ICP's sigma^2 H^-1 times this: measured errors are ~3x its standard deviations
    min_variance: float = 1e-8  # covariance eigenvalues at least this (m^2 and rad^2): always positive definite
    max_variance: float = 1e4  # ... and at most this: directions the geometry leaves free get this
    seed: int = 0  # RANSAC's random seed (o3d.utility.random.seed): the same pair gives the same answer

    def __post_init__(self) -> None:
        positive = ("voxel_size_m", "normal_radius_m", "coarse_voxel_m", "max_correspondence_m", "max_rmse_m",
                    "max_translation_m",
                    "structure_distance_m", "icp_relative_change", "fpfh_radius_m", "ransac_distance_m",
                    "covariance_scale", "min_variance")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ConfigError(f"verification.{name} must be positive, got {getattr(self, name)}")
        for name in ("normal_max_nn", "icp_iterations", "seed_iterations", "fpfh_max_nn", "ransac_iterations", "min_points"):
            if getattr(self, name) < 1:
                raise ConfigError(f"verification.{name} must be at least 1, got {getattr(self, name)}")
        if not self.icp_correspondence_m or not all(d > 0 for d in self.icp_correspondence_m):
            raise ConfigError(f"verification.icp_correspondence_m must be one or more positive distances, "
                              f"got {self.icp_correspondence_m}")
        for name in ("min_fitness", "min_structure_fitness", "structure_max_normal_z"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"verification.{name} must lie in [0, 1], got {getattr(self, name)}")
        if not 0.0 < self.ransac_confidence < 1.0 or not 0.0 < self.ransac_edge_ratio < 1.0:
            raise ConfigError("verification.ransac_confidence and ransac_edge_ratio must lie in (0, 1)")
        if self.yaw_seeds < 0:
            raise ConfigError(f"verification.yaw_seeds must be >= 0, got {self.yaw_seeds}")
        if self.max_variance <= self.min_variance:
            raise ConfigError(f"verification.max_variance ({self.max_variance}) must exceed min_variance ({self.min_variance})")

    @classmethod
    def from_dict(cls, values: dict[str, object]) -> VerificationConfig:
        """Parameters by field name (the part after `verification.`); unknown names and bad values raise ConfigError."""
        return from_values(cls, dict(values), "verification")


@dataclass
class Verification:
    """The outcome for one candidate; T_match_query maps query-frame points into the match frame."""

    accepted: bool
    reason: str  # "ok", or why the candidate was rejected
    fitness: float  # share of query points with a match point within max_correspondence_m
    inlier_rmse: float  # RMS point-to-point distance (m) of those pairs (open3d's inlier_rmse)
    T_match_query: np.ndarray = field(default_factory=lambda: np.eye(4))  # 4x4: the query LiDAR's pose in the match's
    covariance: np.ndarray = field(default_factory=lambda: np.full((6, 6), np.nan))  # 6x6, ROS order x y z rx ry rz
    seconds: float = 0.0  # wall time of the verification
    plane_rmse: float = float("nan")  # RMS point-to-plane residual (m) of the pairs: what max_rmse_m bounds
    structure_fitness: float = 0.0  # share of the query's non-ground points within structure_distance_m of a match surface
    initial_guess: str = ""  # where the chosen alignment started: "hint", "ransac" or "yaw 45"


def downsample_cloud(points: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """One point (the centroid) per voxel_size_m voxel: what is stored per keyframe and registered (M x 3 float32)."""
    points = _as_cloud(points, "points")
    if not voxel_size_m > 0:
        raise VerificationError(f"voxel_size_m must be positive, got {voxel_size_m}")
    if len(points) == 0:
        return np.empty((0, 3), dtype=np.float32)
    return _voxel(points, voxel_size_m).astype(np.float32)


def verify_candidate(query: np.ndarray, match: np.ndarray, config: VerificationConfig,
                     yaw_hint: float | None = None) -> Verification:
    """Register the query's stored cloud onto the match's (each in its own LiDAR frame) and accept or reject.

    yaw_hint: the query's heading minus the match's (radians), as Scan Context's distance() returns it.
    """
    start = time.perf_counter()
    query, match = _as_cloud(query, "query"), _as_cloud(match, "match")
    for name, cloud in (("query", query), ("match", match)):
        if len(cloud) < config.min_points:
            return Verification(False, f"{name} cloud has {len(cloud)} points < min_points {config.min_points}",
                                0.0, float("nan"), seconds=time.perf_counter() - start)
    pair = _Pair(query, match, config)
    if yaw_hint is not None:
        result = pair.align({"hint": yaw_pose(0.0, 0.0, 0.0, float(yaw_hint))})
        if not result.accepted and config.global_fallback:
            result = max(result, pair.align(pair.global_seeds()), key=_rank)
    else:
        result = pair.align(pair.global_seeds())
    result.seconds = time.perf_counter() - start
    return result


class _Pair:
    """The query and match clouds of one candidate, prepared once (normals, coarse copies) for every seed tried."""

    def __init__(self, query: np.ndarray, match: np.ndarray, config: VerificationConfig) -> None:
        self.config = config
        self.query, self.match = query, match
        self.source = _with_normals(query, config.normal_radius_m, config)  # query normals: which points are structure
        self.target = _with_normals(match, config.normal_radius_m, config)  # match normals: point-to-plane residuals
        self.coarse_source, self.coarse_target = (_with_normals(_voxel(c, config.coarse_voxel_m), 2 * config.coarse_voxel_m,
                                                                config) for c in (query, match))

    def global_seeds(self) -> dict[str, np.ndarray]:
        """Initial guesses without a yaw hint: FPFH + RANSAC's alignment and evenly spaced yaws about the sensor's z."""
        seeds: dict[str, np.ndarray] = {}
        if self.config.global_registration:
            seeds["ransac"] = _ransac(self.coarse_source, self.coarse_target, self.config)
        for k in range(self.config.yaw_seeds):
            yaw = 2 * np.pi * k / self.config.yaw_seeds
            seeds[f"yaw {np.degrees(yaw):.0f}"] = yaw_pose(0.0, 0.0, 0.0, yaw)
        return seeds or {"yaw 0": np.eye(4)}

    def align(self, seeds: dict[str, np.ndarray]) -> Verification:
        """The best seed (by coarse fitness after seed_iterations, when there are several) through the coarse stages on
        the coarse clouds, then the final stage on the full clouds."""
        c = self.config
        best = next(iter(seeds))
        if len(seeds) > 1:
            first = c.icp_correspondence_m[:1]
            screened = {name: _icp(self.coarse_source, self.coarse_target, init, first, c, c.seed_iterations)
                        for name, init in seeds.items()}
            best = max(screened, key=lambda name: (screened[name].fitness, -screened[name].inlier_rmse))
        coarse = _icp(self.coarse_source, self.coarse_target, seeds[best], c.icp_correspondence_m, c, c.icp_iterations)
        final = _icp(self.source, self.target, np.array(coarse.transformation), (c.max_correspondence_m,), c, c.icp_iterations)
        return self.judge(np.array(final.transformation), final, best)

    def judge(self, T: np.ndarray, final: reg.RegistrationResult, initial_guess: str) -> Verification:
        """The acceptance measures, verdict and covariance of the final alignment T."""
        c = self.config
        pairs = np.asarray(final.correspondence_set, dtype=np.int64).reshape(-1, 2)
        information, residuals = point_to_plane_information(self.query, self.match, np.asarray(self.target.normals), T, pairs)
        fitness = float(final.fitness)
        rmse = float(final.inlier_rmse) if len(pairs) else float("nan")
        plane_rmse = float(np.sqrt(np.mean(residuals**2))) if len(pairs) else float("nan")
        structure = np.abs(np.asarray(self.source.normals)[:, 2]) < c.structure_max_normal_z
        fits = structure[pairs[:, 0]] & (np.abs(residuals) < c.structure_distance_m)
        structure_fitness = float(fits.sum() / structure.sum()) if structure.any() else 0.0
        if fitness < c.min_fitness:
            reason = f"fitness {fitness:.2f} < {c.min_fitness:.2f}"
        elif not plane_rmse <= c.max_rmse_m:
            reason = f"point-to-plane rmse {plane_rmse:.2f} m > {c.max_rmse_m:.2f} m"
        elif structure_fitness < c.min_structure_fitness:
            reason = f"structure fitness {structure_fitness:.2f} < {c.min_structure_fitness:.2f}"
        elif not np.linalg.norm(T[:3, 3]) <= c.max_translation_m:
            reason = f"keyframes {np.linalg.norm(T[:3, 3]):.1f} m apart > max_translation_m {c.max_translation_m:g}"
        else:
            reason = "ok"
        covariance = point_to_plane_covariance(information, residuals, c.covariance_scale, c.min_variance, c.max_variance)
        return Verification(reason == "ok", reason, fitness, rmse, T, covariance, 0.0, plane_rmse, structure_fitness,
                            initial_guess)


def _rank(v: Verification) -> tuple[bool, float, float]:
    """Order of preference between alignments of one pair: accepted first, then the better structure fit."""
    return v.accepted, v.structure_fitness, v.fitness


def _as_cloud(points: np.ndarray, what: str) -> np.ndarray:
    """points as an N x 3 array of finite numbers, or VerificationError naming what is wrong."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise VerificationError(f"{what}: need an N x 3 array of points, got shape {points.shape}")
    if not np.issubdtype(points.dtype, np.number):
        raise VerificationError(f"{what}: points must be numbers, got dtype {points.dtype}")
    if not np.isfinite(points).all():
        raise VerificationError(f"{what}: points contain NaN or inf")
    return points


def _cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    """An open3d cloud of the points."""
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))


def _with_normals(points: np.ndarray, radius_m: float, config: VerificationConfig) -> o3d.geometry.PointCloud:
    """An open3d cloud of the points with normals from their neighbours within radius_m."""
    cloud = _cloud(points)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=config.normal_max_nn))
    return cloud


def _voxel(points: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """Centroids of the occupied voxel_size_m voxels (float64, for open3d)."""
    return np.asarray(_cloud(points).voxel_down_sample(voxel_size_m).points)


def _ransac(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud, config: VerificationConfig) -> np.ndarray:
    """FPFH features of the coarse clouds, matched mutually and fitted by RANSAC (seeded: the same pair, the same answer)."""
    search = o3d.geometry.KDTreeSearchParamHybrid(radius=config.fpfh_radius_m, max_nn=config.fpfh_max_nn)
    source_features, target_features = (reg.compute_fpfh_feature(c, search) for c in (source, target))
    o3d.utility.random.seed(config.seed)
    # one thread: open3d's parallel RANSAC keeps whichever thread's best hypothesis wins the race, so the same pair
    # could give another answer on another run, and `lpr replay` would not equal the live node
    threads = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)
    try:
        # quiet: open3d warns on stderr whenever the mutual filter leaves few pairs (usual for a wrong candidate)
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            result = reg.registration_ransac_based_on_feature_matching(
                source, target, source_features, target_features, True, config.ransac_distance_m,
                reg.TransformationEstimationPointToPoint(False), 3,
                [reg.CorrespondenceCheckerBasedOnEdgeLength(config.ransac_edge_ratio),
                 reg.CorrespondenceCheckerBasedOnDistance(config.ransac_distance_m)],
                reg.RANSACConvergenceCriteria(config.ransac_iterations, config.ransac_confidence))
    finally:
        o3d.utility.set_max_threads(threads)
    return np.array(result.transformation)


def _icp(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud, init: np.ndarray,
         distances_m: tuple[float, ...], config: VerificationConfig, iterations: int) -> reg.RegistrationResult:
    """Point-to-plane ICP from init, one stage per max correspondence distance, each from the previous result."""
    T = np.asarray(init, dtype=np.float64)
    criteria = reg.ICPConvergenceCriteria(relative_fitness=config.icp_relative_change,
                                          relative_rmse=config.icp_relative_change, max_iteration=iterations)
    result = None
    for distance in distances_m:
        result = reg.registration_icp(source, target, distance, T, reg.TransformationEstimationPointToPlane(), criteria)
        T = result.transformation
    assert result is not None
    return result
