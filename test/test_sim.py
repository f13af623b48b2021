"""The LiDAR simulator as a user sees it: scans with a real sensor's ring structure and ranges, images that match
the scans, drives whose revisits are where the trajectory puts them and look like the same place, drifting
odometry, determinism per seed, a world that keeps the road clear, curved streets, sessions, randomisation,
traffic, intensity, and realism statistics that approach the real scans'."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from lpr_core.errors import ConfigError, FileFormatError
from lpr_core.evaluation import LoopProtocol, revisit_segments
from lpr_core.geometry import pose_yaw, wrap_angle
from lpr_core.sim import (
    RANDOM_RANGES,
    SENSOR_NAMES,
    SENSORS,
    SIM_PROTOCOL,
    START_STAMP_NS,
    Drive,
    Frame,
    SimConfig,
    get_sensor,
    simulate_drive,
)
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
    return simulate_drive(SimConfig(seed=5, scans=200, sensor="vlp16", camera=False, scan_spacing_m=1.5, trajectory="loop"))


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


def test_figure8_crosses_itself_across_the_street_it_drove() -> None:
    drive = simulate_drive(SimConfig(seed=2, scans=250, sensor="vlp16", camera=False, scan_spacing_m=1.7, trajectory="figure8"))
    mask = drive.revisits()
    assert mask.any()
    yaw = np.array([pose_yaw(T) for T in drive.gt_poses])
    j = int(np.flatnonzero(mask)[0])
    crossing = np.degrees(abs(wrap_angle(yaw[j] - yaw[nearest_older(drive, j)])))
    assert 45.0 < crossing < 135.0  # across, at the junction's angle (streets meet at 55-125 degrees)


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
    road, sidewalk, leaves = (rgb[material == m] for m in (Material.ASPHALT, Material.CONCRETE, Material.FOLIAGE))
    assert len(road) > 1000 and len(sidewalk) > 100 and len(leaves) > 100
    assert np.median(road.mean(axis=1)) < 110 and np.median(np.ptp(road, axis=1)) < 20  # dark grey asphalt
    assert np.median(sidewalk.mean(axis=1)) > np.median(road.mean(axis=1)) + 8  # lighter concrete (trees shade it)
    assert np.median(leaves[:, 1] - leaves[:, 0]) > 8 > abs(np.median(road[:, 1] - road[:, 0]))  # green crowns, grey road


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


# --- the default drive ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tour() -> Drive:
    """The default drive's route and world (VLP-16 without camera: the route does not depend on the sensor)."""
    return simulate_drive(SimConfig(sensor="vlp16", camera=False))


def test_default_drive_revisits_three_times_after_the_node_window_once_in_reverse(tour: Drive) -> None:
    from lpr_ros.commands.sim import suggested_window

    assert SimConfig().trajectory == "tour" and tour.duration_s >= 60.0
    node_window = LoopProtocol(exclusion_window_s=30.0)
    mask = tour.revisits(node_window)
    segments = [(a, b) for a, b in revisit_segments(mask) if b - a >= 10]
    assert len(segments) >= 3, segments
    pos, yaw = tour.gt_poses[:, :3, 3], np.array([pose_yaw(T) for T in tour.gt_poses])
    headings = []
    for a, b in segments:
        j = (a + b) // 2
        older = np.flatnonzero(tour.stamps_ns < tour.stamps_ns[j] - 30e9)
        i = older[np.argmin(np.linalg.norm(pos[older] - pos[j], axis=1))]
        assert np.linalg.norm(pos[i] - pos[j]) < 3.0 and (tour.stamps_ns[j] - tour.stamps_ns[i]) * 1e-9 > 30.0
        headings.append(np.degrees(abs(wrap_angle(yaw[j] - yaw[i]))))
    assert sum(h > 150.0 for h in headings) == 1, headings  # one revisit the other way round
    assert sum(h < 30.0 for h in headings) >= 2, headings
    assert suggested_window(tour) is None  # the node's default window suits it: params.yaml sets none


