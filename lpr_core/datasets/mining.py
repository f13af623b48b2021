"""Positives and negatives from poses: which scans show the same place.

Within a group (one coordinate frame), two scans are positives when their positions are closer than positive_m,
negatives when farther than negative_m; in between they are neither (the margin that estimated poses need).
Scans of different groups are always negatives. Odometry-only poses drift: a sequence's max_positive_gap_s keeps
its positives to scans close in time, and its drift_fraction widens the margin of a pair by that fraction of the
distance driven between the two scans (a revisit after 500 m with 2 % drift needs 10 m more to be a negative).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from lpr_core.datasets.base import PlaceSequence


@dataclass(frozen=True)
class Sample:
    sequence: int
    index: int


class PlaceIndex:
    """Every scan of some sequences, with pose-based positives and a pair mask for batches."""

    def __init__(self, sequences: Sequence[PlaceSequence], positive_m: float, negative_m: float,
                 max_positive_gap_s: float = 0.0, min_positive_gap_s: float = 0.0) -> None:
        if not 0 < positive_m < negative_m:
            raise ValueError(f"need 0 < positive_m < negative_m, got {positive_m}, {negative_m}")
        self.sequences = list(sequences)
        self.positive_m, self.negative_m = positive_m, negative_m
        self.samples = [Sample(s, i) for s, seq in enumerate(self.sequences) for i in range(len(seq))]
        self.sequence_of = np.array([s.sequence for s in self.samples], dtype=np.int64)
        self.positions = np.concatenate([seq.positions for seq in self.sequences]) if self.samples else np.zeros((0, 3))
        self.stamps_s = np.concatenate([seq.stamps_ns * 1e-9 for seq in self.sequences]) if self.samples else np.zeros(0)
        groups = [seq.group for seq in self.sequences]
        self.group_of = np.array([groups.index(seq.group) for seq in self.sequences for _ in range(len(seq))], dtype=np.int64)
        self.max_gap_s, self.min_gap_s = max_positive_gap_s, min_positive_gap_s
        per_sample = [(seq.max_positive_gap_s, seq.drift_fraction, self._travelled(seq)) for seq in self.sequences]
        self.gap_of = np.concatenate([np.full(len(seq), g) for seq, (g, _, _) in zip(self.sequences, per_sample, strict=True)])
        self.drift_of = np.concatenate([np.full(len(seq), d) for seq, (_, d, _) in zip(self.sequences, per_sample, strict=True)])
        self.travelled = np.concatenate([t for _, _, t in per_sample]) if self.samples else np.zeros(0)
        self._trees = {g: (np.flatnonzero(self.group_of == g), cKDTree(self.positions[self.group_of == g]))
                       for g in np.unique(self.group_of)}

    def __len__(self) -> int:
        return len(self.samples)

    @staticmethod
    def _travelled(seq: PlaceSequence) -> np.ndarray:
        steps = np.linalg.norm(np.diff(seq.positions, axis=0), axis=1) if len(seq) > 1 else np.zeros(0)
        return np.concatenate([[0.0], np.cumsum(steps)])

    def _gap_limit(self, gap_a: np.ndarray, gap_b: np.ndarray) -> np.ndarray:
        """The positive time-gap limit of pairs: the smallest positive of the index's and both samples' limits."""
        limits = np.stack(np.broadcast_arrays(np.float64(self.max_gap_s), gap_a, gap_b))
        limits = np.where(limits > 0, limits, np.inf)
        return limits.min(axis=0)

    def positives(self, i: int) -> np.ndarray:
        """Global indices of the positives of sample i (not i itself)."""
        members, tree = self._trees[int(self.group_of[i])]
        found = members[tree.query_ball_point(self.positions[i], self.positive_m)]
        gap = np.abs(self.stamps_s[found] - self.stamps_s[i])
        keep = (found != i) & (gap >= self.min_gap_s) & (gap <= self._gap_limit(self.gap_of[i], self.gap_of[found]))
        return np.sort(found[keep])

    def pair_masks(self, indices: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        """For a batch of global indices: (positive mask, negative mask), each B x B bool, diagonal False."""
        idx = np.asarray(indices, dtype=np.int64)
        same_group = self.group_of[idx][:, None] == self.group_of[idx][None, :]
        distance = np.linalg.norm(self.positions[idx][:, None] - self.positions[idx][None, :], axis=-1)
        gap = np.abs(self.stamps_s[idx][:, None] - self.stamps_s[idx][None, :])
        positive = same_group & (distance < self.positive_m) & (gap >= self.min_gap_s)
        positive &= gap <= self._gap_limit(self.gap_of[idx][:, None], self.gap_of[idx][None, :])
        drift = np.maximum(self.drift_of[idx][:, None], self.drift_of[idx][None, :])
        driven = np.abs(self.travelled[idx][:, None] - self.travelled[idx][None, :])
        same_sequence = self.sequence_of[idx][:, None] == self.sequence_of[idx][None, :]
        margin = self.negative_m + np.where(same_sequence, drift * driven, 0.0)
        negative = ~same_group | (distance > margin)
        eye = np.eye(len(idx), dtype=bool)
        return positive & ~eye, negative & ~eye

    def batches(self, batch_size: int, rng: np.random.Generator, pairs_per_anchor: int = 1,
                one_sequence: bool = False) -> list[list[int]]:
        """One epoch of batches: each anchor (with at least one positive) brings `pairs_per_anchor` random positives,
        so every element has a positive in its batch; anchors are shuffled and each appears once as anchor.
        one_sequence: each batch's anchors come from one sequence, so its negatives are other places of the same
        drive, not other drives (which a network can tell apart by their sensor and mount alone)."""
        anchors = [int(i) for i in rng.permutation(len(self)) if len(self.positives(int(i)))]
        group = 1 + pairs_per_anchor
        per_batch = max(1, batch_size // group)
        pools = [[a for a in anchors if self.sequence_of[a] == s] for s in range(len(self.sequences))] if one_sequence \
            else [anchors]
        chunks = [pool[start:start + per_batch] for pool in pools for start in range(0, len(pool) - per_batch + 1, per_batch)]
        out = []
        for k in (rng.permutation(len(chunks)) if one_sequence else range(len(chunks))):
            batch: list[int] = []
            for a in chunks[k]:
                positives = self.positives(a)
                batch += [a, *(int(p) for p in rng.choice(positives, size=pairs_per_anchor, replace=True))]
            out.append(batch)
        return out
