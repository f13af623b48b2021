"""Spinning LiDARs as data (beam elevations, columns, ranges, noise) and the cast of one sweep.

A sweep is one RaycastingScene call for every (beam, column) ray. The sensor spins clockwise seen from above,
starting behind the vehicle, one column every 1 / (rate * columns) s; with motion distortion each column is cast
from the pose at its own time and reported in the sensor frame of that instant, as a real driver reports it (the
per-point `time` field lets a consumer undo it). Moving objects are cast per quarter sweep, each quarter against
the overlay of that instant. Pulses pass through foliage and chain-link now and then (cast on from the hit). A hit
becomes a return when the received power (reflectivity * sqrt(cos(incidence)) / range^2, with per-pulse fading)
clears the sensor's detection threshold, which is set by its datasheet range for 10 % targets; glass (windows
too) and foliage lose more pulses; foliage and grazing hits scatter in range; the vehicle's own body blocks the
lowest beams ahead and behind.

Intensity, calibrated against KITTI's HDL-64 reflectance: raw = INTENSITY_CAL * sqrt(reflectivity) (per
triangle: objects vary it) * (diffuse + (1 - diffuse) * cos(incidence)) (per material: asphalt keeps most of it
at grazing incidence, car paint little) * a range falloff 1 / (1 + (r / INTENSITY_HALF_RANGE_M)^2) * speckle *
the unit's gain, compressed as knee * tanh(raw / knee). Readings below INTENSITY_FLOOR, and a share of the returns
that grows with range, read 0 (as ~7 % of KITTI's do, mostly far away). Published as unit * SimConfig.intensity_max:
0-255 by default (Velodyne drivers), 1 (KITTI's float) or 65535 (Ouster's 16-bit), quantised to 1/255 of full
scale (1/65535 for the 16-bit scale).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cache

import numpy as np

from lpr_core.errors import ConfigError
from lpr_core.scan import Scan
from lpr_core.sim import materials
from lpr_core.sim.world import Hits, Overlay, World

INTENSITY_CAL = 1.0  # intensity of a 100 % reflector at normal incidence, near range, before compression
INTENSITY_KNEE = 0.6  # unit = knee * tanh(raw / knee): strong returns saturate below full scale (bar the knee)
INTENSITY_SPECKLE = 0.3  # relative 1-sigma of the per-return speckle
INTENSITY_HALF_RANGE_M = 55.0
INTENSITY_FLOOR = 0.04  # weaker readings are 0
# Like KITTI's, some returns read 0 whatever they hit: 2 % near, half at 50 m, most beyond 70 m.
ZERO_NEAR, ZERO_HALF_RANGE_M, ZERO_WIDTH_M = 0.02, 50.0, 10.0
MOTION_CHUNKS = 4  # moving objects are re-posed this many times per sweep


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


# The car the LiDAR rides on, as boxes in the vehicle frame at the road (x_min, x_max, half width, top z): bonnet
# and boot ~1 m above the ground, the sensor ahead of the car's middle (KITTI's roof-rack mount). Ahead and behind,
# the lowest beams end on it, leaving the car's shadow on the nearest rings as in KITTI scans; drivers drop such
# returns.
VEHICLE_BOXES = ((-3.0, 1.9, 1.0, 1.0),)


@cache
def vehicle_shadow(sensor_name: str, mount_height_m: float = 1.73) -> np.ndarray:
    """True for each ray (column-major, as beam_directions) that the vehicle's own body blocks."""
    d = beam_directions(SENSORS[sensor_name]).reshape(-1, 3)
    blocked = np.zeros(len(d), dtype=bool)
    down = d[:, 2] < 0
    for x0, x1, half_width, top in VEHICLE_BOXES:
        t = (top - mount_height_m) / np.where(down, d[:, 2], -1.0)  # where a downward ray crosses the box's top plane
        x, y = t * d[:, 0], t * d[:, 1]
        blocked |= down & (x >= x0) & (x <= x1) & (np.abs(y) <= half_width)
    return blocked


@dataclass(frozen=True)
class SensorEffects:
    """What varies between units and mounts (SimConfig's randomisable fields that the LiDAR reads)."""

    mount_height_m: float = 1.73
    dropout: float = 0.0
    range_noise_scale: float = 1.0
    intensity_gain: float = 1.0
    intensity_max: float = 255.0


@dataclass(frozen=True)
class SweepResult:
    scan: Scan
    material: np.ndarray  # per point (uint8): ground-truth surface label, not carried in the bag


