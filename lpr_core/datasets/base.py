"""What every data source gives training and evaluation: sequences of scans with poses, found by a spec.

A PlaceSequence is N scans with stamps and LiDAR poses in one frame (ground truth, or pseudo-labels from
odometry); `scan(i)` loads scan i (with its camera frame where the source has images). Sequences that share a
`group` share a coordinate frame, so places can be compared across them (two sessions of one simulated world, the
runs of a PointNetVLAD benchmark); across groups every pair is a different place.

    open_dataset("sim:3:vlp16")                 # a simulated drive made on the fly (lpr_core.datasets.sim)
    open_dataset("../shared/data/real/sequences/hku_mb.npz")
    open_dataset("path/to/kitti/sequences/00")  # velodyne/*.bin + poses.txt (+ calib.txt)
One file per source, with `matches(spec) -> bool` and `open(spec, poses, options) -> list[PlaceSequence]`; options
are per-source settings from the training or evaluation config, keyed by source module name (e.g.
{"sim": {"scans": 400, "randomize": True}}); each source gets its own and refuses names it does not know.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from pathlib import Path

import numpy as np

from lpr_core.errors import ConfigError
from lpr_core.scan import Scan

SOURCES = ("sim", "npz_sequence", "kitti", "pointnetvlad", "pcd_folder", "bag")  # modules of lpr_core.datasets, tried in order
POSE_SOURCES = ("gt", "kiss-icp")


class PlaceSequence(ABC):
    """N scans with stamps (int ns) and 4x4 LiDAR poses in the frame of `group`."""

    name: str
    group: str
    stamps_ns: np.ndarray
    poses: np.ndarray
    has_camera: bool = False
    # Pseudo-labels (odometry, e.g. kiss-icp) drift: positives only this close in time (0: no limit), and negatives
    # only beyond negative_m plus this fraction of the distance driven between the two scans.
    max_positive_gap_s: float = 0.0
    drift_fraction: float = 0.0

    def __len__(self) -> int:
        return len(self.stamps_ns)

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]

    @abstractmethod
    def scan(self, i: int) -> Scan:
        """Scan i, in the sensor frame, with stamp_ns = stamps_ns[i] (and its camera frame where there is one)."""

    @property
    def cache_key(self) -> str:
        """Where the prepared-sample cache files these scans: unique to what decides them (the name, unless a
        source's name leaves something out, as a simulated drive's options)."""
        return self.name

    def describe(self) -> str:
        length = float(np.linalg.norm(np.diff(self.positions, axis=0), axis=1).sum()) if len(self) > 1 else 0.0
        return f"{self.name}: {len(self)} scans, {length:.0f} m"


def open_dataset(spec: str, poses: str = "gt", options: dict | None = None) -> list[PlaceSequence]:
    """The sequences a SPEC names (see the module docstring), or a ConfigError saying what specs look like."""
    if poses not in POSE_SOURCES:
        raise ConfigError(f"--poses must be one of {', '.join(POSE_SOURCES)}, not {poses!r}")
    for source in SOURCES:
        module = importlib.import_module(f"lpr_core.datasets.{source}")
        if module.matches(spec):
            return module.open(spec, poses, dict((options or {}).get(source, {})))
    hint = "" if spec.startswith("sim:") or Path(spec).exists() else " (no such file or folder)"
    raise ConfigError(f"data spec {spec!r} is not a known source{hint}: use sim:SEED[:SENSOR[:TRAJECTORY]], an npz sequence, "
                      "a KITTI sequence folder, a PointNetVLAD benchmark root, a PCD folder with a pose file, or a ROS 2 bag")


def open_datasets(specs: list[str], poses: str = "gt", options: dict | None = None) -> list[PlaceSequence]:
    """Every sequence of every spec, in order."""
    return [sequence for spec in specs for sequence in open_dataset(spec, poses, options)]
