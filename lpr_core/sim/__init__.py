"""The LiDAR simulator: seeded procedural streets, spinning LiDARs and a pinhole camera cast with open3d's
RaycastingScene, and drives with revisits. The project's embedded default data (tests, demo, benchmarks, training).

    from lpr_core.sim import SimConfig, simulate_drive
    drive = simulate_drive(SimConfig(seed=0))  # the default tour: 800 HDL-64 scans with camera, 80 s, 3 revisits
    for frame in drive: ...  # frame.scan (with .camera), frame.gt_pose, frame.odom_pose
    simulate_drive(SimConfig(seed=7, randomize=True))  # mount, noise, intensity scale, density drawn per seed

Names resolve lazily, so that importing lpr_core.sim.config (the `lpr sim` parser does) stays light.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "SimConfig": "lpr_core.sim.config",
    "SENSOR_NAMES": "lpr_core.sim.config",
    "TRAJECTORY_NAMES": "lpr_core.sim.config",
    "START_STAMP_NS": "lpr_core.sim.config",
    "INTENSITY_SCALES": "lpr_core.sim.config",
    "RANDOM_RANGES": "lpr_core.sim.config",
    "Drive": "lpr_core.sim.drive",
    "Frame": "lpr_core.sim.drive",
    "SIM_PROTOCOL": "lpr_core.sim.drive",
    "WorldSpec": "lpr_core.sim.world",
    "simulate_drive": "lpr_core.sim.drive",
    "CameraModel": "lpr_core.sim.camera",
    "LidarModel": "lpr_core.sim.lidar",
    "SENSORS": "lpr_core.sim.lidar",
    "get_sensor": "lpr_core.sim.lidar",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'lpr_core.sim' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)
