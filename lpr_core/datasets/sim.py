"""`sim:SEED[:SENSOR[:TRAJECTORY]][@START_S]`: a simulated drive made on the fly (lpr_core.sim), with ground-truth
poses. `@START_S` starts its stamps at START_S seconds: another session of the same world and route (another
recording: other noise, lane wander and traffic), in the same group, so places match across the two.

Options (from the training or evaluation config): scans, camera, randomize (draw the sensor mount, noise,
intensity scale, parked cars, vegetation and traffic per seed, so a model cannot learn the simulator), spacing,
start_stamp_ns (a second session of the same world: same group). The world is built when the first scan is
asked for, once per process.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, fields
from typing import TYPE_CHECKING, Any

import numpy as np

from lpr_core.datasets.base import PlaceSequence
from lpr_core.errors import ConfigError
from lpr_core.scan import Scan

if TYPE_CHECKING:
    from lpr_core.sim import SimConfig

PREFIX = "sim:"
OPTIONS = {"scans": "scans", "camera": "camera", "randomize": "randomize", "spacing": "scan_spacing_m",
           "start_stamp_ns": "start_stamp_ns"}


def matches(spec: str) -> bool:
    return spec.startswith(PREFIX)


def parse(spec: str, options: dict[str, Any]) -> SimConfig:
    """The SimConfig a sim spec and its options name."""
    from lpr_core.sim import SimConfig

    body, at, start = spec[len(PREFIX):].partition("@")
    parts = body.split(":", 2)
    try:
        seed = int(parts[0])
    except ValueError as exc:
        raise ConfigError(f"data spec {spec!r}: SEED must be an integer (sim:SEED[:SENSOR[:TRAJECTORY]])") from exc
    values: dict[str, Any] = {"seed": seed}
    if len(parts) > 1 and parts[1]:
        values["sensor"] = parts[1]
    if len(parts) > 2 and parts[2]:
        values["trajectory"] = parts[2]
    unknown = sorted(set(options) - set(OPTIONS))
    if unknown:
        raise ConfigError(f"unknown simulator option(s) {', '.join(unknown)}; known: {', '.join(OPTIONS)}")
    values.update({OPTIONS[k]: v for k, v in options.items()})
    if at:
        try:
            values["start_stamp_ns"] = round(float(start) * 1e9)
        except ValueError as exc:
            raise ConfigError(f"data spec {spec!r}: START_S after @ must be seconds") from exc
    known = {f.name for f in fields(SimConfig)}
    config = SimConfig(**{k: v for k, v in values.items() if k in known})
    config.validate()
    return config


class SimSequence(PlaceSequence):
    """One simulated drive; scans are rendered on demand (deterministic per seed and index)."""

    def __init__(self, spec: str, options: dict[str, Any]) -> None:
        from lpr_core.sim import simulate_drive

        self.config = parse(spec, options)
        self.drive = simulate_drive(self.config)
        self.name = f"sim:{self.config.seed}:{self.config.sensor}:{self.config.trajectory}@{self.config.start_stamp_ns}"
        self.group = f"sim-world:{self.config.seed}:{self.config.trajectory}"
        self.stamps_ns = np.asarray(self.drive.stamps_ns, dtype=np.int64)
        self.poses = np.asarray(self.drive.gt_poses, dtype=np.float64)
        self.has_camera = bool(self.config.camera)

    @property
    def cache_key(self) -> str:
        """The name plus a digest of every simulator option: a drive with other spacing, randomisation or noise has
        other scans under the same name."""
        options = json.dumps(asdict(self.config), sort_keys=True, default=str)
        return f"{self.name}#{hashlib.sha256(options.encode()).hexdigest()[:12]}"

    def scan(self, i: int) -> Scan:
        return self.drive.frame(i).scan


def open(spec: str, poses: str, options: dict[str, Any]) -> list[PlaceSequence]:
    if poses != "gt":
        raise ConfigError(f"{spec}: simulated drives carry ground truth; --poses {poses} applies to bags")
    return [SimSequence(spec, options)]