def test_streets_curve_and_meet_off_the_right_angle(tour: Drive) -> None:
    from lpr_core.sim.roads import GridRoads

    roads = tour.world.roads
    assert isinstance(roads, GridRoads)
    c = len(roads.x_lines) // 2
    angles, sags = [], []
    for i in range(c - 3, c + 4):
        for j in range(c - 3, c + 4):
            ax = roads.junctions[i, j + 1] - roads.junctions[i, j]
            ay = roads.junctions[i + 1, j] - roads.junctions[i, j]
            angles.append(np.degrees(np.arccos(ax @ ay / np.linalg.norm(ax) / np.linalg.norm(ay))))
            for edge in (roads.edge((i, j), (i, j + 1)), roads.edge((i, j), (i + 1, j))):
                chord = (edge[-1] - edge[0]) / np.linalg.norm(edge[-1] - edge[0])
                off = edge - edge[0]
                sags.append(np.max(np.abs(chord[0] * off[:, 1] - chord[1] * off[:, 0])))  # bow of a street off its chord
    assert max(abs(a - 90.0) for a in angles) > 10.0 and max(sags) > 1.5
    # a street's clearance agrees with a brute-force distance to its densely sampled centreline
    points = np.random.default_rng(0).uniform(-150, 150, size=(400, 2))
    dense, half = [], []
    for family, widths in ((0, roads.hw_x), (1, roads.hw_y)):
        for k in range(c - 5, c + 6):
            dense.append(roads.line_points(family, k, np.arange(-400.0, 400.0, 0.05)))
            half.append(np.full(len(dense[-1]), widths[k]))
    dense, half = np.concatenate(dense), np.concatenate(half)
    dist, idx = cKDTree(dense).query(points, k=2000)  # 100 m of street around each point: every street near it
    brute = (dist - half[idx]).min(axis=1)
    near = brute < 10.0
    assert np.allclose(roads.clearance(points[near])[0], brute[near], atol=0.05)


# --- sessions, pickling ------------------------------------------------------------------------------------------
def test_a_later_session_drives_the_same_world_with_its_own_noise() -> None:
    first = simulate_drive(SimConfig(seed=6, scans=30, sensor="vlp16", camera=False))
    later = simulate_drive(SimConfig(seed=6, scans=30, sensor="vlp16", camera=False, start_stamp_ns=1_700_000_900_500_000_000))
    assert later.stamps_ns[0] == 1_700_000_900_500_000_000 and np.all(np.diff(later.stamps_ns) == 100_000_000)
    assert first.stamps_ns[0] == START_STAMP_NS
    assert np.array_equal(first.world.mesh.vertices, later.world.mesh.vertices)  # the same streets
    assert np.max(np.linalg.norm(first.gt_poses[:, :2, 3] - later.gt_poses[:, :2, 3], axis=1)) < 3.0  # the same route
    a, b = first.frame(5).scan, later.frame(5).scan
    assert len(a) != len(b) or not np.array_equal(a.points, b.points)  # its own noise and wander


def test_a_drive_pickles_as_its_config_and_rebuilds_the_same_frames() -> None:
    import pickle

    drive = simulate_drive(SimConfig(seed=8, scans=3, sensor="vlp16", camera=False, randomize=True))
    blob = pickle.dumps(drive)
    assert len(blob) < 10_000  # the configuration, not the world
    again = pickle.loads(blob)
    assert again.config == drive.config and not again.config.randomize  # the drawn values travel
    assert np.array_equal(again.frame(2).scan.points, drive.frame(2).scan.points)
    world = pickle.loads(pickle.dumps(drive.world))
    assert np.array_equal(world.mesh.triangles, drive.world.mesh.triangles)


