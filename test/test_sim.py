"""The LiDAR simulator as a user sees it: scans with a real sensor's ring structure and ranges, images that match
the scans, drives whose revisits are where the trajectory puts them and look like the same place, drifting
odometry, determinism per seed, and a world that keeps the road clear."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from lpr_core.errors import ConfigError, FileFormatError
from lpr_core.evaluation import revisit_segments
from lpr_core.geometry import pose_yaw, wrap_angle
from lpr_core.sim import SENSOR_NAMES, SENSORS, SIM_PROTOCOL, Drive, Frame, SimConfig, get_sensor, simulate_drive
from lpr_core.sim.materials import Material


def world_points(drive: Drive, frame: Frame) -> np.ndarray:
    """A scan in the world frame, each point moved by the pose at its own time (undoing the motion distortion)."""
    poses = drive.poses_at(frame.index + frame.scan.time.astype(np.float64) / drive.sensor.sweep_s)
    return np.einsum("nij,nj->ni", poses[:, :3, :3], frame.scan.points.astype(np.float64)) + poses[:, :3, 3]


def placed_at(pose: np.ndarray, frame: Frame) -> np.ndarray:
    """A scan's sensor-frame points put down at another pose (no per-point motion)."""
    return frame.scan.points.astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]


def above_ground(drive: Drive, points: np.ndarray, height_m: float = 0.5) -> np.ndarray:
    return points[points[:, 2] - drive.world.terrain.height(points[:, 0], points[:, 1]) > height_m]


def overlap(a: np.ndarray, b: np.ndarray, radius_m: float = 0.3) -> float:
    """Fraction of the points of a within radius_m of some point of b."""
    return float((cKDTree(b).query(a, distance_upper_bound=radius_m)[0] < radius_m).mean())


def nearest_older(drive: Drive, j: int) -> int:
    """The scan older than the exclusion window nearest to scan j (its ground-truth match)."""
    pos = drive.gt_poses[:, :3, 3]
    older = np.flatnonzero(drive.stamps_ns < drive.stamps_ns[j] - SIM_PROTOCOL.exclusion_window_s * 1e9)
    return int(older[np.argmin(np.linalg.norm(pos[older] - pos[j], axis=1))])


@pytest.fixture(scope="module")
def hdl64() -> Drive:
    return simulate_drive(SimConfig(seed=3, scans=4, sensor="hdl64", camera=True))


@pytest.fixture(scope="module")
def loop() -> Drive:
    """Laps around a block, 1.5 m between scans so that 200 scans close the loop."""
    return simulate_drive(SimConfig(seed=5, scans=200, sensor="vlp16", camera=False, scan_spacing_m=1.5))


def test_hdl64_scan_has_kitti_like_point_count_ranges_and_fields(hdl64: Drive) -> None:
    frame = hdl64.frame(0)
    scan = frame.scan
    sensor = get_sensor("hdl64")
    rays = sensor.beams * sensor.columns
    assert sensor.columns == 2083 and sensor.beams == 64
    assert 105_000 < len(scan) < rays  # a KITTI HDL-64 street scan has ~120k returns of ~133k rays
    r = np.linalg.norm(scan.points, axis=1)
    assert r.max() <= sensor.max_range_m and r.min() >= sensor.min_range_m
    assert 4.0 < np.median(r) < 25.0 and np.mean(r < 40.0) > 0.85
    assert scan.points.dtype == np.float32 and scan.ring.dtype == np.uint16 and scan.time.dtype == np.float32
    assert scan.frame_id == "velodyne"
    assert scan.intensity.min() >= 0.0 and scan.intensity.max() <= 255.0
    road, paint = frame.material == Material.ASPHALT, frame.material == Material.LANE_PAINT
    assert paint.any() and np.median(scan.intensity[paint]) > 1.5 * np.median(scan.intensity[road])  # markings shine


@pytest.mark.parametrize("name", ["vlp16", "hdl64", "os128"])
def test_each_ring_lies_on_its_beam_elevation(name: str) -> None:
    drive = simulate_drive(SimConfig(seed=1, scans=2, sensor=name, camera=False))
    scan = drive.frame(1).scan
    sensor = drive.sensor
    assert set(np.unique(scan.ring)) == set(range(sensor.beams))
    elevation = np.degrees(np.arcsin(scan.points[:, 2] / np.linalg.norm(scan.points, axis=1)))
    assert np.abs(elevation - sensor.elevations_deg[scan.ring]).max() < 0.01
    assert np.ptp(sensor.elevations_deg) == pytest.approx({"vlp16": 30.0, "hdl64": 26.9, "os128": 45.0}[name])


def test_point_times_follow_the_clockwise_spin_from_behind(hdl64: Drive) -> None:
    scan = hdl64.frame(1).scan
    assert scan.time.min() >= 0.0 and scan.time.max() < hdl64.sensor.sweep_s
    azimuth = np.degrees(np.arctan2(scan.points[:, 1], scan.points[:, 0]))
    left, front, right = (np.abs(azimuth - a) < 5 for a in (90.0, 0.0, -90.0))
    assert np.median(scan.time[left]) < np.median(scan.time[front]) < np.median(scan.time[right])
    assert np.median(scan.time[front]) == pytest.approx(0.05, abs=0.003)


