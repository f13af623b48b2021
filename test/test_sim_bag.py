"""`lpr sim` as a user runs it: the bag it writes reads back through rosbags and the message adapters, matches the
Python API's drive and the ground-truth TUM file, and an existing bag is never overwritten."""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from lpr_core.geometry import read_tum
from lpr_core.sim import START_STAMP_NS, SimConfig, simulate_drive
from lpr_ros.cli import main
from msg_adapters.image import camera_info_to_intrinsics, image_to_rgb
from msg_adapters.odometry import odometry_to_pose
from msg_adapters.pointcloud2 import pointcloud2_to_scan

SCANS = 6


def read_bag(bag: Path) -> dict[str, list[object]]:
    """Every message of the bag, decoded by the adapters, per topic in stamp order."""
    decode = {"/points": pointcloud2_to_scan, "/image": image_to_rgb, "/camera_info": camera_info_to_intrinsics,
              "/odom": odometry_to_pose}
    out: dict[str, list[object]] = {}
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            out.setdefault(conn.topic, []).append((msg, decode[conn.topic](msg)))
    return out


@pytest.fixture(scope="module")
def sqlite_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("sim") / "drive"
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        rc = main(["sim", str(out), "--seed", "4", "--scans", str(SCANS), "--sensor", "vlp16"])
    assert rc == 0
    return out, stdout.getvalue()


def test_bag_holds_points_images_camera_info_and_odometry_at_the_scan_stamps(sqlite_run: tuple[Path, str]) -> None:
    out, _ = sqlite_run
    topics = read_bag(out / "bag")
    assert sorted(topics) == ["/camera_info", "/image", "/odom", "/points"]
    assert all(len(messages) == SCANS for messages in topics.values())
    stamps = [scan.stamp_ns for _, scan in topics["/points"]]
    assert stamps == [START_STAMP_NS + k * 100_000_000 for k in range(SCANS)]
    for (_, scan), (image_msg, rgb), (_, intr), (odom_msg, (odom_stamp, pose)) in zip(
            topics["/points"], topics["/image"], topics["/camera_info"], topics["/odom"], strict=True):
        assert scan.frame_id == "velodyne" and scan.ring is not None and scan.time is not None
        assert set(np.unique(scan.ring)) == set(range(16)) and 10_000 < len(scan) < 16 * 1800
        assert image_msg.encoding == "rgb8" and rgb.shape == (375, 1242, 3) and rgb.std() > 20.0
        assert image_msg.header.stamp.sec == scan.stamp_ns // 1_000_000_000
        assert intr.width == 1242 and intr.height == 375 and intr.K[0, 0] == pytest.approx(718.856)
        assert odom_stamp == scan.stamp_ns and odom_msg.header.frame_id == "odom" and odom_msg.child_frame_id == "velodyne"
        assert 5.0 < odom_msg.twist.twist.linear.x < 12.0  # ~10 m/s along the LiDAR's x
        assert np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-6)


def test_bag_and_ground_truth_match_the_python_api_drive(sqlite_run: tuple[Path, str]) -> None:
    out, _ = sqlite_run
    drive = simulate_drive(SimConfig(seed=4, scans=SCANS, sensor="vlp16"))
    topics = read_bag(out / "bag")
    stamps, poses = read_tum(out / "poses.tum")
    np.testing.assert_array_equal(stamps, drive.stamps_ns)  # TUM stamps are the header stamps, to the nanosecond
    assert np.allclose(poses, drive.gt_poses, atol=1e-6)
    last = drive.frame(SCANS - 1)
    bag_scan = topics["/points"][-1][1]
    for field in ("points", "intensity", "ring", "time"):
        assert np.array_equal(getattr(bag_scan, field), getattr(last.scan, field))
    assert np.array_equal(topics["/image"][-1][1], last.scan.camera.image)
    assert np.allclose(topics["/odom"][-1][1][1], drive.odom_poses[-1], atol=1e-6)


def test_summary_names_the_drive_and_what_was_written(sqlite_run: tuple[Path, str]) -> None:
    out, text = sqlite_run
    assert f"{SCANS} vlp16 scans" in text and "revisit frames" in text and str(out / "bag") in text and "scans/s" in text


