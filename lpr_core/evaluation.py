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


@dataclass(frozen=True)
class LoopScores:
    """How reported loop closures compare with ground truth."""

    true_positives: int
    false_positives: int
    ignored: int  # matches between tp_radius_m and fp_radius_m
    revisits: int  # query frames that have a true revisit
    found_revisits: int  # of those, how many got a true-positive candidate

    @property
    def precision(self) -> float:
        reported = self.true_positives + self.false_positives
        return self.true_positives / reported if reported else float("nan")

    @property
    def recall(self) -> float:
        return self.found_revisits / self.revisits if self.revisits else float("nan")

    def text(self) -> str:
        return (
            f"{self.true_positives} true / {self.false_positives} false loop closures ({self.ignored} in the 3-20 m band), "
            f"precision {self.precision:.3f}, recall {self.recall:.3f} ({self.found_revisits} of {self.revisits} revisit frames)"
        )


def score_candidates(
    pairs_ns: np.ndarray,
    query_stamps_ns: np.ndarray,
    gt_stamps_ns: np.ndarray,
    gt_positions: np.ndarray,
    protocol: LoopProtocol = LoopProtocol(),
) -> LoopScores:
    """Score (query_stamp_ns, match_stamp_ns) pairs against a ground-truth trajectory.

    query_stamps_ns: the stamps of every frame that was queried (the keyframes), for recall: a revisit frame
    is one with an older ground-truth neighbour within tp_radius_m beyond the exclusion window.
    """
    gt_stamps_ns = np.asarray(gt_stamps_ns, dtype=np.int64)

    def position(stamps: np.ndarray) -> np.ndarray:
        return np.asarray(gt_positions)[_nearest(gt_stamps_ns, stamps)]

    pairs_ns = np.asarray(pairs_ns, dtype=np.int64).reshape(-1, 2)
    gaps = np.linalg.norm(position(pairs_ns[:, 0]) - position(pairs_ns[:, 1]), axis=1) if len(pairs_ns) else np.zeros(0)
    tp = gaps < protocol.tp_radius_m
    fp = gaps > protocol.fp_radius_m
    query_stamps_ns = np.asarray(query_stamps_ns, dtype=np.int64)
    revisit = revisit_mask(position(query_stamps_ns), query_stamps_ns, protocol)
    # the queried frame of each true positive (stamps that went through float seconds are off by nanoseconds)
    found = np.zeros(len(query_stamps_ns), dtype=bool)
    if len(query_stamps_ns) and tp.any():
        found[_nearest(query_stamps_ns, pairs_ns[tp, 0])] = True
    found_revisits = int((found & revisit).sum())
    return LoopScores(int(tp.sum()), int(fp.sum()), int((~tp & ~fp).sum()), int(revisit.sum()), found_revisits)


def _nearest(reference: np.ndarray, stamps: np.ndarray) -> np.ndarray:
    """Index into `reference` of the stamp nearest each of `stamps`."""
    order = np.argsort(reference)
    ordered = reference[order]
    i = np.clip(np.searchsorted(ordered, stamps), 1, max(len(ordered) - 1, 1))
    if len(ordered) == 1:
        return np.zeros(len(stamps), dtype=np.int64)
    nearer = np.where(np.abs(ordered[i - 1] - stamps) <= np.abs(ordered[i] - stamps), i - 1, i)
    return order[nearer]