def test_scanner_rides_1_73_m_above_the_road(hdl64: Drive) -> None:
    frame = hdl64.frame(0)
    near_road = (frame.material == Material.ASPHALT) & (np.linalg.norm(frame.scan.points[:, :2], axis=1) < 8.0)
    assert np.median(frame.scan.points[near_road, 2]) == pytest.approx(-1.73, abs=0.1)


def test_same_seed_gives_identical_frames_whatever_was_rendered_before() -> None:
    config = SimConfig(seed=11, scans=5, sensor="vlp16", camera=True)
    a, b = simulate_drive(config), simulate_drive(config)
    a.frame(0)
    fa, fb = a.frame(3), b.frame(3)
    for field in ("points", "intensity", "ring", "time"):
        assert np.array_equal(getattr(fa.scan, field), getattr(fb.scan, field))
    assert np.array_equal(fa.scan.camera.image, fb.scan.camera.image)
    assert np.array_equal(a.gt_poses, b.gt_poses) and np.array_equal(a.odom_poses, b.odom_poses)


def test_different_seeds_build_different_streets() -> None:
    drives = [simulate_drive(SimConfig(seed=seed, scans=1, sensor="vlp16", camera=False)) for seed in (21, 22)]
    scans = [above_ground(d, placed_at(d.gt_poses[0], d.frame(0))) for d in drives]
    same_place_other_seed = placed_at(drives[0].gt_poses[0], drives[1].frame(0))
    assert overlap(scans[0], above_ground(drives[0], same_place_other_seed)) < 0.2


def test_loop_revisits_its_start(loop: Drive) -> None:
    mask = loop.revisits()
    segments = revisit_segments(mask)
    assert segments and segments[-1][1] == len(loop) - 1  # the drive ends on the streets it began on
    first = segments[0][0]
    assert nearest_older(loop, first) < 20  # the first revisit returns to where the drive started
    pos = loop.gt_poses[:, :3, 3]
    assert np.linalg.norm(pos[first] - pos[nearest_older(loop, first)]) < SIM_PROTOCOL.tp_radius_m
    yaw = np.array([pose_yaw(T) for T in loop.gt_poses])
    diffs = [abs(wrap_angle(yaw[j] - yaw[nearest_older(loop, j)])) for j in np.flatnonzero(mask)]
    assert np.degrees(np.median(diffs)) < 10.0  # same direction
    assert not np.any(mask[: int(SIM_PROTOCOL.exclusion_window_s / loop.sensor.sweep_s)])


def test_reverse_revisit_runs_the_opposite_heading() -> None:
    drive = simulate_drive(SimConfig(seed=5, scans=200, sensor="vlp16", camera=False, scan_spacing_m=1.5, trajectory="reverse"))
    mask = drive.revisits()
    assert mask.sum() > 20
    yaw = np.array([pose_yaw(T) for T in drive.gt_poses])
    diffs = np.degrees([abs(wrap_angle(yaw[j] - yaw[nearest_older(drive, j)])) for j in np.flatnonzero(mask)])
    assert np.min(diffs) > 150.0
    pos = drive.gt_poses[:, :3, 3]
    lateral = [np.linalg.norm(pos[j] - pos[nearest_older(drive, j)]) for j in np.flatnonzero(mask)]
    assert np.median(lateral) > 0.5  # the other lane: a revisit is not the same pose


def test_figure8_crosses_itself_at_right_angles() -> None:
    drive = simulate_drive(SimConfig(seed=2, scans=250, sensor="vlp16", camera=False, scan_spacing_m=1.7, trajectory="figure8"))
    mask = drive.revisits()
    assert mask.any()
    yaw = np.array([pose_yaw(T) for T in drive.gt_poses])
    j = int(np.flatnonzero(mask)[0])
    assert np.degrees(abs(wrap_angle(yaw[j] - yaw[nearest_older(drive, j)]))) == pytest.approx(90.0, abs=15.0)


