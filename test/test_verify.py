"""Geometric verification: relative poses of right candidates, rejection of wrong ones, the covariance, deskewing."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from lpr_core.errors import ConfigError, LprError
from lpr_core.geometry import pose_yaw, wrap_angle, yaw_pose
from lpr_core.models.scan_context import ScanContext, ScanContextParams
from lpr_core.preprocess import PreprocessConfig
from lpr_core.sim import SimConfig, simulate_drive
from lpr_core.sim.drive import Drive
from lpr_core.verify import (
    Verification,
    VerificationConfig,
    VerificationError,
    covariance_in_match_frame,
    deskew,
    downsample_cloud,
    relative_motion_poses,
    to_ros_order,
    to_rotation_first,
    verify_candidate,
)
from lpr_core.verify.covariance import nearest_pairs, point_to_plane_covariance, point_to_plane_information

try:
    from lpr_core.io.readers import read_kitti_bin, read_kitti_poses
except ImportError:  # the readers' older home
    from msg_adapters.readers import read_kitti_bin, read_kitti_poses

CONFIG = VerificationConfig()
KITTI_00 = "kitti_odometry/sequences/00"


@dataclasses.dataclass
class SimPlaces:
    """Deskewed, downsampled clouds of a simulated drive's frames, with the drive for ground truth."""

    drive: Drive
    clouds: dict[int, np.ndarray]

    def cloud(self, i: int) -> np.ndarray:
        if i not in self.clouds:
            frame = self.drive.frame(i)
            points = deskew(frame.scan.points, frame.scan.time, odometry_motion(self.drive, i))
            self.clouds[i] = downsample_cloud(points, CONFIG.voxel_size_m)
        return self.clouds[i]

    def relative(self, query: int, match: int) -> np.ndarray:
        """Ground truth T_match_query."""
        return np.linalg.inv(self.drive.gt_poses[match]) @ self.drive.gt_poses[query]

    def distance(self, query: int, match: int) -> float:
        return float(np.linalg.norm(self.relative(query, match)[:3, 3]))

    def revisit(self) -> tuple[int, int]:
        """The first revisit (query) and the nearest scan of the first pass (match)."""
        revisits = np.flatnonzero(self.drive.revisits())
        assert len(revisits), f"the simulated loop revisits no place in {len(self.drive)} scans"
        query = int(revisits[0])
        positions = self.drive.gt_poses[:, :3, 3]
        older = np.linalg.norm(positions[: query - 100] - positions[query], axis=1)
        return query, int(np.argmin(older))

    def far_pairs(self, count: int) -> list[tuple[int, int]]:
        """(query, match) pairs more than 40 m apart, spread over the drive."""
        pairs = []
        for query in np.linspace(60, len(self.drive) - 2, 4 * count).astype(int):
            match = (query * 7) % (len(self.drive) - 1)
            if self.distance(query, match) > 40 and len(pairs) < count:
                pairs.append((int(query), int(match)))
        assert len(pairs) == count
        return pairs


NEARBY = (44, 40)  # the same street seen from about 4 m apart


def odometry_motion(drive: Drive, i: int):
    """pose_at for deskew(): constant velocity between the odometry at scan i and at scan i + 1, as the node sees it."""
    return relative_motion_poses(drive.odom_poses[i], drive.odom_poses[i + 1], drive.sensor.sweep_s)


@pytest.fixture(scope="module")
def sim() -> SimPlaces:
    """A 500-scan VLP-16 loop (its last part revisits the start), frames rendered as tests ask for them."""
    return SimPlaces(simulate_drive(SimConfig(seed=0, scans=500, sensor="vlp16", camera=False)), {})