# --- randomisation -------------------------------------------------------------------------------------------------
def test_randomize_draws_every_listed_field_per_seed_within_its_range() -> None:
    a, b = SimConfig(seed=1, randomize=True).resolved(), SimConfig(seed=2, randomize=True).resolved()
    assert a == SimConfig(seed=1, randomize=True).resolved()
    assert SimConfig(seed=1).resolved() == SimConfig(seed=1)  # off by default: today's look
    for name, spec in RANDOM_RANGES.items():
        value = getattr(a, name)
        assert (value in spec) if name == "intensity_max" else (spec[0] <= value <= spec[1]), name
    assert sum(getattr(a, n) != getattr(b, n) for n in RANDOM_RANGES) >= len(RANDOM_RANGES) - 1


def asphalt_near(frame: Frame) -> np.ndarray:
    road = (frame.material == Material.ASPHALT) & (np.linalg.norm(frame.scan.points[:, :2], axis=1) < 8.0)
    return frame.scan.points[road].astype(np.float64)


@pytest.fixture(scope="module")
def street() -> Drive:
    """A short drive whose world the sensor-setting tests share (Drive.variant keeps world and route)."""
    return simulate_drive(SimConfig(seed=3, scans=2, sensor="hdl64", camera=False))


def test_mount_height_and_tilt_move_the_road_in_the_sensor_frame(street: Drive) -> None:
    high = street.variant(mount_height_m=2.0).frame(0)
    assert np.median(asphalt_near(high)[:, 2]) == pytest.approx(-2.0, abs=0.1)
    tilted = asphalt_near(street.variant(mount_pitch_deg=4.0).frame(0))
    level = asphalt_near(street.frame(0))

    def road_pitch(p: np.ndarray) -> float:  # slope of z along x of a plane fitted to the road points
        coef, *_ = np.linalg.lstsq(np.c_[p[:, :2], np.ones(len(p))], p[:, 2], rcond=None)
        return float(np.degrees(np.arctan(coef[0])))

    assert road_pitch(tilted) - road_pitch(level) == pytest.approx(4.0, abs=1.0)  # +pitch is nose down: the road ahead rises


def test_dropout_noise_and_intensity_settings_change_what_they_should(street: Drive) -> None:
    street = street.variant(sensor="vlp16")
    plain = street.frame(1)
    lossy = street.variant(dropout=0.5).frame(1)
    assert 0.4 < len(lossy.scan) / len(plain.scan) < 0.6
    noisy = street.variant(range_noise_scale=10.0).frame(1)

    def road_roughness(frame: Frame) -> float:
        p = asphalt_near(frame)
        coef, *_ = np.linalg.lstsq(np.c_[p[:, :2], np.ones(len(p))], p[:, 2], rcond=None)
        return float(np.std(p[:, 2] - np.c_[p[:, :2], np.ones(len(p))] @ coef))

    assert road_roughness(noisy) > 2.0 * road_roughness(plain)
    unit = street.variant(intensity_max=1.0).frame(1).scan.intensity
    assert unit.max() <= 1.0 and np.allclose(unit * 255.0, plain.scan.intensity, atol=1e-3)  # the same reading, rescaled
    counts = street.variant(intensity_max=65535.0).frame(1).scan.intensity
    assert counts.max() > 255.0 and np.allclose(counts / 65535.0, unit, atol=1.0 / 255)
    dim = street.variant(intensity_gain=0.5).frame(1).scan.intensity
    assert np.median(dim[dim > 0]) < 0.7 * np.median(plain.scan.intensity[plain.scan.intensity > 0])
    with pytest.raises(ConfigError, match="cannot change seed"):
        street.variant(seed=4)


def test_parked_car_and_vegetation_density_fill_the_streets() -> None:
    def triangles(drive: Drive, material: Material) -> int:
        return int((drive.world.mesh.material == material).sum())

    base = dict(seed=9, scans=50, sensor="vlp16", camera=False)
    none, normal, dense = (simulate_drive(SimConfig(**base, parked_car_density=d, vegetation_density=d)) for d in (0.0, 1.0, 2.0))
    assert triangles(none, Material.CAR_PAINT) == 0 < triangles(normal, Material.CAR_PAINT) < triangles(dense, Material.CAR_PAINT)
    assert triangles(none, Material.BARK) == 0  # no trees (hedges stay: they are lot fronts)
    assert triangles(none, Material.FOLIAGE) < triangles(normal, Material.FOLIAGE) < triangles(dense, Material.FOLIAGE)


