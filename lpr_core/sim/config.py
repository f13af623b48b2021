"""The simulator's one typed configuration; light to import (the `lpr sim` parser reads its defaults).

Randomisation, for training data that a model cannot learn the simulator from: every field below `randomize`
has a default that keeps the standard look (a KITTI-like HDL-64 mount, the sensor's datasheet noise, 0-255
intensity). Set a field to vary it on purpose, or set `randomize=True` to draw all of them per seed from
RANDOM_RANGES (`SimConfig.resolved()` gives the drawn values; the drive uses them).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from lpr_core.errors import ConfigError

SENSOR_NAMES = ("hdl64", "vlp16", "os128")  # the models in lpr_core.sim.lidar.SENSORS
TRAJECTORY_NAMES = ("tour", "loop", "figure8", "reverse", "kitti:PATH")
START_STAMP_NS = 1_700_000_000_000_000_000  # the default first scan stamp (2023-11-14T22:13:20Z)
# Published intensity scales of real drivers: KITTI's 0-1 float, Velodyne's 0-255, Ouster's 16-bit counts.
INTENSITY_SCALES = (1.0, 255.0, 65535.0)

# What `randomize` draws each field from (uniform unless a tuple of choices; per seed, independent of the route).
RANDOM_RANGES: dict[str, tuple[float, float] | tuple[float, ...]] = {
    "mount_height_m": (1.5, 2.1),
    "mount_roll_deg": (-1.5, 1.5),
    "mount_pitch_deg": (-2.0, 2.0),
    "dropout": (0.0, 0.15),
    "range_noise_scale": (0.5, 2.5),
    "intensity_gain": (0.7, 1.3),
    "intensity_max": INTENSITY_SCALES,
    "parked_car_density": (0.3, 1.6),
    "vegetation_density": (0.3, 2.0),
    "moving_cars": (0, 12),
}


@dataclass(frozen=True)
class SimConfig:
    """What to simulate: world and noise seed, drive length, sensor, route, camera, spacing, odometry error, stamps;
    then the sensor mount, noise, intensity and world density that `randomize` varies."""

    seed: int = 0
    scans: int = 800
    sensor: str = "hdl64"  # hdl64 | vlp16 | os128
    trajectory: str = "tour"  # tour | loop | figure8 | reverse | kitti:PATH/poses.txt
    camera: bool = True
    camera_render_stride: int = 2  # one camera ray per stride x stride pixels, upsampled (1: one per pixel)
    scan_spacing_m: float = 1.0
    motion_distortion: bool = True
    odom_scale_error: float = 0.01  # magnitude; the sign is drawn per seed (a scale error loops cannot correct)
    odom_yaw_bias_deg_s: float = 0.2  # magnitude; the sign is drawn per seed (heading drift: what loops correct)
    # The first scan's stamp. It also names the session: another start gives the same world and route with other
    # sensor noise, lane wander, odometry drift and traffic (a second recording of the same streets).
    start_stamp_ns: int = START_STAMP_NS
    randomize: bool = False  # draw every field below from RANDOM_RANGES (per seed)
    mount_height_m: float = 1.73  # LiDAR above the road, as on KITTI's car
    mount_roll_deg: float = 0.0  # tilt of the sensor mount relative to the vehicle
    mount_pitch_deg: float = 0.0
    dropout: float = 0.0  # extra probability that a return is lost (on top of the sensor's and the material's)
    range_noise_scale: float = 1.0  # multiplies the sensor's datasheet range noise
    intensity_gain: float = 1.0  # how bright this unit reads (before clipping to full scale)
    intensity_max: float = 255.0  # published full scale: 1 (KITTI-style float), 255 (Velodyne), 65535 (Ouster)
    parked_car_density: float = 1.0  # multiplies the share of parking places taken (0: no parked cars)
    vegetation_density: float = 1.0  # multiplies street trees, yard trees, tree clusters and bushes (0: none)
    moving_cars: int = 0  # other cars driving along the streets near the route

    def validate(self) -> None:
        """Raise ConfigError naming the first field that is out of range or unknown."""
        from lpr_core.sim.lidar import get_sensor
        from lpr_core.sim.trajectory import parse_trajectory

        if self.scans < 1:
            raise ConfigError(f"scans must be at least 1, got {self.scans}")
        if self.camera_render_stride not in (1, 2, 3, 4):
            raise ConfigError(f"camera_render_stride must be 1, 2, 3 or 4, got {self.camera_render_stride}")
        if not 0.05 <= self.scan_spacing_m <= 5.0:
            raise ConfigError(f"scan_spacing_m must lie in [0.05, 5] m, got {self.scan_spacing_m}")
        if self.start_stamp_ns < 0:
            raise ConfigError(f"start_stamp_ns must not be negative, got {self.start_stamp_ns}")
        checks = (
            ("mount_height_m", 0.3, 5.0), ("mount_roll_deg", -20.0, 20.0), ("mount_pitch_deg", -20.0, 20.0),
            ("dropout", 0.0, 0.9), ("range_noise_scale", 0.0, 20.0), ("intensity_gain", 0.05, 20.0),
            ("parked_car_density", 0.0, 5.0), ("vegetation_density", 0.0, 5.0), ("moving_cars", 0, 200),
        )
        for name, lo, hi in checks:
            value = getattr(self, name)
            if not lo <= value <= hi:
                raise ConfigError(f"{name} must lie in [{lo:g}, {hi:g}], got {value}")
        if isinstance(self.moving_cars, float) and not float(self.moving_cars).is_integer():
            raise ConfigError(f"moving_cars must be a whole number, got {self.moving_cars}")
        if self.intensity_max not in INTENSITY_SCALES:
            raise ConfigError(f"intensity_max must be one of {', '.join(f'{s:g}' for s in INTENSITY_SCALES)} "
                              f"(0-1, 0-255 or 16-bit, as drivers publish), got {self.intensity_max}")
        get_sensor(self.sensor)
        parse_trajectory(self.trajectory)

    def resolved(self) -> SimConfig:
        """The configuration the drive uses: itself, or with every RANDOM_RANGES field drawn per seed."""
        if not self.randomize:
            return self
        rng = np.random.default_rng([self.seed, 7])
        drawn: dict[str, float | int] = {}
        for name, spec in RANDOM_RANGES.items():
            if name == "intensity_max":
                drawn[name] = float(spec[int(rng.integers(len(spec)))])
            elif name == "moving_cars":
                drawn[name] = int(rng.integers(int(spec[0]), int(spec[1]) + 1))
            else:
                drawn[name] = float(rng.uniform(*spec))
        return replace(self, randomize=False, **drawn)



