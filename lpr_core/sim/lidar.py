"""Spinning LiDARs as data (beam elevations, columns, ranges, noise) and the cast of one sweep.

A sweep is one RaycastingScene call for every (beam, column) ray. The sensor spins clockwise seen from above,
starting behind the vehicle, one column every 1 / (rate * columns) s; with motion distortion each column is cast
from the pose at its own time and reported in the sensor frame of that instant, as a real driver reports it (the
per-point `time` field lets a consumer undo it). A hit becomes a return when the received power
(reflectivity * sqrt(cos(incidence)) / range^2, with per-pulse fading) clears the sensor's detection threshold,
which is set by its datasheet range for 10 % targets; glass (windows too) and foliage lose more pulses; foliage
and grazing hits scatter in range; the vehicle's own body blocks the lowest beams ahead and behind. Intensity
(0..255, like a Velodyne driver's) follows reflectivity and incidence.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cache

import numpy as np

from lpr_core.errors import ConfigError
from lpr_core.scan import Scan
from lpr_core.sim import materials
from lpr_core.sim.world import World

INTENSITY_MAX = 255.0


@dataclass(frozen=True)
class LidarModel:
    """One sensor's beam pattern and error model. elevations_deg is in ring order (ring i = elevations_deg[i])."""

    name: str
    elevations_deg: np.ndarray
    columns: int  # azimuth steps per revolution at rate_hz
    max_range_m: float
    min_range_m: float
    range_noise_m: float  # 1-sigma
    range_resolution_m: float
    ten_percent_range_m: float  # datasheet range for a 10 % reflective target at normal incidence
    base_dropout: float
    frame_id: str
    rate_hz: float = 10.0

    @property
    def beams(self) -> int:
        return len(self.elevations_deg)

    @property
    def sweep_s(self) -> float:
        return 1.0 / self.rate_hz

    def column_azimuths(self) -> np.ndarray:
        """Azimuth (radians, sensor frame) of each column in firing order: from behind (+180 deg), clockwise."""
        return np.pi - (np.arange(self.columns) + 0.5) * (2 * np.pi / self.columns)

    def column_times(self) -> np.ndarray:
        """Seconds from the sweep start (the scan stamp) at which each column fires."""
        return np.arange(self.columns) * (self.sweep_s / self.columns)


def _hdl64_elevations() -> np.ndarray:
    # HDL-64E S2: upper block of 32 lasers +2.0 .. -8.33 deg (1/3 deg apart), lower block -8.87 .. -24.9 deg (~1/2 deg).
    upper = np.linspace(2.0, -8.33, 32)
    lower = np.linspace(-8.87, -24.9, 32)
    return np.sort(np.concatenate([upper, lower]))  # ring 0 = lowest beam, as velodyne_pointcloud numbers rings


SENSORS: dict[str, LidarModel] = {
    "hdl64": LidarModel("hdl64", _hdl64_elevations(), columns=2083, max_range_m=120.0, min_range_m=0.9, range_noise_m=0.02,
                        range_resolution_m=0.002, ten_percent_range_m=65.0, base_dropout=0.005, frame_id="velodyne"),
    "vlp16": LidarModel("vlp16", np.arange(-15.0, 15.1, 2.0), columns=1800, max_range_m=100.0, min_range_m=0.5,
                        range_noise_m=0.03, range_resolution_m=0.002, ten_percent_range_m=45.0, base_dropout=0.01,
                        frame_id="velodyne"),
    # OS1-128 in 1024x10 mode; Ouster numbers rings from the top beam down.
    "os128": LidarModel("os128", np.linspace(22.5, -22.5, 128), columns=1024, max_range_m=120.0, min_range_m=0.3,
                        range_noise_m=0.03, range_resolution_m=0.001, ten_percent_range_m=50.0, base_dropout=0.005,
                        frame_id="os_sensor"),
}


def get_sensor(name: str) -> LidarModel:
    if name not in SENSORS:
        raise ConfigError(f"unknown sensor {name!r}; choose from {', '.join(SENSORS)}")
    return SENSORS[name]


def beam_directions(sensor: LidarModel) -> np.ndarray:
    """Unit ray directions in the sensor frame, shape columns x beams x 3 (column-major firing order)."""
    el = np.radians(sensor.elevations_deg)[None, :]
    az = sensor.column_azimuths()[:, None]
    return np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), axis=-1)


# The car the LiDAR rides on, as boxes in the sensor frame (x_min, x_max, half width, top z): bonnet and boot
# ~0.7 m above the ground. Ahead and behind, the lowest beams end on it, leaving the car's shadow on the nearest
# rings as in KITTI scans; drivers drop such returns.
VEHICLE_BOXES = ((-2.5, 1.9, 0.95, -1.0),)


