"""The simulator's one typed configuration; light to import (the `lpr sim` parser reads its defaults)."""

from __future__ import annotations

from dataclasses import dataclass

from lpr_core.errors import ConfigError

SENSOR_NAMES = ("hdl64", "vlp16", "os128")  # the models in lpr_core.sim.lidar.SENSORS
TRAJECTORY_NAMES = ("loop", "figure8", "reverse", "kitti:PATH")


@dataclass(frozen=True)
class SimConfig:
    """What to simulate: world and noise seed, drive length, sensor, route, camera, spacing, odometry error."""

    seed: int = 0
    scans: int = 300
    sensor: str = "hdl64"  # hdl64 | vlp16 | os128
    trajectory: str = "loop"  # loop | figure8 | reverse | kitti:PATH/poses.txt
    camera: bool = True
    camera_render_stride: int = 2  # one camera ray per stride x stride pixels, upsampled (1: one per pixel)
    scan_spacing_m: float = 1.0
    motion_distortion: bool = True
    odom_scale_error: float = 0.02  # magnitude; the sign is drawn per seed
    odom_yaw_bias_deg_s: float = 0.05  # magnitude; the sign is drawn per seed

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
        get_sensor(self.sensor)
        parse_trajectory(self.trajectory)