def test_mcap_bag_without_camera_has_points_and_odometry_only(tmp_path: Path) -> None:
    assert main(["sim", str(tmp_path), "--scans", "3", "--sensor", "os128", "--storage", "mcap", "--no-camera",
                 "--trajectory", "reverse"]) == 0
    assert (tmp_path / "bag" / "bag.mcap").is_file()
    topics = read_bag(tmp_path / "bag")
    assert sorted(topics) == ["/odom", "/points"]
    scan = topics["/points"][0][1]
    assert scan.frame_id == "os_sensor" and int(scan.ring.max()) == 127


def test_an_existing_bag_is_never_overwritten(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "bag").mkdir()
    keep = tmp_path / "bag" / "metadata.yaml"
    keep.write_text("someone else's bag\n")
    assert main(["sim", str(tmp_path), "--scans", "2", "--sensor", "vlp16", "--no-camera"]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err
    assert keep.read_text() == "someone else's bag\n"
    assert sorted(p.name for p in (tmp_path / "bag").iterdir()) == ["metadata.yaml"]
    assert not (tmp_path / "poses.tum").exists()


def test_an_empty_bag_directory_is_filled(tmp_path: Path) -> None:
    (tmp_path / "bag").mkdir()
    assert main(["sim", str(tmp_path), "--scans", "2", "--sensor", "vlp16", "--no-camera"]) == 0
    assert len(read_bag(tmp_path / "bag")["/points"]) == 2


def rotation(axis: str, angle: float) -> np.ndarray:
    """The right-handed rotation by angle (radians) about x, y or z."""
    c, s = np.cos(angle), np.sin(angle)
    return {"x": np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]),
            "y": np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]),
            "z": np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])}[axis]


def test_params_file_carries_the_camera_extrinsic_that_composes_to_the_scans_calibration(sqlite_run: tuple[Path, str]) -> None:
    from lpr_core.config import read_params_file

    out, text = sqlite_run
    params = read_params_file(out / "params.yaml")
    assert str(out / "params.yaml") in text
    x, y, z, roll, pitch, yaw = params["camera_extrinsic"]
    # static_transform_publisher --x --y --z --roll --pitch --yaw: fixed axes, R = Rz(yaw) Ry(pitch) Rx(roll)
    pose = np.eye(4)
    pose[:3, :3] = rotation("z", yaw) @ rotation("y", pitch) @ rotation("x", roll)
    pose[:3, 3] = x, y, z
    camera = simulate_drive(SimConfig(seed=4, scans=1, sensor="vlp16")).frame(0).scan.camera
    np.testing.assert_allclose(np.linalg.inv(pose), camera.T_cam_lidar, atol=1e-9)
    np.testing.assert_allclose(pose[:3, 2], [1.0, 0.0, 0.0], atol=1e-9)  # the optical axis is the LiDAR's +x
    assert params["exclusion_window_s"] == 10.0  # a 0.6 s drive: the node's 30 s default window would find nothing


def test_a_second_session_starts_at_the_given_stamp(tmp_path: Path) -> None:
    assert main(["sim", str(tmp_path), "--scans", "3", "--sensor", "vlp16", "--no-camera", "--start-stamp",
                 "1700000900.25"]) == 0
    stamps = [scan.stamp_ns for _, scan in read_bag(tmp_path / "bag")["/points"]]
    assert stamps == [1_700_000_900_250_000_000 + k * 100_000_000 for k in range(3)]
    tum_stamps, _ = read_tum(tmp_path / "poses.tum")
    assert list(tum_stamps) == stamps
    assert "camera_extrinsic" not in (tmp_path / "params.yaml").read_text()  # no camera, no extrinsic


@pytest.mark.parametrize("value", ["-5", "soon"])
def test_a_bad_start_stamp_is_refused(tmp_path: Path, value: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", str(tmp_path), "--scans", "2", "--no-camera", "--start-stamp", value]) == 2
    assert "--start-stamp" in capsys.readouterr().err and not (tmp_path / "bag").exists()


def test_report_prints_the_realism_table_and_draws_the_scans(real_data: Path, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "--report", str(tmp_path / "report"), "--report-scans", "2", "--scans", "40"]) == 0
    text = capsys.readouterr().out
    assert "| statistic |" in text and "Scan Context bin occupancy" in text and "intensity p10 / p50 / p90" in text
    assert "KITTI" in text and (tmp_path / "report" / "realism.md").read_text().startswith("# Simulator realism")
    assert (tmp_path / "report" / "realism.png").read_bytes()[:4] == b"\x89PNG"
    assert not (tmp_path / "report" / "bag").exists()


def test_out_dir_is_required_without_report(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "--scans", "2"]) == 2
    assert "OUT_DIR is required" in capsys.readouterr().err
