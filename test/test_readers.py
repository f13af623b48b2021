"""Readers for the real dataset files in ../shared/data/real, checked against what the files declare and against open3d."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from PIL import Image as PilImage

from lpr_core.errors import FileFormatError
from lpr_core.io.readers import (
    kitti_camera,
    read_kitti_bin,
    read_kitti_calib,
    read_kitti_poses,
    read_nclt_bin,
    read_pcd,
    read_scan_file,
)


def pcd_header(path: Path) -> dict[str, list[str]]:
    header = {}
    with open(path, "rb") as f:
        for line in f:
            key, *values = line.decode("ascii").split()
            header[key] = values
            if key == "DATA":
                return header
    raise AssertionError(f"{path} has no DATA line")


def test_kitti_bins_hold_every_point_of_the_file(real_data: Path) -> None:
    files = sorted(real_data.glob("kitti_*/**/velodyne/*.bin"))
    assert len(files) > 20
    for path in files:
        scan = read_scan_file(path)
        raw = np.fromfile(path, dtype="<f4").reshape(-1, 4)
        assert len(scan) == path.stat().st_size // 16 > 100_000
        np.testing.assert_array_equal(scan.points, raw[:, :3])
        np.testing.assert_array_equal(scan.intensity, raw[:, 3])
        assert scan.intensity.min() >= 0.0 and scan.intensity.max() <= 1.0  # KITTI reflectance
        assert np.linalg.norm(scan.points, axis=1).max() < 130.0  # HDL-64E range


def test_nclt_bin_decodes_packed_points(real_data: Path) -> None:
    path = real_data / "nclt" / "1326652795280148.bin"
    scan = read_scan_file(path, bin_format="nclt")
    assert len(scan) == path.stat().st_size // 8
    assert np.abs(scan.points).max() <= 100.0  # NCLT packs +-100 m into uint16 steps of 5 mm
    assert 2.0 < np.median(np.linalg.norm(scan.points, axis=1)) < 50.0
    assert scan.ring.dtype == np.uint16 and set(np.unique(scan.ring)) <= set(range(32))  # HDL-32E
    assert len(np.unique(scan.ring)) == 32
    assert scan.intensity.max() <= 255 and scan.stamp_ns == 1326652795280148 * 1000
    steps = np.diff(np.unique(scan.points[:, 0])) / 0.005
    np.testing.assert_allclose(steps, np.round(steps), atol=0.01)  # x on the 5 mm grid


def test_sensor_pcds_match_their_headers_and_open3d(real_data: Path) -> None:
    files = sorted((real_data / "sensors").glob("*.pcd")) + sorted((real_data / "mulran_kaist03" / "Scans").glob("*.pcd"))
    assert len(files) == 12 + 21
    for path in files:
        header = pcd_header(path)
        scan = read_scan_file(path)
        reference = o3d.t.io.read_point_cloud(str(path)).point
        assert len(scan) + scan.dropped_invalid == int(header["WIDTH"][0]) * int(header["HEIGHT"][0])
        finite = np.isfinite(reference.positions.numpy()).all(axis=1)
        np.testing.assert_array_equal(scan.points, reference.positions.numpy()[finite])
        if "intensity" in header["FIELDS"]:
            np.testing.assert_array_equal(scan.intensity, reference.intensity.numpy()[finite, 0])
        else:
            assert scan.intensity is None


def test_vlp16_pcd_reads_channel_as_ring_and_nanosecond_time_stamp(real_data: Path) -> None:
    path = real_data / "sensors" / "velodyne_vlp16.pcd"
    scan = read_pcd(path)
    reference = o3d.t.io.read_point_cloud(str(path)).point
    np.testing.assert_array_equal(scan.ring, reference.channel.numpy()[:, 0])
    assert scan.ring.max() < 16
    np.testing.assert_allclose(scan.time, reference.time_stamp.numpy()[:, 0] * 1e-9, rtol=1e-6)
    assert scan.time.min() >= 0.0 and scan.time.max() < 0.1  # within one 10 Hz sweep


@pytest.mark.parametrize("options", [{"write_ascii": True}, {}, {"compressed": True}], ids=["ascii", "binary", "compressed"])
def test_pcd_written_by_open3d_reads_back(options: dict, real_data: Path, tmp_path: Path) -> None:
    source = read_kitti_bin(real_data / "kitti_object" / "velodyne" / "000001.bin")
    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(source.points))
    cloud.point.intensity = o3d.core.Tensor(source.intensity[:, None])
    o3d.t.io.write_point_cloud(str(tmp_path / "cloud.pcd"), cloud, **options)

    scan = read_pcd(tmp_path / "cloud.pcd")

    np.testing.assert_array_equal(scan.points, source.points)
    np.testing.assert_array_equal(scan.intensity, source.intensity)


HAND_WRITTEN_HEADER = """# .PCD v0.7 - Point Cloud Data file format
VERSION 0.7
FIELDS x y z _ normal ring intensity
SIZE 8 8 8 1 4 2 1
TYPE F F F U F U U
COUNT 1 1 1 1 3 1 1
WIDTH 2
HEIGHT 2
VIEWPOINT 1 2 3 1 0 0 0
POINTS 4
DATA {kind}
"""
HAND_WRITTEN_POINTS = [(1.25, -2.5, 0.125, 0, 0.1, 0.2, 0.3, 7, 200), (3.0, 4.0, 5.0, 0, 0.0, 0.0, 1.0, 31, 0),
                       (float("nan"), 1.0, 1.0, 0, 0.0, 0.0, 0.0, 2, 9), (-6.0, 0.5, -0.75, 9, 1.0, 0.0, 0.0, 65535, 255)]
HAND_WRITTEN_DTYPE = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("_", "u1"), ("normal", "<f4", 3), ("ring", "<u2"),
                               ("intensity", "u1")])


@pytest.mark.parametrize("kind", ["ascii", "binary"])
def test_pcd_with_float64_padding_counts_and_organized_size(kind: str, tmp_path: Path) -> None:
    header = HAND_WRITTEN_HEADER.format(kind=kind).encode()
    if kind == "ascii":
        body = "".join(" ".join(str(v) for v in p) + "\n" for p in HAND_WRITTEN_POINTS).encode()
    else:
        body = np.array([(*p[:4], p[4:7], *p[7:]) for p in HAND_WRITTEN_POINTS], dtype=HAND_WRITTEN_DTYPE).tobytes()
    (tmp_path / "hand.pcd").write_bytes(header + body)

    scan = read_pcd(tmp_path / "hand.pcd")

    assert len(scan) == 3 and scan.dropped_invalid == 1
    np.testing.assert_array_equal(scan.points, [[1.25, -2.5, 0.125], [3.0, 4.0, 5.0], [-6.0, 0.5, -0.75]])
    np.testing.assert_array_equal(scan.ring, [7, 31, 65535])
    np.testing.assert_array_equal(scan.intensity, [200.0, 0.0, 255.0])


def truncations(real_data: Path, tmp_path: Path) -> dict[str, tuple[Path, str]]:
    """Damaged copies of real files: name -> (path, what the error must say)."""
    kitti = (real_data / "kitti_object" / "velodyne" / "000000.bin").read_bytes()
    pcd = (real_data / "sensors" / "velodyne_vlp16.pcd").read_bytes()
    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.frombuffer(kitti, "<f4").reshape(-1, 4)[:, :3].copy()))
    o3d.t.io.write_point_cloud(str(tmp_path / "compressed.pcd"), cloud, compressed=True)
    o3d.t.io.write_point_cloud(str(tmp_path / "ascii.pcd"), cloud, write_ascii=True)
    damaged = {
        "kitti.bin": (kitti[:-6], r"not a whole number of 16-byte points"),
        "nclt.bin": ((real_data / "nclt" / "1326652795280148.bin").read_bytes()[:-3], r"not a whole number of 8-byte points"),
        "binary.pcd": (pcd[:-100], r"binary data has \d+ bytes, fewer than 14831 points x 32 bytes"),
        "header.pcd": (pcd[:120], r"no DATA line"),
        "compressed.pcd": ((tmp_path / "compressed.pcd").read_bytes()[:-1000], r"binary_compressed data has \d+ of its"),
        "ascii.pcd": ((tmp_path / "ascii.pcd").read_bytes()[:-500], r"ascii data has \d+ values, not 115384 points x 3"),
        "fields.pcd": (pcd.replace(b"COUNT 1 1 1 1 1 1 1 1 1 1", b"COUNT 1 1 1 1 1 1 1 1 1"), r"same number of entries"),
        "type.pcd": (pcd.replace(b"TYPE F F F U", b"TYPE F F F F"), r"'intensity' has TYPE F SIZE 1"),
        "points.pcd": (pcd.replace(b"POINTS 14831", b"POINTS 14830"), r"POINTS 14830 is not WIDTH x HEIGHT"),
        "noxyz.pcd": (pcd.replace(b"FIELDS x y z", b"FIELDS u v w"), r"no x/y/z field"),
        "corrupt.pcd": ((tmp_path / "compressed.pcd").read_bytes()[:-200] + bytes(200), r"corrupt binary_compressed data"),
    }
    for name, (data, _) in damaged.items():
        (tmp_path / name).write_bytes(data)
    return {name: (tmp_path / name, message) for name, (_, message) in damaged.items()}


def test_damaged_files_raise_file_format_error_naming_the_problem(real_data: Path, tmp_path: Path) -> None:
    for name, (path, message) in truncations(real_data, tmp_path).items():
        with pytest.raises(FileFormatError, match=message):
            read_scan_file(path, bin_format="nclt" if name.startswith("nclt") else "kitti")


def test_read_scan_file_refuses_other_files(tmp_path: Path) -> None:
    with pytest.raises(FileFormatError, match="cannot read"):
        read_scan_file(tmp_path / "missing.bin")
    (tmp_path / "scan.ply").write_bytes(b"ply\n")
    with pytest.raises(FileFormatError, match=r"\.bin or \.pcd"):
        read_scan_file(tmp_path / "scan.ply")
    with pytest.raises(FileFormatError, match=r"unknown \.bin format 'ouster'"):
        read_scan_file(tmp_path / "missing.bin", bin_format="ouster")
    (tmp_path / "kitti.pcd").write_bytes(np.zeros(64, "<f4").tobytes())
    with pytest.raises(FileFormatError, match="no DATA line"):
        read_pcd(tmp_path / "kitti.pcd")
    assert len(read_nclt_bin(tmp_path / "kitti.pcd")) == 32  # 256 bytes of zeros is a valid NCLT file of 32 points


def test_kitti_object_calibration_projects_lidar_points_into_the_image(real_data: Path) -> None:
    for frame in ("000000", "000001", "000002"):
        calib = read_kitti_calib(real_data / "kitti_object" / "calib" / f"{frame}.txt")
        assert {name: m.shape for name, m in calib.items()} == {
            "P0": (3, 4), "P1": (3, 4), "P2": (3, 4), "P3": (3, 4), "R0_rect": (3, 3), "Tr_velo_to_cam": (3, 4),
            "Tr_imu_to_velo": (3, 4)}
        K, T = kitti_camera(calib)
        rectified = np.eye(4)
        rectified[:3, :3] = calib["R0_rect"]
        np.testing.assert_allclose(K @ T[:3], calib["P2"] @ rectified @ np.vstack([calib["Tr_velo_to_cam"], [0, 0, 0, 1]]),
                                   atol=1e-9)
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5)

        points = read_kitti_bin(real_data / "kitti_object" / "velodyne" / f"{frame}.bin").points
        width, height = PilImage.open(real_data / "kitti_object" / "image_2" / f"{frame}.png").size
        camera = T[:3, :3] @ points.T + T[:3, 3:]
        u, v = (K @ camera)[:2] / camera[2]
        in_image = (camera[2] > 1) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
        azimuth = np.degrees(np.arctan2(points[:, 1], points[:, 0]))
        elevation = np.degrees(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1])))
        ahead = (np.abs(azimuth) < 30) & (elevation > -8) & (elevation < 2) & (points[:, 0] > 5)
        assert in_image[ahead].all() and not in_image[points[:, 0] < 0].any()


def test_kitti_odometry_calibration_has_projections_and_no_lidar_transform(real_data: Path) -> None:
    calib = read_kitti_calib(real_data / "kitti_odometry" / "sequences" / "00" / "calib.txt")
    assert {name: m.shape for name, m in calib.items()} == {"P0": (3, 4), "P1": (3, 4), "P2": (3, 4), "P3": (3, 4)}
    assert calib["P0"][0, 0] == pytest.approx(718.856)
    with pytest.raises(FileFormatError, match="no 3x4 Tr_velo_to_cam"):
        kitti_camera(calib)


def test_kitti_poses_are_rigid_and_start_at_the_origin(real_data: Path) -> None:
    for path in sorted(real_data.glob("kitti_odometry/sequences/*/poses.txt")):
        poses = read_kitti_poses(path)
        assert poses.shape == (len(path.read_text().splitlines()), 4, 4)
        np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-5)
        rotations = poses[:, :3, :3]
        identities = np.broadcast_to(np.eye(3), rotations.shape)
        np.testing.assert_allclose(rotations @ rotations.transpose(0, 2, 1), identities, atol=1e-4)
        steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
        assert steps.max() < 3.0  # 10 Hz frames of a car


def test_malformed_calibration_and_poses_raise(tmp_path: Path) -> None:
    (tmp_path / "calib.txt").write_text("P0: 1 2 3\nP1 4 5 6\n")
    with pytest.raises(FileFormatError, match=r"calib.txt:2: expected 'NAME: numbers'"):
        read_kitti_calib(tmp_path / "calib.txt")
    (tmp_path / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(FileFormatError, match=r"poses\.txt: not a KITTI poses file"):
        read_kitti_poses(tmp_path / "poses.txt")
    (tmp_path / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(FileFormatError, match="rows have 11 values"):
        read_kitti_poses(tmp_path / "poses.txt")