def pose_error(T: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation (degrees) between an estimate and the truth."""
    E = np.linalg.inv(truth) @ T
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(Rotation.from_matrix(E[:3, :3]).magnitude()))


def assert_close_to(result: Verification, truth: np.ndarray) -> None:
    assert result.accepted, result.reason
    assert result.reason == "ok"
    dt, da = pose_error(result.T_match_query, truth)
    assert dt < 0.2 and da < 2.0, f"off by {dt:.3f} m, {da:.2f} deg (from {result.initial_guess})"


def scan_context_yaw(query: np.ndarray, match: np.ndarray) -> float:
    """Scan Context's yaw for the pair: query heading minus match heading."""
    model = ScanContext(ScanContextParams(), PreprocessConfig())
    _, yaw = model.distance(model.describe_points(query), model.describe_points(match)[None])
    return float(yaw[0])


# --- right and wrong candidates on the simulator ---------------------------------------------------------------------


def test_a_revisit_gives_the_ground_truth_relative_pose_with_scan_contexts_yaw_and_without_a_hint(sim: SimPlaces) -> None:
    query, match = sim.revisit()
    truth = sim.relative(query, match)
    assert sim.drive.stamps_ns[query] - sim.drive.stamps_ns[match] > 30e9  # a loop: the place was passed long before
    yaw = scan_context_yaw(sim.cloud(query), sim.cloud(match))
    assert_close_to(verify_candidate(sim.cloud(query), sim.cloud(match), CONFIG, yaw_hint=yaw), truth)
    assert_close_to(verify_candidate(sim.cloud(query), sim.cloud(match), CONFIG), truth)


def test_scan_contexts_yaw_is_the_hint_verification_expects(sim: SimPlaces) -> None:
    # A turned query makes the yaw large, so a sign error cannot hide: SC's yaw is query heading minus match heading.
    query, match = NEARBY
    for degrees in (60.0, -100.0):
        points, T_query_turned = turned(sim.cloud(query), degrees)
        truth = sim.relative(query, match) @ T_query_turned
        yaw = scan_context_yaw(points, sim.cloud(match))
        assert abs(wrap_angle(yaw - pose_yaw(truth))) < np.radians(9)  # within 1.5 of SC's 6 deg sectors
        assert_close_to(verify_candidate(points, sim.cloud(match), CONFIG, yaw_hint=yaw), truth)


def test_the_same_place_from_metres_away_gives_the_relative_pose_with_and_without_a_hint(sim: SimPlaces) -> None:
    query, match = NEARBY
    truth = sim.relative(query, match)
    assert 3.0 < sim.distance(query, match) < 6.0
    for hint in (pose_yaw(truth), None):
        assert_close_to(verify_candidate(sim.cloud(query), sim.cloud(match), CONFIG, yaw_hint=hint), truth)


def turned(points: np.ndarray, degrees: float) -> tuple[np.ndarray, np.ndarray]:
    """The points in a sensor frame turned by -degrees about z, and T_original_turned."""
    turn = yaw_pose(0.0, 0.0, 0.0, np.radians(degrees))
    return (points @ turn[:3, :3].T).astype(np.float32), np.linalg.inv(turn)


def test_a_place_seen_turned_half_round_is_found_without_a_hint(sim: SimPlaces) -> None:
    query, match = NEARBY
    points, T_query_turned = turned(sim.cloud(query), 150.0)
    truth = sim.relative(query, match) @ T_query_turned
    assert_close_to(verify_candidate(points, sim.cloud(match), CONFIG), truth)
    # seeded with a yaw 150 deg off, ICP alone does not get there, and says so
    assert not verify_candidate(points, sim.cloud(match), CONFIG, yaw_hint=0.0).accepted


def test_a_hint_of_the_wrong_sign_is_never_accepted_with_a_wrong_pose(sim: SimPlaces) -> None:
    query, match = NEARBY
    points, T_query_turned = turned(sim.cloud(query), 60.0)
    truth = sim.relative(query, match) @ T_query_turned
    assert_close_to(verify_candidate(points, sim.cloud(match), CONFIG, yaw_hint=pose_yaw(truth)), truth)
    wrong = verify_candidate(points, sim.cloud(match), CONFIG, yaw_hint=-pose_yaw(truth))
    assert not wrong.accepted or pose_error(wrong.T_match_query, truth)[0] < 0.2


def test_two_different_places_are_rejected_with_a_reason(sim: SimPlaces) -> None:
    for query, match in sim.far_pairs(3):
        for hint in (0.0, None):
            result = verify_candidate(sim.cloud(query), sim.cloud(match), CONFIG, yaw_hint=hint)
            assert not result.accepted, f"{query} vs {match} (hint {hint}) accepted: {result}"
            assert result.reason != "ok" and any(word in result.reason for word in ("fitness", "rmse"))
            assert result.T_match_query.shape == (4, 4)


def test_a_candidate_too_sparse_to_verify_is_rejected_before_registration(sim: SimPlaces) -> None:
    result = verify_candidate(sim.cloud(10)[:50], sim.cloud(10), CONFIG)
    assert not result.accepted and "min_points" in result.reason


def test_verification_is_deterministic_without_a_hint(sim: SimPlaces) -> None:
    query, match = NEARBY
    first = verify_candidate(sim.cloud(query), sim.cloud(match), CONFIG)
    again = verify_candidate(sim.cloud(query), sim.cloud(match), CONFIG)
    np.testing.assert_allclose(first.T_match_query, again.T_match_query, atol=1e-9)
    assert first.initial_guess == again.initial_guess


def test_clouds_that_are_not_n_by_3_finite_points_are_refused() -> None:
    good = np.zeros((200, 3), dtype=np.float32)
    with pytest.raises(VerificationError, match="N x 3"):
        verify_candidate(np.zeros((200, 2)), good, CONFIG)
    bad = good.copy()
    bad[5, 1] = np.nan
    with pytest.raises(VerificationError, match="NaN"):
        verify_candidate(good, bad, CONFIG)
    with pytest.raises(VerificationError, match="voxel_size_m"):
        downsample_cloud(good, 0.0)


def test_downsampling_keeps_one_centroid_per_voxel() -> None:
    rng = np.random.default_rng(0)
    lattice = np.stack(np.meshgrid(*[np.arange(10.0)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    points = np.repeat(lattice, 20, axis=0) + rng.uniform(-0.2, 0.2, (20 * len(lattice), 3))  # a tight cluster per point
    down = downsample_cloud(points, 1.0)
    assert down.dtype == np.float32 and down.shape == (1000, 3)
    distance, nearest = cKDTree(lattice).query(down)
    assert len(np.unique(nearest)) == 1000 and distance.max() < 0.15  # each cluster's centroid, once
    assert downsample_cloud(np.empty((0, 3)), 0.5).shape == (0, 3)


# --- configuration ---------------------------------------------------------------------------------------------------


def test_config_from_parameters_takes_known_names_and_refuses_others() -> None:
    config = VerificationConfig.from_dict({"voxel_size_m": 0.75, "min_fitness": 0.6, "icp_correspondence_m": [4.0, 2.0]})
    assert config.voxel_size_m == 0.75 and config.min_fitness == 0.6 and config.icp_correspondence_m == (4.0, 2.0)
    assert VerificationConfig.from_dict({}) == VerificationConfig()
    with pytest.raises(ConfigError, match="voxel_sise_m"):
        VerificationConfig.from_dict({"voxel_sise_m": 0.5})
    with pytest.raises(ConfigError, match="voxel_size_m"):
        VerificationConfig.from_dict({"voxel_size_m": -1.0})
    with pytest.raises(ConfigError, match="min_fitness"):
        VerificationConfig.from_dict({"min_fitness": 1.5})
    with pytest.raises(ConfigError, match="icp_iterations"):
        VerificationConfig.from_dict({"icp_iterations": 2.5})
    with pytest.raises(ConfigError, match="icp_correspondence_m"):
        VerificationConfig.from_dict({"icp_correspondence_m": []})


# --- covariance ------------------------------------------------------------------------------------------------------


def corridor(axis: int, rng: np.random.Generator, noise_m: float = 0.0, n: int = 3000) -> tuple[np.ndarray, np.ndarray]:
    """Two parallel walls 4 m apart and a floor, 40 m long along x (axis 0) or y (axis 1): points and exact normals."""
    along = rng.uniform(-20.0, 20.0, 3 * n)
    across = np.concatenate([np.full(n, -2.0), np.full(n, 2.0), rng.uniform(-2.0, 2.0, n)])
    height = np.concatenate([rng.uniform(-1.5, 1.5, 2 * n), np.full(n, -1.5)])
    normals = np.repeat([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], n, axis=0)
    order = [0, 1, 2] if axis == 0 else [1, 0, 2]
    points = np.column_stack([along, across, height])[:, order]
    return points + rng.normal(0.0, noise_m, points.shape), normals[:, order]


def estimated_normals(points: np.ndarray) -> np.ndarray:
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=1.0, max_nn=30))
    return np.asarray(cloud.normals)


def corridor_covariance(points: np.ndarray, normals: np.ndarray, noise_m: float, rng: np.random.Generator) -> np.ndarray:
    """Covariance of aligning a noisy copy of the corridor onto itself at the identity."""
    query = points + rng.normal(0.0, noise_m, points.shape)
    pairs = nearest_pairs(query, points, np.eye(4), 1.0)
    information, residuals = point_to_plane_information(query, points, normals, np.eye(4), pairs)
    return point_to_plane_covariance(information, residuals, CONFIG.covariance_scale, CONFIG.min_variance,
                                     CONFIG.max_variance)


def check_covariance(cov: np.ndarray) -> None:
    assert cov.shape == (6, 6)
    np.testing.assert_allclose(cov, cov.T)
    assert np.linalg.eigvalsh(cov).min() > 0


def test_a_corridor_leaves_its_axis_free_in_the_translation_block_of_ros_order() -> None:
    rng = np.random.default_rng(0)
    for axis in (0, 1):
        # exact normals: nothing at all constrains the axis, which gets the ceiling (not inf, not negative)
        cov = corridor_covariance(*corridor(axis, rng), 0.05, rng)
        check_covariance(cov)
        variance = np.diag(cov)
        assert variance[axis] == pytest.approx(CONFIG.max_variance, rel=1e-6)  # ROS order: x y z first
        assert np.delete(variance, axis).max() < 1e-3  # y, z and all three rotations are pinned by walls and floor
        # normals estimated from noisy walls: their tilt gives the axis a little information, still by far the least
        points, _ = corridor(axis, rng, noise_m=0.02)
        cov = corridor_covariance(points, estimated_normals(points), 0.05, rng)
        check_covariance(cov)
        variance = np.diag(cov)
        assert np.argmax(variance) == axis
        assert variance[axis] > 100 * np.delete(variance, axis).max()


def test_open3ds_point_to_point_information_cannot_see_the_corridor() -> None:
    # Why the covariance is the point-to-plane one: open3d's information matrix has the translation block N x I.
    points, _ = corridor(0, np.random.default_rng(1), noise_m=0.02)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    info = o3d.pipelines.registration.get_information_matrix_from_point_clouds(cloud, cloud, 0.5, np.eye(4))
    np.testing.assert_allclose(info[3:, 3:], len(points) * np.eye(3))


def test_covariance_grows_with_the_residual() -> None:
    rng = np.random.default_rng(2)
    points, normals = corridor(0, rng)
    quiet, noisy = corridor_covariance(points, normals, 0.02, rng), corridor_covariance(points, normals, 0.1, rng)
    check_covariance(quiet)
    check_covariance(noisy)
    constrained = [1, 2, 3, 4, 5]  # everything but the corridor's axis
    assert (np.diag(noisy)[constrained] > 5 * np.diag(quiet)[constrained]).all()


def test_covariance_of_a_real_verification_is_symmetric_positive_definite_and_grows_with_noise(sim: SimPlaces) -> None:
    query, match = NEARBY
    hint = pose_yaw(sim.relative(query, match))
    clean = verify_candidate(sim.cloud(query), sim.cloud(match), CONFIG, yaw_hint=hint)
    rng = np.random.default_rng(3)
    shaken = (sim.cloud(query) + rng.normal(0.0, 0.05, sim.cloud(query).shape)).astype(np.float32)
    noisy = verify_candidate(shaken, sim.cloud(match), CONFIG, yaw_hint=hint)
    for result in (clean, noisy):
        check_covariance(result.covariance)
    assert noisy.plane_rmse > clean.plane_rmse
    assert np.trace(noisy.covariance[:3, :3]) > np.trace(clean.covariance[:3, :3])
    assert np.trace(noisy.covariance[3:, 3:]) > np.trace(clean.covariance[3:, 3:])


def test_ros_order_and_rotation_first_are_inverse_permutations() -> None:
    M = np.arange(36.0).reshape(6, 6)
    np.testing.assert_array_equal(to_rotation_first(to_ros_order(M)), M)
    ros = to_ros_order(np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0]))  # rotation first: rx ry rz x y z
    np.testing.assert_array_equal(np.diag(ros), [4.0, 5.0, 6.0, 1.0, 2.0, 3.0])