def test_moving_cars_drive_the_streets_and_show_in_the_scans() -> None:
    base = dict(seed=4, scans=40, sensor="vlp16", camera=False)
    static, busy = simulate_drive(SimConfig(**base)), simulate_drive(SimConfig(**base, moving_cars=40))
    assert static.traffic is None and len(busy.traffic) == 40
    assert np.array_equal(static.world.mesh.vertices, busy.world.mesh.vertices)  # traffic is not part of the world
    a, b = busy.traffic.overlay(0.0).mesh.vertices, busy.traffic.overlay(1.0).mesh.vertices
    assert len(a) == len(b) and 4.0 < np.median(np.linalg.norm(a - b, axis=1)) < 13.0  # 5-12 m/s
    ego = busy.gt_poses[0, :2, 3]
    near = busy.traffic.overlay(0.0, ego).mesh.vertices
    assert len(near) == 0 or np.min(np.linalg.norm(near[:, :2] - ego, axis=1)) > 3.0  # none drives through the sensor
    seen = 0
    for i in (0, 20, 39):
        p, q = busy.frame(i), static.frame(i)
        seen += int(((p.material == Material.CAR_PAINT).sum() - (q.material == Material.CAR_PAINT).sum()) > 20)
    assert seen >= 1


# --- intensity and realism -----------------------------------------------------------------------------------------
def test_intensity_falls_with_range_and_weak_far_returns_read_zero(hdl64: Drive) -> None:
    frames = [hdl64.frame(i) for i in range(2)]
    intensity = np.concatenate([f.scan.intensity for f in frames])
    r = np.concatenate([np.linalg.norm(f.scan.points, axis=1) for f in frames])
    material = np.concatenate([f.material for f in frames])
    road = material == Material.ASPHALT
    near, far = road & (r < 10.0) & (intensity > 0), road & (r > 25.0) & (intensity > 0)
    assert np.median(intensity[far]) < np.median(intensity[near])
    assert (intensity[r < 10.0] == 0).mean() < 0.06 < (intensity[r > 40.0] == 0).mean()
    glass, sign = material == Material.GLASS, material == Material.SIGN
    assert np.median(intensity[glass]) < np.median(intensity[road])
    if sign.sum() > 5:
        assert np.median(intensity[sign]) > np.median(intensity[road])


def test_report_measures_sim_and_real_scans_and_the_gap_closes(real_data: Path, tmp_path: Path) -> None:
    from lpr_core.sim.report import realism_report, simulated_set

    sim = simulated_set(SimConfig(scans=120, camera=False), 3, "sim")
    report = realism_report([sim], real_data, tmp_path)
    assert report.markdown_path.read_text().count("|") > 40 and report.png_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| ground share (z < -1.4 m) |" in report.table and "KITTI" in report.table and "MulRan" in report.table
    sim_stats, kitti = report.stats[0], next(s for s in report.stats if "KITTI" in s.name)
    assert kitti.ground_share == pytest.approx(0.63, abs=0.01) and kitti.sc_occupancy == pytest.approx(0.51, abs=0.01)
    # before the realism work: ground share 0.78, occupancy 0.58, intensity 38/49/102 against KITTI's 0.63, 0.51, 23/77/112
    assert sim_stats.ground_share < 0.74
    assert abs(sim_stats.intensity_pct[1] - kitti.intensity_pct[1]) < 12 and sim_stats.intensity_zero_share > 0.02
    assert sim_stats.intensity_pct[0] < 35  # KITTI's dark tail (dark cars, glass, far returns)