@cache
def vehicle_shadow(sensor_name: str) -> np.ndarray:
    """True for each ray (column-major, as beam_directions) that the vehicle's own body blocks."""
    d = beam_directions(SENSORS[sensor_name]).reshape(-1, 3)
    blocked = np.zeros(len(d), dtype=bool)
    down = d[:, 2] < 0
    for x0, x1, half_width, top in VEHICLE_BOXES:
        t = top / np.where(down, d[:, 2], -1.0)  # where a downward ray crosses the box's top plane
        x, y = t * d[:, 0], t * d[:, 1]
        blocked |= down & (x >= x0) & (x <= x1) & (np.abs(y) <= half_width)
    return blocked


@dataclass(frozen=True)
class SweepResult:
    scan: Scan
    material: np.ndarray  # per point (uint8): ground-truth surface label, not carried in the bag


def cast_sweep(world: World, sensor: LidarModel, poses_at: Callable[[np.ndarray], np.ndarray], stamp_ns: int,
               rng: np.random.Generator, motion_distortion: bool = True) -> SweepResult:
    """One sweep. poses_at(times_s) -> K x 4 x 4 world poses of the sensor at those times after the stamp."""
    local = beam_directions(sensor)  # C x B x 3
    C, B = local.shape[:2]
    times = sensor.column_times() if motion_distortion else np.zeros(C)
    poses = poses_at(times)  # C x 4 x 4
    directions = np.einsum("cij,cbj->cbi", poses[:, :3, :3], local).reshape(-1, 3)
    origins = np.repeat(poses[:, :3, 3], B, axis=0)
    hits = world.cast(origins, directions)
    distance = hits.distance
    keep = hits.hit & (distance >= sensor.min_range_m) & (distance <= sensor.max_range_m) & ~vehicle_shadow(sensor.name)
    idx = np.flatnonzero(keep)
    r, tri, normal = distance[idx], hits.triangle[idx], hits.normal[idx]
    d = directions[idx]
    cos_inc = np.clip(np.abs(np.einsum("ij,ij->i", normal, d)), 1e-3, 1.0)
    material = world.mesh.material[tri]
    world_points = origins[idx] + r[:, None] * d
    window = world.in_window(world_points, normal, tri)
    reflectivity = np.where(window, materials.REFLECTIVITY[materials.Material.GLASS], materials.REFLECTIVITY[material])
    dropout = np.where(window, materials.DROPOUT[materials.Material.GLASS], materials.DROPOUT[material]) + sensor.base_dropout

    # Detection: received power against the threshold a 10 % target meets at the datasheet range.
    fading = rng.lognormal(0.0, 0.35, size=len(idx))
    power = reflectivity * np.sqrt(cos_inc) / np.maximum(r, 1.0) ** 2 * fading
    detected = (power >= 0.10 / sensor.ten_percent_range_m**2) & (rng.random(len(idx)) >= dropout)

    # Range error: sensor noise, more at grazing incidence, plus penetration into porous surfaces.
    scatter = materials.RANGE_SCATTER_M[material]
    noise = rng.normal(0.0, 1.0, size=len(idx)) * sensor.range_noise_m * (1.0 + 0.5 * (1.0 - cos_inc))
    noise += rng.exponential(1.0, size=len(idx)) * scatter
    measured = np.round((r + noise) / sensor.range_resolution_m) * sensor.range_resolution_m
    detected &= (measured >= sensor.min_range_m) & (measured <= sensor.max_range_m)

    # Intensity: compressed reflectivity (like KITTI's HDL-64 values: asphalt ~40-70, walls ~100), dimmer at grazing
    # incidence except on retro-reflectors.
    retro = materials.RETRO[material] & ~window
    angle_gain = np.where(retro, 0.85 + 0.15 * cos_inc, 0.5 + 0.5 * cos_inc)
    gain = 0.75 * np.sqrt(reflectivity) * angle_gain * rng.normal(1.0, 0.05, size=len(idx))
    intensity = INTENSITY_MAX * np.clip(gain, 0.0, 1.0)

    flat = idx[detected]
    column, ring = np.divmod(flat, B)
    points = measured[detected, None] * local.reshape(-1, 3)[flat]
    scan = Scan(
        points=points.astype(np.float32),
        stamp_ns=int(stamp_ns),
        frame_id=sensor.frame_id,
        intensity=np.round(intensity[detected]).astype(np.float32),
        ring=ring.astype(np.uint16),
        time=sensor.column_times()[column].astype(np.float32),
    )
    return SweepResult(scan, material[detected].astype(np.uint8))