def test_covariance_moved_to_the_match_frame_turns_with_the_relative_pose() -> None:
    cov = np.diag([4.0, 1.0, 1.0, 1e-4, 1e-4, 1e-4])  # uncertain along the query's x
    moved = covariance_in_match_frame(cov, yaw_pose(0.0, 0.0, 0.0, np.pi / 2))
    assert moved[1, 1] == pytest.approx(4.0) and moved[0, 0] == pytest.approx(1.0)  # the query's x is the match's y
    np.testing.assert_allclose(covariance_in_match_frame(cov, np.eye(4)), cov)


# --- deskewing -------------------------------------------------------------------------------------------------------


def surface_error_p90(points: np.ndarray, reference: np.ndarray) -> float:
    """90th percentile of the point-to-plane distance from points to the reference scan's surfaces (pairs < 2 m)."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(reference.astype(np.float64)))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=1.0, max_nn=30))
    normals = np.asarray(cloud.normals)
    distance, nearest = cKDTree(reference).query(points, distance_upper_bound=2.0)
    ok = np.isfinite(distance)
    along_normal = np.einsum("ij,ij->i", normals[nearest[ok]], points[ok] - reference[nearest[ok]])
    return float(np.percentile(np.abs(along_normal), 90))


def test_deskewing_with_odometry_recovers_the_undistorted_geometry(sim: SimPlaces) -> None:
    # The same frame simulated without motion distortion (same world, same poses) is the geometry to recover.
    drive = sim.drive
    still = Drive(dataclasses.replace(drive.config, motion_distortion=False), drive.world, drive.trajectory)
    i = 60
    frame, reference = drive.frame(i), still.frame(i).scan.points
    speed = np.linalg.norm(drive.gt_poses[i + 1, :3, 3] - drive.gt_poses[i, :3, 3]) / drive.sensor.sweep_s
    assert speed > 5.0  # the sweep's last points were measured about a metre from its first ones
    motion = odometry_motion(drive, i)
    raw = surface_error_p90(frame.scan.points, reference)
    fixed = surface_error_p90(deskew(frame.scan.points, frame.scan.time, motion), reference)
    backwards = surface_error_p90(deskew(frame.scan.points, frame.scan.time, lambda t: motion(-np.asarray(t))), reference)
    assert fixed < 0.7 * raw, (fixed, raw)
    assert backwards > raw, (backwards, raw)


def test_deskew_moves_each_point_by_the_pose_at_its_time() -> None:
    rng = np.random.default_rng(4)
    points = rng.uniform(-30, 30, (5000, 3)).astype(np.float32)
    times = rng.uniform(0.0, 0.1, 5000)
    T1 = yaw_pose(1.0, 0.2, 0.0, np.radians(3.0))  # 1 m and 3 deg over 0.1 s
    motion = relative_motion_poses(np.eye(4), T1, 0.1)
    moved = deskew(points, times, motion, bins=100_000)  # one slice per point, near enough: exact poses
    exact = np.einsum("nij,nj->ni", motion(times)[:, :3, :3], points) + motion(times)[:, :3, 3]
    np.testing.assert_allclose(moved, exact, atol=1e-3)
    binned = deskew(points, times, motion)  # the default 128 slices: within a centimetre at 30 m
    assert np.abs(binned - exact).max() < 0.01
    np.testing.assert_allclose(deskew(points, np.zeros(5000), motion), points, atol=1e-5)  # all at the stamp: unmoved


def test_relative_motion_interpolates_and_extrapolates_at_constant_velocity() -> None:
    T0 = yaw_pose(5.0, -2.0, 1.0, 0.3)
    T1 = T0 @ yaw_pose(1.0, 0.0, 0.0, np.radians(10.0))
    motion = relative_motion_poses(T0, T1, 0.1)
    poses = motion(np.array([0.0, 0.05, 0.1, -0.1]))
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(poses[2], np.linalg.inv(T0) @ T1, atol=1e-12)
    assert pose_yaw(poses[1]) == pytest.approx(np.radians(5.0))
    np.testing.assert_allclose(poses[1][:3, 3], [0.5, 0.0, 0.0], atol=1e-12)
    backwards = poses[3]  # the same velocities, backwards in time: inverse rotation, opposite translation
    np.testing.assert_allclose(backwards[:3, :3], poses[2][:3, :3].T, atol=1e-12)
    np.testing.assert_allclose(backwards[:3, 3], -poses[2][:3, 3], atol=1e-12)
    with pytest.raises(LprError, match="dt_s"):
        relative_motion_poses(T0, T1, 0.0)


# --- real KITTI scans ------------------------------------------------------------------------------------------------


def kitti(real_data: Path, frame: int) -> np.ndarray:
    return downsample_cloud(read_kitti_bin(real_data / KITTI_00 / f"velodyne/{frame:06d}.bin").points, CONFIG.voxel_size_m)


def test_consecutive_kitti_frames_are_accepted_with_their_relative_motion(real_data: Path) -> None:
    poses = read_kitti_poses(real_data / KITTI_00 / "poses.txt")  # camera frame: compare frame-free quantities
    truth = np.linalg.inv(poses[0]) @ poses[2]
    query, match = kitti(real_data, 2), kitti(real_data, 0)
    for hint in (0.0, None):
        result = verify_candidate(query, match, CONFIG, yaw_hint=hint)
        assert result.accepted, result.reason
        moved = np.linalg.norm(result.T_match_query[:3, 3])
        assert moved == pytest.approx(np.linalg.norm(truth[:3, 3]), abs=0.1)  # ~1.4 m
        assert result.T_match_query[0, 3] > 1.0  # forward along the LiDAR's x
        turned = np.degrees(Rotation.from_matrix(result.T_match_query[:3, :3]).magnitude())
        assert turned == pytest.approx(np.degrees(Rotation.from_matrix(truth[:3, :3]).magnitude()), abs=0.3)
        assert np.linalg.eigvalsh(result.covariance).min() > 0


def test_kitti_frames_80_m_apart_are_rejected(real_data: Path) -> None:
    poses = read_kitti_poses(real_data / KITTI_00 / "poses.txt")
    assert np.linalg.norm(poses[94][:3, 3] - poses[0][:3, 3]) > 80
    for hint in (0.0, None):
        result = verify_candidate(kitti(real_data, 94), kitti(real_data, 0), CONFIG, yaw_hint=hint)
        assert not result.accepted and result.reason != "ok"
