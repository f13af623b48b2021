"""Scan preprocessing: range crop (and camera view) -> ground removal -> voxel grid -> fixed-size sampling -> normalisation.

Each step is switched and sized per model (config/<model>.yaml, `preprocessing.*`). Randomness (RANSAC, random
sampling) is seeded from the config seed and the scan stamp, so the same scan always gives the same points,
whatever order scans arrive in: a bag replayed offline gives what the live node computed.

Cost at 10 Hz: the ground plane is found by a vectorised RANSAC (every hypothesis scored at once on a random subset
of ground_fit_points points, restricted to near-horizontal planes, refined by least squares on its inliers) and then
applied to every point: ~3 ms CPU on a 125k-point KITTI scan, where open3d's segment_plane took ~30 ms on a
0.25 m voxel copy of it.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, replace
from typing import Literal

import numpy as np

from lpr_core.errors import ConfigError
from lpr_core.geometry import yaw_matrix
from lpr_core.scan import CameraFrame, Scan
from lpr_core.typed import from_values

GroundRemoval = Literal["none", "ransac", "band"]
Sampling = Literal["none", "random", "fps"]


@dataclass(frozen=True)
class PreprocessConfig:
    """What the preprocessor does, per model. Distances in metres; 0 switches a size-based step off."""

    min_range_m: float = 0.0
    max_range_m: float = 80.0
    ground_removal: GroundRemoval = "none"
    ground_distance_m: float = 0.2  # RANSAC inlier tolerance (the PointNetVLAD protocol uses 0.5)
    ground_iterations: int = 100  # RANSAC plane hypotheses
    ground_fit_points: int = 4096  # the hypotheses are scored on a random subset of this many points
    ground_band_m: float = 0.3  # fallback when no plane fits: drop points this close above the sensor's ground
    sensor_height_m: float = 1.73  # height of the LiDAR above the ground (for the fallback band)
    ground_max_tilt_deg: float = 20.0  # a fitted plane steeper than this is not the ground
    voxel_size_m: float = 0.0
    sampling: Sampling = "none"
    num_points: int = 4096  # exactly this many points after sampling (raw-scan models: random with 20000)
    crop_to_camera: bool = False  # keep only points that project into the scan's camera image (camera models)
    normalize: bool = False  # centre on the centroid and scale by max_range_m (or more, if needed) into [-1, 1]
    seed: int = 0

    def __post_init__(self) -> None:
        if self.max_range_m <= self.min_range_m or self.max_range_m <= 0:
            raise ConfigError(f"preprocessing.max_range_m ({self.max_range_m}) must exceed min_range_m ({self.min_range_m})")
        if self.ground_removal not in ("none", "ransac", "band"):
            raise ConfigError(f"preprocessing.ground_removal must be none, ransac or band, not {self.ground_removal!r}")
        if self.sampling not in ("none", "random", "fps"):
            raise ConfigError(f"preprocessing.sampling must be none, random or fps, not {self.sampling!r}")
        if self.sampling != "none" and self.num_points <= 0:
            raise ConfigError(f"preprocessing.num_points must be positive with sampling {self.sampling!r}")
        if self.voxel_size_m < 0:
            raise ConfigError("preprocessing.voxel_size_m must be >= 0")
        if self.ground_iterations < 1 or self.ground_fit_points < 3:
            raise ConfigError("preprocessing.ground_iterations must be >= 1 and ground_fit_points >= 3")

    @classmethod
    def from_dict(cls, values: dict[str, object]) -> PreprocessConfig:
        return from_values(cls, values, "preprocessing")

    def digest(self) -> str:
        """A short hash of every setting: databases and checkpoints record it to refuse mixing preprocessings."""
        return hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:16]


@dataclass
class PreparedScan:
    """A scan ready for a model: points (N x 3 float32; normalised when the config says so), matching
    intensity, the source stamp, and the camera frame when the scan carried one."""

    points: np.ndarray
    intensity: np.ndarray | None
    stamp_ns: int
    camera: CameraFrame | None = None
    # points before normalisation are `points * scale + offset` (models that project into the camera need metres)
    scale: float = 1.0
    offset: np.ndarray | None = None

    def sensor_points(self) -> np.ndarray:
        """The points in the sensor's frame and metres, as before normalisation."""
        offset = 0.0 if self.offset is None else np.asarray(self.offset, np.float32)
        return self.points * np.float32(self.scale) + offset


