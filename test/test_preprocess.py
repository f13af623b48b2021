"""Preprocessing: each step does what its config says, deterministically, on real scans."""

from __future__ import annotations

import numpy as np
import pytest

from lpr_core.errors import ConfigError
from lpr_core.io.readers import read_kitti_bin
from lpr_core.nn.sampling import fps_order
from lpr_core.preprocess import PreprocessConfig, Preprocessor, voxel_downsample
from lpr_core.scan import Scan


@pytest.fixture
def kitti_scan(real_data) -> Scan:
    scan = read_kitti_bin(real_data / "kitti_odometry/sequences/00/velodyne/000000.bin")
    scan.stamp_ns = 1_000_000_000
    return scan


def test_range_crop_keeps_points_inside_the_annulus(kitti_scan):
    out = Preprocessor(PreprocessConfig(min_range_m=3.0, max_range_m=30.0))(kitti_scan)
    r = np.hypot(out.points[:, 0], out.points[:, 1])
    assert r.min() >= 3.0 and r.max() < 30.0
    r_all = np.hypot(kitti_scan.points[:, 0], kitti_scan.points[:, 1])
    assert len(out.points) == np.count_nonzero((r_all >= 3.0) & (r_all < 30.0))


def test_ransac_removes_the_road_of_a_real_kitti_scan(kitti_scan):
    """KITTI's Velodyne sits 1.73 m above the road: the removed points are the ones near z = -1.73."""
    config = PreprocessConfig(max_range_m=40.0, ground_removal="ransac")
    out = Preprocessor(config)(kitti_scan)
    cropped = Preprocessor(PreprocessConfig(max_range_m=40.0))(kitti_scan).points
    removed = len(cropped) - len(out.points)
    assert removed > 0.3 * len(cropped)  # the road is a large share of a street scan
    near_road = np.abs(cropped[:, 2] + 1.73) < 0.15
    kept_near_road = np.abs(out.points[:, 2] + 1.73) < 0.15
    assert kept_near_road.sum() < 0.1 * near_road.sum()
    assert (out.points[:, 2] > 0.5).sum() == (cropped[:, 2] > 0.5).sum()  # nothing above the ground is lost


def test_ground_falls_back_to_a_height_band_when_no_level_plane_fits():
    rng = np.random.default_rng(0)
    wall = np.column_stack([np.full(3000, 8.0), rng.uniform(-10, 10, 3000), rng.uniform(-1.7, 3.0, 3000)]).astype(np.float32)
    config = PreprocessConfig(ground_removal="ransac", sensor_height_m=1.73, ground_band_m=0.3)
    out = Preprocessor(config)(Scan(wall))
    # the only plane is vertical: not ground; the band below -1.43 m goes, the wall above stays
    assert out.points[:, 2].min() >= -1.73 + 0.3
    assert len(out.points) == np.count_nonzero(wall[:, 2] >= -1.73 + 0.3)


def test_voxel_grid_keeps_one_centroid_per_occupied_cell():
    points = np.array([[0.1, 0.1, 0.1], [0.3, 0.3, 0.3], [1.2, 0.1, 0.1], [-0.2, 0.0, 0.0]], dtype=np.float32)
    out, intensity = voxel_downsample(points, np.array([1, 3, 5, 7], np.float32), 0.5)
    assert len(out) == 3
    rows = {tuple(round(float(v), 3) for v in p): i for p, i in zip(out, intensity, strict=True)}
    assert rows[(0.2, 0.2, 0.2)] == pytest.approx(2.0)
    assert rows[(1.2, 0.1, 0.1)] == pytest.approx(5.0)


@pytest.mark.parametrize("sampling", ["random", "fps"])
def test_sampling_gives_exactly_n_points_for_large_and_small_inputs(kitti_scan, sampling):
    config = PreprocessConfig(voxel_size_m=0.5 if sampling == "fps" else 0.0, sampling=sampling, num_points=4096)
    assert Preprocessor(config)(kitti_scan).points.shape == (4096, 3)
    few = Scan(kitti_scan.points[:1000], stamp_ns=5)
    out = Preprocessor(PreprocessConfig(sampling=sampling, num_points=4096))(few).points
    assert out.shape == (4096, 3)
    assert len(np.unique(out, axis=0)) == 1000  # topped up by repeating the points it has


def test_raw_mode_pads_or_subsamples_to_twenty_thousand(kitti_scan):
    config = PreprocessConfig(sampling="random", num_points=20000)
    assert Preprocessor(config)(kitti_scan).points.shape == (20000, 3)


def test_same_scan_gives_the_same_points_and_another_seed_others(kitti_scan):
    config = PreprocessConfig(ground_removal="ransac", sampling="random", num_points=4096, seed=3)
    a = Preprocessor(config)(kitti_scan).points
    b = Preprocessor(config)(kitti_scan).points
    np.testing.assert_array_equal(a, b)
    other = Preprocessor(PreprocessConfig(ground_removal="ransac", sampling="random", num_points=4096, seed=4))(kitti_scan)
    assert not np.array_equal(a, other.points)


def test_farthest_point_sampling_spreads_points_wider_than_random(kitti_scan):
    points, _ = voxel_downsample(kitti_scan.points, None, 0.5)
    fps = points[fps_order(points, 256)]
    rand = points[np.random.default_rng(0).choice(len(points), 256, replace=False)]

    def min_gap(p: np.ndarray) -> float:
        d = np.linalg.norm(p[:, None] - p[None], axis=2)
        np.fill_diagonal(d, np.inf)
        return float(d.min())

    assert min_gap(fps) > 5 * min_gap(rand)


def test_normalisation_puts_points_into_the_unit_cube_around_the_centroid(kitti_scan):
    out = Preprocessor(PreprocessConfig(max_range_m=50.0, normalize=True))(kitti_scan)
    assert np.abs(out.points).max() <= 1.0
    np.testing.assert_allclose(out.points.mean(axis=0), 0.0, atol=1e-3)
    restored = out.points * out.scale + out.offset
    cropped = Preprocessor(PreprocessConfig(max_range_m=50.0))(kitti_scan).points
    np.testing.assert_allclose(restored, cropped, atol=1e-4)


def test_unknown_or_invalid_settings_are_refused_by_name():
    with pytest.raises(ConfigError, match="voxel_leaf"):
        PreprocessConfig.from_dict({"voxel_leaf": 0.2})
    with pytest.raises(ConfigError, match="ground_removal"):
        PreprocessConfig(ground_removal="plane")
    with pytest.raises(ConfigError, match="max_range_m"):
        PreprocessConfig(min_range_m=10.0, max_range_m=5.0)


def test_digest_changes_with_any_setting():
    assert PreprocessConfig().digest() == PreprocessConfig().digest()
    assert PreprocessConfig().digest() != PreprocessConfig(voxel_size_m=0.1).digest()
