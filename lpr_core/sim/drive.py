"""A simulated drive: world + trajectory + sensors, frame by frame, deterministic for a seed.

    drive = simulate_drive(SimConfig(seed=3, scans=300, sensor="hdl64", trajectory="loop"))
    for frame in drive:          # rendered lazily; drive.frame(i) renders one on its own
        frame.scan, frame.gt_pose, frame.odom_pose

Stamps start at START_STAMP_NS and follow the sensor rate (0.1 s); scans lie scan_spacing_m apart on average
(1 m: 10 m/s, KITTI's pace), closer in turns. Poses are the LiDAR's, in the world frame (x east, y north, z up);
the odometry frame coincides with it at the first scan and then drifts (a scale error and a yaw-rate bias).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from lpr_core.evaluation import LoopProtocol, revisit_mask
from lpr_core.scan import Scan
from lpr_core.sim.camera import CameraModel, render
from lpr_core.sim.config import SimConfig
from lpr_core.sim.lidar import LidarModel, cast_sweep, get_sensor
from lpr_core.sim.roads import GridRoads, PathRoads
from lpr_core.sim.terrain import Terrain
from lpr_core.sim.trajectory import LANE_OFFSET_M, Trajectory, drive_along, grid_route, kitti_centreline, parse_trajectory
from lpr_core.sim.world import World, build_world

START_STAMP_NS = 1_700_000_000_000_000_000
MOUNT_HEIGHT_M = 1.73  # LiDAR above the ground, as on KITTI's car
__all__ = ["SIM_PROTOCOL", "START_STAMP_NS", "Drive", "Frame", "SimConfig", "simulate_drive"]
# A drive of a few hundred 0.1 s scans lasts tens of seconds: ground-truth revisits count after 10 s (~100 m) here.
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

    def __init__(self, config: SimConfig, world: World, trajectory: Trajectory) -> None:
        self.config = config
        self.world = world
        self.trajectory = trajectory
        self.sensor: LidarModel = get_sensor(config.sensor)
        self.camera: CameraModel | None = CameraModel(render_stride=config.camera_render_stride) if config.camera else None
        n = config.scans
        self.stamps_ns = START_STAMP_NS + np.round(np.arange(n) * self.sensor.sweep_s * 1e9).astype(np.int64)
        self.gt_poses = self.poses_at(np.arange(n, dtype=np.float64))
        self.odom_poses = drift_odometry(self.gt_poses, self.sensor.sweep_s, config)

    def __len__(self) -> int:
        return self.config.scans

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self.frame(i)

    @property
    def path_length_m(self) -> float:
        return float(np.linalg.norm(np.diff(self.gt_poses[:, :3, 3], axis=0), axis=1).sum())

    def revisits(self, protocol: LoopProtocol = SIM_PROTOCOL) -> np.ndarray:
        """Ground truth: True for each scan with an older scan (beyond the exclusion window) within tp_radius_m."""
        return revisit_mask(self.gt_poses[:, :3, 3], self.stamps_ns, protocol)

    def poses_at(self, index: np.ndarray) -> np.ndarray:
        """LiDAR poses (K x 4 x 4) at fractional scan indices: the vehicle follows the ground's slope."""
        t = self.trajectory
        k = np.arange(len(t.xy))
        x, y = np.interp(index, k, t.xy[:, 0]), np.interp(index, k, t.xy[:, 1])
        yaw = np.interp(index, k, t.yaw)
        gx, gy = self.world.terrain.gradient(x, y)
        pitch = -np.arctan(gx * np.cos(yaw) + gy * np.sin(yaw))
        roll = np.arctan(-gx * np.sin(yaw) + gy * np.cos(yaw))
        R = Rotation.from_euler("ZYX", np.column_stack([yaw, pitch, roll])).as_matrix()
        poses = np.tile(np.eye(4), (len(index), 1, 1))
        poses[:, :3, :3] = R
        ground = np.column_stack([x, y, self.world.terrain.height(x, y)])
        poses[:, :3, 3] = ground + R[:, :, 2] * MOUNT_HEIGHT_M
        return poses

    def frame(self, i: int) -> Frame:
        """Render scan i (and its image): same seed and index, same frame, whatever was rendered before."""
        if not 0 <= i < len(self):
            raise IndexError(f"frame {i} outside a drive of {len(self)} scans")
        rng = np.random.default_rng([self.config.seed, 3, i])
        sweep_s = self.sensor.sweep_s

        def poses_at(times_s: np.ndarray) -> np.ndarray:
            return self.poses_at(i + np.asarray(times_s) / sweep_s)

        stamp = int(self.stamps_ns[i])
        sweep = cast_sweep(self.world, self.sensor, poses_at, stamp, rng, self.config.motion_distortion)
        if self.camera is not None:
            # Like KITTI, the camera fires when the spinning LiDAR faces forward (mid-sweep); it carries the scan's stamp.
            capture = poses_at(np.array([0.5 * sweep_s if self.config.motion_distortion else 0.0]))[0]
            sweep.scan.camera = render(self.world, self.camera, capture, stamp, rng)
        return Frame(i, sweep.scan, self.gt_poses[i].copy(), self.odom_poses[i].copy(), sweep.material)


def drift_odometry(gt_poses: np.ndarray, dt_s: float, config: SimConfig) -> np.ndarray:
    """Integrate each scan-to-scan motion with a scale error, a yaw-rate bias and white noise, from the first pose."""
    rng = np.random.default_rng([config.seed, 2])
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
    """Build the world and the trajectory for a config; iterate the Drive for its frames."""
    config.validate()
    kind, poses_txt = parse_trajectory(config.trajectory)
    rng = np.random.default_rng([config.seed, 1])
    length_m = config.scans * config.scan_spacing_m  # the route runs on beyond; the drive stops after `scans`
    if kind == "kitti":
        assert poses_txt is not None
        centreline = kitti_centreline(poses_txt, length_m)
        roads = PathRoads(centreline[::5], half_width_m=float(rng.uniform(5.0, 6.5)), sidewalk_m=float(rng.uniform(2.0, 4.0)))
        trajectory = drive_along(config.trajectory, centreline, config.scans, config.scan_spacing_m, 0.0, rng)
    else:
        roads = GridRoads.random(np.random.default_rng([config.seed, 0]))
        centreline = grid_route(roads, kind, length_m, rng)
        trajectory = drive_along(kind, centreline, config.scans, config.scan_spacing_m, LANE_OFFSET_M, rng)
    terrain = Terrain.random(np.random.default_rng([config.seed, 4]))
    world = build_world(roads, terrain, trajectory.xy, config.seed)
    return Drive(config, world, trajectory)
