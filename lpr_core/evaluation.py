"""Ground truth for loop closures: where a trajectory revisits itself, and how reported candidates score.

Protocol (LoGG3D-Net): a query's match must be older than the exclusion window; a reported pair is a true
positive within `tp_radius_m` (3 m), a false positive beyond `fp_radius_m` (20 m), and ignored in between.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class LoopProtocol:
    exclusion_window_s: float = 30.0
    tp_radius_m: float = 3.0
    fp_radius_m: float = 20.0


def revisit_mask(positions: np.ndarray, stamps_ns: np.ndarray, protocol: LoopProtocol = LoopProtocol()) -> np.ndarray:
    """For each frame: True when an older frame (beyond the exclusion window) lies within tp_radius_m."""
    positions = np.asarray(positions, dtype=np.float64)
    stamps_s = np.asarray(stamps_ns, dtype=np.float64) * 1e-9
    tree = cKDTree(positions)
    mask = np.zeros(len(positions), dtype=bool)
    for i, neighbours in enumerate(tree.query_ball_point(positions, protocol.tp_radius_m)):
        mask[i] = any(stamps_s[j] < stamps_s[i] - protocol.exclusion_window_s for j in neighbours)
    return mask


def revisit_segments(mask: np.ndarray) -> list[tuple[int, int]]:
    """Runs of consecutive revisit frames as (first, last) index pairs: one per revisit of a place."""
    segments: list[tuple[int, int]] = []
    start = None
    for i, flag in enumerate(np.append(mask, False)):
        if flag and start is None:
            start = i
        elif not flag and start is not None:
            segments.append((start, i - 1))
            start = None
    return segments
