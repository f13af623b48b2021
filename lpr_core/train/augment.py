"""Training augmentation of prepared scans (points keep their count: dropped points are replaced by copies).

The standard set [R LeegoChen/PTC-Net datasets/augmentation.py]: jitter (sigma 0.001, clip 0.002), drop 0-10 % of
points, translation 0.01 N(0, 1), random cuboid erasing (p 0.4), rotation about z, random x/y flips; here the
rotation is a full 360 degrees by default, because single-scan loop closure meets revisits driven in reverse,
which the Oxford protocol's +-5 degrees never shows. Distances are in the prepared points' units (normalised
[-1, 1], or metres scaled by `unit` for metric inputs). Camera models keep their points where the image sees them:
set rotation_deg 0 and flips false there.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from lpr_core.geometry import yaw_matrix
from lpr_core.preprocess import PreparedScan
from lpr_core.typed import from_values


@dataclass(frozen=True)
class AugmentConfig:
    jitter_sigma: float = 0.001
    jitter_clip: float = 0.002
    max_drop: float = 0.1  # drop up to this fraction of points
    translation_sigma: float = 0.01
    erase_probability: float = 0.4  # remove the points of a random cuboid ...
    erase_size: tuple[float, float] = (0.02, 0.33)  # ... whose size is this fraction of the scan's extent
    rotation_deg: float = 180.0  # uniform yaw in [-rotation_deg, rotation_deg]
    flips: bool = True  # random x and y flips
    unit: float = 1.0  # metres per point unit for metric inputs (1 for normalised points)

    @classmethod
    def from_dict(cls, values: dict[str, object]) -> AugmentConfig:
        return from_values(cls, values, "augment")


def augment(scan: PreparedScan, config: AugmentConfig, rng: np.random.Generator) -> PreparedScan:
    """A randomly perturbed copy of a prepared scan (same number of points)."""
    points = scan.points.astype(np.float32, copy=True)
    intensity = None if scan.intensity is None else scan.intensity.copy()
    n = len(points)
    if n == 0:
        return scan
    keep = np.ones(n, dtype=bool)
    if config.max_drop > 0:
        keep &= rng.random(n) >= rng.uniform(0.0, config.max_drop)
    if config.erase_probability > 0 and rng.random() < config.erase_probability:
        low, high = points.min(axis=0), points.max(axis=0)
        size = (high - low) * rng.uniform(*config.erase_size, size=3)
        corner = low + rng.random(3) * np.maximum(high - low - size, 0)
        inside = np.all((points >= corner) & (points <= corner + size), axis=1)
        keep &= ~inside
    if keep.sum() < max(1, n // 2):
        keep[:] = True
    if not keep.all():
        kept = np.flatnonzero(keep)
        refill = rng.choice(kept, n - len(kept))
        order = np.concatenate([kept, refill])
        points = points[order]
        intensity = None if intensity is None else intensity[order]
    unit = config.unit
    if config.jitter_sigma > 0:
        noise = np.clip(rng.normal(0, config.jitter_sigma, points.shape), -config.jitter_clip, config.jitter_clip)
        points += (noise * unit).astype(np.float32)
    if config.translation_sigma > 0:
        points += (rng.normal(0, config.translation_sigma, (1, 3)) * unit).astype(np.float32)
    if config.rotation_deg > 0:
        points = points @ yaw_matrix(np.radians(rng.uniform(-config.rotation_deg, config.rotation_deg))).T
    if config.flips:
        flip = np.where(rng.random(2) < 0.5, -1.0, 1.0).astype(np.float32)
        points[:, :2] *= flip
    return replace(scan, points=points.astype(np.float32), intensity=intensity)