def turned_about_sensor(scan: PreparedScan, yaw: float) -> PreparedScan:
    """The prepared scan as the sensor would see it turned by -yaw at the same place: its points turned by yaw
    (radians) about the sensor's vertical axis, in the prepared units (about the sensor, not the centroid that
    normalisation centres on). Camera frames do not turn with it: camera models never take turned scans."""
    R = yaw_matrix(yaw)
    offset = np.zeros(3, np.float32) if scan.offset is None else np.asarray(scan.offset, np.float32)
    shift = (R @ offset - offset) / np.float32(scan.scale)  # (R (p s + o) - o) / s = R p + (R o - o) / s
    return replace(scan, points=(scan.points @ R.T + shift).astype(np.float32), camera=None)


class Preprocessor:
    """Turns a Scan into a PreparedScan according to a PreprocessConfig."""

    def __init__(self, config: PreprocessConfig) -> None:
        self.config = config

    def __call__(self, scan: Scan) -> PreparedScan:
        c = self.config
        rng = np.random.default_rng([c.seed, scan.stamp_ns & 0xFFFFFFFF, (scan.stamp_ns >> 32) & 0xFFFFFFFF])
        points = np.asarray(scan.points, dtype=np.float32)
        intensity = None if scan.intensity is None else np.asarray(scan.intensity, dtype=np.float32)

        keep = crop_mask(points, c.min_range_m, c.max_range_m)
        if c.crop_to_camera and scan.camera is not None:
            from lpr_core.camera import project

            keep &= project(points, scan.camera)[1]
        if c.ground_removal != "none":
            keep[keep] = ~ground_mask(points[keep], c, rng)
        points = points[keep]
        intensity = None if intensity is None else intensity[keep]

        if c.voxel_size_m > 0:
            points, intensity = voxel_downsample(points, intensity, c.voxel_size_m)
        if c.sampling != "none":
            index = sample_indices(points, c.sampling, c.num_points, rng)
            points = points[index]
            intensity = None if intensity is None else intensity[index]

        scale, offset = 1.0, None
        if c.normalize:
            offset = points.mean(axis=0) if len(points) else np.zeros(3, np.float32)
            centred = points - offset
            # the crop range, or more when centring pushed a point beyond it: [-1, 1] without clipping
            scale = max(c.max_range_m, float(np.abs(centred).max(initial=0.0)))
            points = centred / scale
        return PreparedScan(points.astype(np.float32, copy=False), intensity, scan.stamp_ns, scan.camera, scale, offset)


def crop_mask(points: np.ndarray, min_range: float, max_range: float) -> np.ndarray:
    """Points whose horizontal range lies in [min_range, max_range)."""
    r2 = points[:, 0] * points[:, 0] + points[:, 1] * points[:, 1]
    return (r2 >= min_range * min_range) & (r2 < max_range * max_range)


def ground_mask(points: np.ndarray, config: PreprocessConfig, rng: np.random.Generator) -> np.ndarray:
    """True for ground points: a near-horizontal RANSAC plane (fit_ground_plane) applied to all points; when no such
    plane holds 5 % of the points, the height band just above the sensor's ground level."""
    band = points[:, 2] < -config.sensor_height_m + config.ground_band_m
    if config.ground_removal == "band" or len(points) < 3:
        return band
    plane = fit_ground_plane(points, config.ground_distance_m, config.ground_iterations, config.ground_fit_points,
                             config.ground_max_tilt_deg, rng)
    if plane is None:
        return band
    normal, offset = plane
    return np.abs(points @ normal.astype(points.dtype) + np.float32(offset)) < config.ground_distance_m