def test_a_revisit_sees_the_same_place_and_another_street_does_not(loop: Drive) -> None:
    revisits = np.flatnonzero(loop.revisits())
    j = int(revisits[len(revisits) // 2])
    i = nearest_older(loop, j)
    far = int(np.argmax(np.linalg.norm(loop.gt_poses[:j, :3, 3] - loop.gt_poses[j, :3, 3], axis=1)))
    fi, fj, ffar = loop.frame(i), loop.frame(j), loop.frame(far)
    revisit = above_ground(loop, world_points(loop, fj))
    assert overlap(revisit, above_ground(loop, world_points(loop, fi))) > 0.6
    assert overlap(revisit, above_ground(loop, placed_at(loop.gt_poses[j], ffar))) < 0.2
    # The points' time field and the poses undo the motion distortion: without it the scans agree less.
    assert overlap(revisit, above_ground(loop, placed_at(loop.gt_poses[i], fi))) < overlap(
        revisit, above_ground(loop, world_points(loop, fi)))


def test_camera_image_shows_the_scene_and_lidar_points_project_onto_matching_surfaces(hdl64: Drive) -> None:
    frame = hdl64.frame(2)
    cam = frame.scan.camera
    assert cam is not None and cam.image.shape == (375, 1242, 3) and cam.image.dtype == np.uint8
    assert cam.stamp_ns == frame.scan.stamp_ns
    assert cam.K[0, 0] == pytest.approx(718.856) and np.all(cam.D == 0)
    assert cam.image.std() > 20.0
    assert cam.image[:20].mean(axis=(0, 1))[2] > cam.image[-20:].mean(axis=(0, 1))[2]  # sky above, road below
    p = np.c_[frame.scan.points, np.ones(len(frame.scan))] @ cam.T_cam_lidar.T
    ahead = p[:, 2] > 2.0
    uv = p[ahead, :3] @ cam.K.T
    uv = np.round(uv[:, :2] / uv[:, 2:3] - 0.5).astype(int)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
    rgb = cam.image[uv[inside, 1], uv[inside, 0]].astype(float)
    material = frame.material[ahead][inside]
    road, sidewalk = rgb[material == Material.ASPHALT], rgb[material == Material.CONCRETE]
    assert len(road) > 1000 and len(sidewalk) > 100
    assert np.median(road.mean(axis=1)) < 110 and np.median(np.ptp(road, axis=1)) < 20  # dark grey asphalt
    assert np.median(sidewalk.mean(axis=1)) > np.median(road.mean(axis=1)) + 30  # under light concrete


def test_odometry_drifts_a_few_percent_but_stays_near_ground_truth(loop: Drive) -> None:
    assert np.allclose(loop.odom_poses[0], loop.gt_poses[0])
    error = np.linalg.norm(loop.odom_poses[:, :3, 3] - loop.gt_poses[:, :3, 3], axis=1)
    assert 0.003 * loop.path_length_m < error.max() < 0.06 * loop.path_length_m
    odom_length = np.linalg.norm(np.diff(loop.odom_poses[:, :3, 3], axis=0), axis=1).sum()
    assert 0.005 < abs(odom_length / loop.path_length_m - 1.0) < 0.04  # a wheel-odometry scale error


def clear_corridor(drive: Drive) -> bool:
    """Cast car-sized ray bundles (0.9 m either side, 0.4 and 1.4 m up) from each scan position to the next."""
    xy = drive.gt_poses[:, :2, 3]
    step = np.diff(xy, axis=0)
    length = np.linalg.norm(step, axis=1)
    ahead = step / length[:, None]
    side = np.c_[-ahead[:, 1], ahead[:, 0]]
    for lateral in (-0.9, 0.0, 0.9):
        for height in (0.4, 1.4):
            start = xy[:-1] + lateral * side
            z = drive.world.terrain.height(start[:, 0], start[:, 1]) + height
            hits = drive.world.cast(np.c_[start, z], np.c_[ahead, np.zeros(len(ahead))])
            if np.any(hits.distance < length):
                return False
    return True


def test_parked_cars_and_everything_else_stay_off_the_driven_lane(loop: Drive) -> None:
    assert clear_corridor(loop)


def test_kitti_path_drive_follows_the_real_path_and_keeps_the_road_clear(real_data: Path) -> None:
    poses_txt = real_data / "kitti_odometry" / "sequences" / "00" / "poses.txt"
    drive = simulate_drive(SimConfig(seed=0, scans=150, sensor="vlp16", camera=False, scan_spacing_m=2.0,
                                     trajectory=f"kitti:{poses_txt}"))
    kitti = np.loadtxt(poses_txt)[:, [11, 3]] * [1.0, -1.0]  # camera z forward -> x, camera x right -> -y
    assert np.max(cKDTree(kitti).query(drive.gt_poses[:, :2, 3])[0]) < 1.0
    assert drive.path_length_m == pytest.approx(150 * 2.0, rel=0.1)
    assert clear_corridor(drive)
    assert len(drive.frame(0).scan) > 10_000


@pytest.mark.parametrize(("change", "message"), [
    ({"sensor": "hdl32"}, "unknown sensor"),
    ({"trajectory": "spiral"}, "unknown trajectory"),
    ({"trajectory": "kitti:/nonexistent/poses.txt"}, "no KITTI poses file"),
    ({"scans": 0}, "scans must be at least 1"),
])
def test_bad_configuration_is_refused_with_its_reason(change: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        simulate_drive(SimConfig(**change))


def test_a_kitti_path_file_that_is_not_poses_is_refused(tmp_path: Path) -> None:
    bad = tmp_path / "poses.txt"
    bad.write_text("1 2 3\n4 5 6\n")
    with pytest.raises(FileFormatError, match="12"):
        simulate_drive(SimConfig(trajectory=f"kitti:{bad}"))


def test_every_sensor_the_cli_offers_has_a_model() -> None:
    assert set(SENSOR_NAMES) == set(SENSORS)
