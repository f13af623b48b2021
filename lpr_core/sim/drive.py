"""A simulated drive: world + trajectory + sensors (+ traffic), frame by frame, deterministic for a config.

    drive = simulate_drive(SimConfig(seed=3, scans=300, sensor="hdl64", trajectory="loop"))
    for frame in drive:          # rendered lazily; drive.frame(i) renders one on its own
        frame.scan, frame.gt_pose, frame.odom_pose

Stamps start at config.start_stamp_ns (default START_STAMP_NS) and follow the sensor rate (0.1 s); scans lie
scan_spacing_m apart on average (1 m: 10 m/s, KITTI's pace), closer in turns. Poses are the LiDAR's, in the world
frame (x east, y north, z up), tilted by the mount; the odometry frame coincides with it at the first scan and then
drifts (a scale error and a yaw-rate bias). The seed fixes the world and the route; the start stamp names the
session (sensor noise, lane wander, odometry drift and traffic), so a second session of the same seed starting
later drives the same streets as a second recording would.

A Drive pickles as its configuration and is rebuilt (world included) where it is unpickled: training workers
get their own RaycastingScene.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation

from lpr_core.errors import ConfigError
from lpr_core.evaluation import LoopProtocol, revisit_mask
from lpr_core.scan import Scan
from lpr_core.sim.camera import CameraModel, render
from lpr_core.sim.config import START_STAMP_NS, SimConfig
from lpr_core.sim.lidar import LidarModel, SensorEffects, cast_sweep, get_sensor
from lpr_core.sim.roads import GridRoads, PathRoads
from lpr_core.sim.terrain import Terrain
from lpr_core.sim.traffic import Traffic
from lpr_core.sim.trajectory import (
    LANE_OFFSET_M,
    Trajectory,
    drive_along,
    grid_route,
    kitti_centreline,
    parse_trajectory,
    route_corridor,
)
from lpr_core.sim.world import Overlay, World, WorldSpec, build_world_from

__all__ = ["SENSOR_FIELDS", "SIM_PROTOCOL", "START_STAMP_NS", "Drive", "Frame", "SimConfig", "simulate_drive"]
# What Drive.variant may change: everything that is the sensor's, nothing that shapes the world or the route.
SENSOR_FIELDS = ("sensor", "camera", "camera_render_stride", "motion_distortion", "odom_scale_error", "odom_yaw_bias_deg_s",
                 "mount_height_m", "mount_roll_deg", "mount_pitch_deg", "dropout", "range_noise_scale", "intensity_gain",
                 "intensity_max")
# Short drives of a few hundred 0.1 s scans revisit within tens of seconds: ground-truth revisits count after 10 s
# (~100 m) here. The default tour's revisits come more than 30 s after the first pass (the node's default window).
SIM_PROTOCOL = LoopProtocol(exclusion_window_s=10.0)


@dataclass(frozen=True)
class Frame:
    index: int
    scan: Scan  # sensor frame; scan.camera holds the image when the camera is on
    gt_pose: np.ndarray  # 4x4 world <- LiDAR at the scan stamp
    odom_pose: np.ndarray  # 4x4 odom <- LiDAR at the scan stamp (drifting)
    material: np.ndarray  # per point, lpr_core.sim.materials.Material ids (ground-truth labels, not in the bag)


class Drive:
    """The world, trajectory and per-scan poses of one simulated drive; frames are rendered on demand."""

    def __init__(self, config: SimConfig, world: World, trajectory: Trajectory, traffic: Traffic | None = None) -> None:
        self.config = config
        self.world = world
        self.trajectory = trajectory
        self.traffic = traffic if traffic is not None and len(traffic) else None
        self.sensor: LidarModel = get_sensor(config.sensor)
        self.camera: CameraModel | None = CameraModel(render_stride=config.camera_render_stride) if config.camera else None
        self.effects = SensorEffects(config.mount_height_m, config.dropout, config.range_noise_scale,
                                     config.intensity_gain, config.intensity_max)
        self.mount = Rotation.from_euler("xyz", np.radians([config.mount_roll_deg, config.mount_pitch_deg, 0.0])).as_matrix()
        n = config.scans
        self.stamps_ns = config.start_stamp_ns + np.round(np.arange(n) * self.sensor.sweep_s * 1e9).astype(np.int64)
        self.gt_poses = self.poses_at(np.arange(n, dtype=np.float64))
        self.odom_poses = drift_odometry(self.gt_poses, self.sensor.sweep_s, config)

    def __reduce__(self) -> tuple:
        return simulate_drive, (self.config,)

    def variant(self, **changes: object) -> Drive:
        """The same world, route and traffic seen by another sensor setup (SENSOR_FIELDS only): a cheap way to vary
        the sensor, its mount, noise and intensity without building the world again."""
        unknown = sorted(set(changes) - set(SENSOR_FIELDS))
        if unknown:
            raise ConfigError(f"a variant keeps the world and route: it cannot change {', '.join(unknown)} "
                              f"(it can change {', '.join(SENSOR_FIELDS)})")
        config = replace(self.config, **changes)
        config.validate()
        return Drive(config, self.world, self.trajectory, self.traffic)

    def __len__(self) -> int:
        return self.config.scans

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self.frame(i)

    @property
    def duration_s(self) -> float:
        return len(self) * self.sensor.sweep_s

    @property
    def path_length_m(self) -> float:
        return float(np.linalg.norm(np.diff(self.gt_poses[:, :3, 3], axis=0), axis=1).sum())

    def revisits(self, protocol: LoopProtocol = SIM_PROTOCOL) -> np.ndarray:
        """Ground truth: True for each scan with an older scan (beyond the exclusion window) within tp_radius_m."""
        return revisit_mask(self.gt_poses[:, :3, 3], self.stamps_ns, protocol)

    def poses_at(self, index: np.ndarray) -> np.ndarray:
        """LiDAR poses (K x 4 x 4) at fractional scan indices: the vehicle follows the ground's slope, the LiDAR sits
        mount_height_m above the road on a mount tilted by mount_roll_deg / mount_pitch_deg."""
        t = self.trajectory
        k = np.arange(len(t.xy))
        x, y = np.interp(index, k, t.xy[:, 0]), np.interp(index, k, t.xy[:, 1])
        yaw = np.interp(index, k, t.yaw)
        gx, gy = self.world.terrain.gradient(x, y)
        pitch = -np.arctan(gx * np.cos(yaw) + gy * np.sin(yaw))
        roll = np.arctan(-gx * np.sin(yaw) + gy * np.cos(yaw))
        R = Rotation.from_euler("ZYX", np.column_stack([yaw, pitch, roll])).as_matrix()
        poses = np.tile(np.eye(4), (len(index), 1, 1))
        poses[:, :3, :3] = R @ self.mount
        ground = np.column_stack([x, y, self.world.terrain.height(x, y)])
        poses[:, :3, 3] = ground + R[:, :, 2] * self.config.mount_height_m
        return poses

    def overlay_at(self, i: float, time_s: float = 0.0) -> Overlay | None:
        """The moving cars time_s after scan i's stamp (None without traffic)."""
        if self.traffic is None:
            return None
        ego = self.poses_at(np.array([i + time_s / self.sensor.sweep_s]))[0, :2, 3]
        session_s = (self.stamps_ns[0] - START_STAMP_NS) * 1e-9 + i * self.sensor.sweep_s + time_s
        return self.traffic.overlay(session_s, ego)

    def frame(self, i: int) -> Frame:
        """Render scan i (and its image): same config and index, same frame, whatever was rendered before."""
        if not 0 <= i < len(self):
            raise IndexError(f"frame {i} outside a drive of {len(self)} scans")
        rng = np.random.default_rng([self.config.seed, 3, i, self.config.start_stamp_ns])
        sweep_s = self.sensor.sweep_s

        def poses_at(times_s: np.ndarray) -> np.ndarray:
            return self.poses_at(i + np.asarray(times_s) / sweep_s)

        overlay_at = None if self.traffic is None else (lambda t: self.overlay_at(i, t))
        stamp = int(self.stamps_ns[i])
        sweep = cast_sweep(self.world, self.sensor, poses_at, stamp, rng, self.config.motion_distortion, self.effects,
                           overlay_at)
        if self.camera is not None:
            # Like KITTI, the camera fires when the spinning LiDAR faces forward (mid-sweep); it carries the scan's stamp.
            t_capture = 0.5 * sweep_s if self.config.motion_distortion else 0.0
            capture = poses_at(np.array([t_capture]))[0]
            sweep.scan.camera = render(self.world, self.camera, capture, stamp, rng, self.overlay_at(i, t_capture))
        return Frame(i, sweep.scan, self.gt_poses[i].copy(), self.odom_poses[i].copy(), sweep.material)