def fit_ground_plane(points: np.ndarray, distance: float, iterations: int, fit_points: int, max_tilt_deg: float,
                     rng: np.random.Generator) -> tuple[np.ndarray, float] | None:
    """(unit normal with nz > 0, offset) of the plane n.p + offset = 0 with the most points within `distance`,
    among `iterations` hypotheses through three random points whose normal is within max_tilt_deg of vertical,
    scored on a random subset of fit_points points and refined by least squares on its inliers; None when no
    hypothesis holds 5 % of the subset."""
    subset = np.asarray(points)
    if len(subset) > fit_points:  # drawn with replacement: a few repeats do not change the counts, a permutation is slow
        subset = subset[rng.integers(0, len(subset), fit_points)]
    subset = subset.astype(np.float64)
    tri = subset[rng.integers(0, len(subset), (iterations, 3))]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(normals, axis=1)
    usable = length > 1e-9
    normals = normals / np.where(usable, length, 1.0)[:, None]
    normals *= np.where(normals[:, 2] < 0, -1.0, 1.0)[:, None]
    usable &= normals[:, 2] >= np.cos(np.radians(max_tilt_deg))
    if not usable.any():
        return None
    offsets = -np.einsum("ij,ij->i", normals, tri[:, 0])
    inliers = np.abs(subset @ normals[usable].T + offsets[usable]) < distance
    counts = inliers.sum(axis=0)
    best = int(np.argmax(counts))
    if counts[best] < max(3, 0.05 * len(subset)):
        return None
    support = subset[inliers[:, best]]
    centroid = support.mean(axis=0)
    normal = np.linalg.svd(support - centroid, full_matrices=False)[2][-1]
    normal = normal if normal[2] >= 0 else -normal
    if normal[2] < np.cos(np.radians(max_tilt_deg)):  # the refit tipped over: keep the hypothesis
        normal = normals[usable][best]
        return normal, float(offsets[usable][best])
    return normal, float(-normal @ centroid)


def voxel_downsample(points: np.ndarray, intensity: np.ndarray | None, voxel: float) -> tuple[np.ndarray, np.ndarray | None]:
    """One point per occupied voxel: the centroid of its points (and the mean intensity)."""
    if len(points) == 0:
        return points, intensity
    cells = np.floor(points / voxel).astype(np.int64)
    cells -= cells.min(axis=0)
    extent = cells.max(axis=0) + 1
    keys = (cells[:, 0] * extent[1] + cells[:, 1]) * extent[2] + cells[:, 2]  # one int64 per cell: a 1-D unique is fast
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    sums = np.column_stack([np.bincount(inverse, weights=points[:, k], minlength=len(counts)) for k in range(3)])
    out = (sums / counts[:, None]).astype(np.float32)
    if intensity is None:
        return out, None
    isum = np.bincount(inverse, weights=intensity, minlength=len(counts))
    return out, (isum / counts).astype(np.float32)


def sample_indices(points: np.ndarray, mode: Sampling, n: int, rng: np.random.Generator) -> np.ndarray:
    """Indices giving exactly n points: random drop or top-up by repeating points (for raw scans: subsample or
    pad to e.g. 20000), or farthest point sampling (lpr_core.nn.sampling.fps_order: open3d's C++ FPS, started from
    the point farthest from the centroid, so the sample does not depend on the input order).
    An empty input gives no indices."""
    count = len(points)
    if count == 0:
        return np.zeros(0, dtype=np.int64)
    if mode == "fps":
        if count <= n:
            return np.concatenate([np.arange(count), rng.integers(0, count, n - count)])
        from lpr_core.nn.sampling import fps_order  # imports torch: only models that ask for FPS pay for it

        return fps_order(points, n)
    if count >= n:
        return np.sort(rng.choice(count, n, replace=False))
    return np.concatenate([np.arange(count), rng.integers(0, count, n - count)])