def cast_sweep(world: World, sensor: LidarModel, poses_at: Callable[[np.ndarray], np.ndarray], stamp_ns: int,
               rng: np.random.Generator, motion_distortion: bool = True, effects: SensorEffects = SensorEffects(),
               overlay_at: Callable[[float], Overlay] | None = None) -> SweepResult:
    """One sweep. poses_at(times_s) -> K x 4 x 4 world poses of the sensor at those times after the stamp;
    overlay_at(time_s) -> the moving objects at that time after the stamp (None: a static world)."""
    local = beam_directions(sensor)  # C x B x 3
    C, B = local.shape[:2]
    times = sensor.column_times() if motion_distortion else np.zeros(C)
    poses = poses_at(times)  # C x 4 x 4
    directions = np.einsum("cij,cbj->cbi", poses[:, :3, :3], local).reshape(-1, 3)
    origins = np.repeat(poses[:, :3, 3], B, axis=0)
    if overlay_at is None:
        hits = cast_through(world, origins, directions, rng)
    else:
        chunks = np.array_split(np.arange(C), MOTION_CHUNKS)
        parts = [cast_through(world, origins[c[0] * B:(c[-1] + 1) * B], directions[c[0] * B:(c[-1] + 1) * B], rng,
                              overlay_at(float(times[c].mean()))) for c in chunks]
        hits = Hits(*(np.concatenate([getattr(p, f) for p in parts]) for f in Hits.__dataclass_fields__))
    distance = hits.distance
    keep = hits.hit & (distance >= sensor.min_range_m) & (distance <= sensor.max_range_m)
    keep &= ~vehicle_shadow(sensor.name, round(effects.mount_height_m, 3))
    idx = np.flatnonzero(keep)
    r, normal, material = distance[idx], hits.normal[idx], hits.material[idx]
    d = directions[idx]
    cos_inc = np.clip(np.abs(np.einsum("ij,ij->i", normal, d)), 1e-3, 1.0)
    world_points = origins[idx] + r[:, None] * d
    window = world.in_window(world_points, normal, material, hits.object_id[idx])
    glass = materials.Material.GLASS
    surface = np.where(window, glass, material)
    reflectivity = np.where(window, materials.REFLECTIVITY[glass], hits.reflectivity[idx])
    dropout = materials.DROPOUT[surface] + sensor.base_dropout + effects.dropout

    # Detection: received power against the threshold a 10 % target meets at the datasheet range.
    fading = rng.lognormal(0.0, 0.35, size=len(idx))
    power = reflectivity * np.sqrt(cos_inc) / np.maximum(r, 1.0) ** 2 * fading
    detected = (power >= 0.10 / sensor.ten_percent_range_m**2) & (rng.random(len(idx)) >= dropout)

    # Range error: sensor noise, more at grazing incidence, plus penetration into porous surfaces.
    scatter = materials.RANGE_SCATTER_M[material]
    sigma = sensor.range_noise_m * effects.range_noise_scale
    noise = rng.normal(0.0, 1.0, size=len(idx)) * sigma * (1.0 + 0.5 * (1.0 - cos_inc))
    noise += rng.exponential(1.0, size=len(idx)) * scatter
    measured = np.round((r + noise) / sensor.range_resolution_m) * sensor.range_resolution_m
    detected &= (measured >= sensor.min_range_m) & (measured <= sensor.max_range_m)

    intensity = intensity_reading(reflectivity, surface, cos_inc, r, rng, effects)
    flat = idx[detected]
    column, ring = np.divmod(flat, B)
    points = measured[detected, None] * local.reshape(-1, 3)[flat]
    scan = Scan(
        points=points.astype(np.float32),
        stamp_ns=int(stamp_ns),
        frame_id=sensor.frame_id,
        intensity=intensity[detected].astype(np.float32),
        ring=ring.astype(np.uint16),
        time=sensor.column_times()[column].astype(np.float32),
    )
    return SweepResult(scan, material[detected].astype(np.uint8))


def cast_through(world: World, origins: np.ndarray, directions: np.ndarray, rng: np.random.Generator,
                 overlay: Overlay | None = None, passes: int = 2) -> Hits:
    """Cast rays; a pulse that hits foliage or chain-link goes on with the material's pass-through probability
    (up to `passes` times) and returns from what lies behind: crowns look volumetric and let the view through."""
    hits = world.cast(origins, directions, overlay)
    for _ in range(passes):
        tri_hit = np.flatnonzero(hits.hit)
        go_on = tri_hit[rng.random(len(tri_hit)) < materials.PASS_THROUGH[hits.material[tri_hit]]]
        if not len(go_on):
            break
        step = hits.distance[go_on] + 0.05
        behind = world.cast(origins[go_on] + step[:, None] * directions[go_on], directions[go_on], overlay)
        for name in Hits.__dataclass_fields__:
            getattr(hits, name)[go_on] = getattr(behind, name)
        hits.distance[go_on] += step
    return hits


def intensity_reading(reflectivity: np.ndarray, material: np.ndarray, cos_inc: np.ndarray, range_m: np.ndarray,
                      rng: np.random.Generator, effects: SensorEffects) -> np.ndarray:
    """Published intensity per hit (see the module docstring), 0..effects.intensity_max."""
    diffuse = materials.DIFFUSE[material]
    angle = diffuse + (1.0 - diffuse) * cos_inc
    falloff = 1.0 / (1.0 + (range_m / INTENSITY_HALF_RANGE_M) ** 2)
    speckle = np.maximum(rng.normal(1.0, INTENSITY_SPECKLE, size=len(reflectivity)), 0.0)
    raw = INTENSITY_CAL * np.sqrt(reflectivity) * angle * falloff * speckle * effects.intensity_gain
    unit = INTENSITY_KNEE * np.tanh(raw / INTENSITY_KNEE)  # the receiver compresses strong returns
    zero = ZERO_NEAR + (1 - ZERO_NEAR) / (1.0 + np.exp(-(range_m - ZERO_HALF_RANGE_M) / ZERO_WIDTH_M))
    unit = np.where((unit < INTENSITY_FLOOR) | (rng.random(len(unit)) < zero), 0.0, np.clip(unit, 0.0, 1.0))
    levels = 65535.0 if effects.intensity_max > 255.0 else 255.0
    return np.round(unit * levels) * (effects.intensity_max / levels)