def drift_odometry(gt_poses: np.ndarray, dt_s: float, config: SimConfig) -> np.ndarray:
    """Integrate each scan-to-scan motion with a scale error, a yaw-rate bias and white noise, from the first pose."""
    rng = np.random.default_rng([config.seed, 2, config.start_stamp_ns])
    scale = 1.0 + config.odom_scale_error * rng.choice([-1.0, 1.0]) * rng.uniform(0.7, 1.3)
    bias = np.radians(config.odom_yaw_bias_deg_s) * rng.choice([-1.0, 1.0]) * rng.uniform(0.7, 1.3)
    odom = np.empty_like(gt_poses)
    odom[0] = gt_poses[0]
    for k in range(1, len(gt_poses)):
        step = np.linalg.inv(gt_poses[k - 1]) @ gt_poses[k]
        noisy = step.copy()
        noisy[:3, 3] = step[:3, 3] * scale + rng.normal(0.0, 0.005, size=3)
        dyaw = bias * dt_s + rng.normal(0.0, 2e-4)
        noisy[:3, :3] = Rotation.from_euler("z", dyaw).as_matrix() @ step[:3, :3]
        odom[k] = odom[k - 1] @ noisy
    return odom


def simulate_drive(config: SimConfig) -> Drive:
    """Build the world, the trajectory and the traffic for a config (randomised fields drawn first); iterate the
    Drive for its frames."""
    config.validate()
    config = config.resolved()
    kind, poses_txt = parse_trajectory(config.trajectory)
    rng = np.random.default_rng([config.seed, 1])  # the route: the same for every session of a seed
    wander = np.random.default_rng([config.seed, 5, config.start_stamp_ns])  # lane wander and speed: per session
    length_m = config.scans * config.scan_spacing_m  # the route runs on beyond; the drive stops after `scans`
    if kind == "kitti":
        assert poses_txt is not None
        centreline, offset = kitti_centreline(poses_txt, length_m), 0.0
        roads = PathRoads(centreline[::5], half_width_m=float(rng.uniform(5.0, 6.5)), sidewalk_m=float(rng.uniform(2.0, 4.0)))
    else:
        roads = GridRoads.random(np.random.default_rng([config.seed, 0]))
        centreline, offset = grid_route(roads, kind, length_m, rng), LANE_OFFSET_M
    trajectory = drive_along(config.trajectory if kind == "kitti" else kind, centreline, config.scans,
                             config.scan_spacing_m, offset, wander)
    terrain = Terrain.random(np.random.default_rng([config.seed, 4]))
    # the world stands around the route (not this session's wander), ~10 % beyond the drive's length
    corridor = route_corridor(centreline, offset, 1.1 * length_m + 20.0)
    spec = WorldSpec(roads, terrain, corridor, config.seed, config.parked_car_density, config.vegetation_density)
    world = build_world_from(spec)
    traffic = Traffic(roads, terrain, trajectory.xy, config.moving_cars, config.seed) if config.moving_cars else None
    return Drive(config, world, trajectory, traffic)
