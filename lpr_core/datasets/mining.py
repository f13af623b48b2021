"""Positives and negatives from poses: which scans show the same place.

Within a group (one coordinate frame), two scans are positives when their positions are closer than positive_m,
negatives when farther than negative_m; in between they are neither (the margin that estimated poses need).
Scans of different groups are always negatives. Odometry-only poses drift: `max_positive_gap_s` keeps positives
to scans close in time (0: any time) for pseudo-labelled data.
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
        self.positions = np.concatenate([seq.positions for seq in self.sequences]) if self.samples else np.zeros((0, 3))
        self.stamps_s = np.concatenate([seq.stamps_ns * 1e-9 for seq in self.sequences]) if self.samples else np.zeros(0)
        groups = [seq.group for seq in self.sequences]
        self.group_of = np.array([groups.index(seq.group) for seq in self.sequences for _ in range(len(seq))], dtype=np.int64)
        self.max_gap_s, self.min_gap_s = max_positive_gap_s, min_positive_gap_s
        self._trees = {g: (np.flatnonzero(self.group_of == g), cKDTree(self.positions[self.group_of == g]))
                       for g in np.unique(self.group_of)}

    def __len__(self) -> int:
        return len(self.samples)

    def positives(self, i: int) -> np.ndarray:
        """Global indices of the positives of sample i (not i itself)."""
        members, tree = self._trees[int(self.group_of[i])]
        found = members[tree.query_ball_point(self.positions[i], self.positive_m)]
        gap = np.abs(self.stamps_s[found] - self.stamps_s[i])
        keep = (found != i) & (gap >= self.min_gap_s)
        if self.max_gap_s > 0:
            keep &= gap <= self.max_gap_s
        return np.sort(found[keep])

    def pair_masks(self, indices: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        """For a batch of global indices: (positive mask, negative mask), each B x B bool, diagonal False."""
        idx = np.asarray(indices, dtype=np.int64)
        same_group = self.group_of[idx][:, None] == self.group_of[idx][None, :]
        distance = np.linalg.norm(self.positions[idx][:, None] - self.positions[idx][None, :], axis=-1)
        gap = np.abs(self.stamps_s[idx][:, None] - self.stamps_s[idx][None, :])
        positive = same_group & (distance < self.positive_m) & (gap >= self.min_gap_s)
        if self.max_gap_s > 0:
            positive &= gap <= self.max_gap_s
        negative = ~same_group | (distance > self.negative_m)
        eye = np.eye(len(idx), dtype=bool)
        return positive & ~eye, negative & ~eye

    def batches(self, batch_size: int, rng: np.random.Generator, pairs_per_anchor: int = 1) -> list[list[int]]:
        """One epoch of batches: each anchor (with at least one positive) brings `pairs_per_anchor` random positives,
        so every element has a positive in its batch; anchors are shuffled and each appears once as anchor."""
        anchors = [i for i in rng.permutation(len(self)) if len(self.positives(int(i)))]
        group = 1 + pairs_per_anchor
        per_batch = max(1, batch_size // group)
        out = []
        for start in range(0, len(anchors) - per_batch + 1, per_batch):
            batch: list[int] = []
            for a in anchors[start:start + per_batch]:
                positives = self.positives(int(a))
                batch += [int(a), *(int(p) for p in rng.choice(positives, size=pairs_per_anchor, replace=True))]
            out.append(batch)
        return out
