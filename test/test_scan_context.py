"""Scan Context must be a faithful baseline: the reference's binning, ring key and column-shift distance."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lpr_core.io.readers import read_kitti_bin
from lpr_core.models import build_model
from lpr_core.models.scan_context import ScanContext
from lpr_core.preprocess import PreprocessConfig, Preprocessor
from lpr_core.scan import Scan


def make_model(**params: object) -> ScanContext:
    model = build_model("scan_context", dict(params), PreprocessConfig(max_range_m=80.0))
    assert isinstance(model, ScanContext)
    return model


def reference_scan_context(points: np.ndarray, rings: int = 20, sectors: int = 60, radius: float = 80.0,
                           height: float = 2.0) -> np.ndarray:
    """A point-by-point port of the reference C++ makeScancontext (gisbi-kim/scancontext), for comparison."""
    desc = np.full((rings, sectors), -1000.0)
    for x, y, z in points.astype(np.float64):
        z += height
        r = math.hypot(x, y)
        if r > radius:
            continue
        theta = math.degrees(math.atan2(y, x)) % 360.0
        ring = max(min(rings, math.ceil(r / radius * rings)), 1)
        sector = max(min(sectors, math.ceil(theta / 360.0 * sectors)), 1)
        desc[ring - 1, sector - 1] = max(desc[ring - 1, sector - 1], z)
    desc[desc == -1000.0] = 0.0
    return desc


def rotate(points: np.ndarray, yaw_deg: float) -> np.ndarray:
    """The scan a sensor turned by +yaw_deg sees: points rotate by -yaw in its frame."""
    R = Rotation.from_euler("z", -yaw_deg, degrees=True).as_matrix()
    return (points @ R.T).astype(np.float32)


@pytest.fixture
def kitti_scan(real_data):
    return read_kitti_bin(real_data / "kitti_odometry/sequences/00/velodyne/000000.bin")


def test_descriptor_matches_reference_binning_on_a_real_scan(kitti_scan):
    model = make_model()
    subset = kitti_scan.points[::20]  # the reference loop is slow in Python
    desc = model.describe_points(subset)
    assert desc.shape == (20, 60)
    np.testing.assert_allclose(desc, reference_scan_context(subset), atol=1e-5)


def test_bins_hold_the_highest_point_plus_lidar_height_and_empty_bins_zero():
    model = make_model()
    points = np.array([[10.0, 0.0, 1.0], [10.0, 0.01, -0.5], [0.0, 30.0, -3.0], [200.0, 0.0, 5.0]], dtype=np.float32)
    desc = model.describe_points(points)
    # (10, 0): ring ceil(10/80*20)=3, sector 1 -> [2, 0]; max(1, -0.5) + 2
    assert desc[2, 0] == pytest.approx(3.0)
    # (0, 30): ring ceil(7.5)=8, theta 90 deg -> sector ceil(15)=15 -> [7, 14]; below-ground heights are kept
    assert desc[7, 14] == pytest.approx(-1.0)
    # beyond the radius: ignored; everything else empty
    assert np.count_nonzero(desc) == 2


def test_ring_key_is_the_row_mean(kitti_scan):
    model = make_model()
    desc = model.describe([Preprocessor(model.preprocessing)(kitti_scan)])
    np.testing.assert_allclose(model.key(desc)[0], desc[0].mean(axis=1), rtol=1e-6)
    assert model.key(desc).shape == (1, model.key_dim)


@pytest.mark.parametrize("yaw_deg", [0.0, 30.0, -60.0, 174.0])
def test_rotated_scan_matches_with_zero_distance_and_gives_the_yaw(kitti_scan, yaw_deg):
    model = make_model()
    match = model.describe_points(kitti_scan.points)
    query = model.describe_points(rotate(kitti_scan.points, yaw_deg))
    distance, yaw = model.distance(query, match[None])
    assert distance[0] == pytest.approx(0.0, abs=1e-6)
    assert math.degrees(yaw[0]) == pytest.approx(yaw_deg, abs=1e-6)


def test_yaw_between_sectors_is_found_within_one_sector(kitti_scan):
    model = make_model()
    match = model.describe_points(kitti_scan.points)
    query = model.describe_points(rotate(kitti_scan.points, 100.0))
    distance, yaw = model.distance(query, match[None])
    assert abs(math.degrees(yaw[0]) - 100.0) <= 6.0
    assert distance[0] < 0.13  # still a match under the reference threshold


def test_distance_skips_empty_columns_and_is_one_without_overlap():
    model = make_model()
    a = np.zeros((20, 60), np.float32)
    b = np.zeros((20, 60), np.float32)
    a[:, :10] = np.arange(20)[:, None] + 1.0
    b[:, 30:40] = 5.0
    distance, _ = model.distance(a, np.stack([b, a, np.zeros_like(a)]))
    assert distance[1] == pytest.approx(0.0, abs=1e-6)
    assert distance[2] == pytest.approx(1.0)  # no non-empty column pair at any shift
    assert 0.0 < distance[0] < 1.0  # a shift brings the occupied columns together, with differing profiles


def test_real_scans_are_nearest_to_scans_of_their_own_drive(real_data):
    """KITTI frames 0-8 of a sequence are within ~10 m of each other; other sequences are other places."""
    model = make_model()
    files = sorted((real_data / "kitti_odometry/sequences").glob("*/velodyne/00000[0-8].bin"))
    sequences = [f.parent.parent.name for f in files]
    descs = model.describe([Preprocessor(model.preprocessing)(read_kitti_bin(f)) for f in files])
    for i, seq in enumerate(sequences):
        distances, _ = model.distance(descs[i], descs)
        distances[i] = np.inf
        nearest = int(np.argmin(distances))
        assert sequences[nearest] == seq, f"{files[i]} is nearest to {files[nearest]}"
        others = [d for d, s in zip(distances, sequences, strict=True) if s != seq]
        assert min(others) > model_threshold(), "a different drive fell under the loop threshold"


def model_threshold() -> float:
    from lpr_core.config import model_defaults

    return float(model_defaults("scan_context")["distance_threshold"])


def test_empty_scan_gives_an_all_zero_descriptor():
    model = make_model()
    desc = model.describe([Preprocessor(model.preprocessing)(Scan(np.zeros((0, 3), np.float32)))])
    assert desc.shape == (1, 20, 60) and not desc.any()
