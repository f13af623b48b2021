"""Scan Context (Kim & Kim, IROS 2018), after the reference code gisbi-kim/scancontext.

A polar bird's-eye grid of num_rings x num_sectors bins out to the crop range (preprocessing.max_range_m); each
bin holds the highest point (z + lidar_height_m; empty bins 0). The ring key (row means) is rotation invariant
and goes into the KD-tree; candidates are re-ranked by 1 - mean cosine similarity of the non-empty column pairs,
taking the best over all circular column shifts, which also gives the yaw between the two scans.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from lpr_core.errors import ConfigError
from lpr_core.models.base import DescriptorModel, ModelParams
from lpr_core.preprocess import PreparedScan, PreprocessConfig

NO_POINT = -1000.0  # marks empty bins while taking the maximum (as in the reference), then set to 0


@dataclass(frozen=True)
class ScanContextParams(ModelParams):
    num_rings: int = 20
    num_sectors: int = 60
    lidar_height_m: float = 2.0  # added to z so that bins hold positive heights
    num_candidates: int = 10  # ring-key nearest neighbours re-ranked by the column-shift distance


class ScanContext(DescriptorModel):
    name = "scan_context"
    Params = ScanContextParams
    params: ScanContextParams

    @classmethod
    def check_preprocessing(cls, params: ModelParams, p: PreprocessConfig) -> None:
        super().check_preprocessing(params, p)
        if p.normalize:
            raise ConfigError("scan_context bins metric ranges and heights: preprocessing.normalize must be false "
                              "(normalised points would all fall in ring 0)")

    @property
    def descriptor_shape(self) -> tuple[int, ...]:
        return (self.params.num_rings, self.params.num_sectors)

    @property
    def key_dim(self) -> int:
        return self.params.num_rings

    def shortlist_size(self, top_k: int) -> int:
        return max(self.params.num_candidates, top_k)

    def describe(self, batch: Sequence[PreparedScan]) -> np.ndarray:
        return np.stack([self.describe_points(s.points) for s in batch]).astype(np.float32)

    def describe_points(self, points: np.ndarray) -> np.ndarray:
        """The num_rings x num_sectors Scan Context of N x 3 points in metres (sensor frame)."""
        p = self.params
        radius = self.preprocessing.max_range_m
        x, y = points[:, 0].astype(np.float64), points[:, 1].astype(np.float64)
        r = np.hypot(x, y)
        inside = r <= radius
        x, y, r = x[inside], y[inside], r[inside]
        z = points[inside, 2].astype(np.float64) + p.lidar_height_m
        theta = np.mod(np.arctan2(y, x), 2 * np.pi)
        # the reference's 1-based ceil(), clamped to [1, n], minus one
        ring = np.clip(np.ceil(r / radius * p.num_rings).astype(np.int64), 1, p.num_rings) - 1
        sector = np.clip(np.ceil(theta / (2 * np.pi) * p.num_sectors).astype(np.int64), 1, p.num_sectors) - 1
        desc = np.full(p.num_rings * p.num_sectors, NO_POINT)
        np.maximum.at(desc, ring * p.num_sectors + sector, z)
        desc[desc == NO_POINT] = 0.0
        return desc.reshape(p.num_rings, p.num_sectors).astype(np.float32)

    def key(self, descriptors: np.ndarray) -> np.ndarray:
        return descriptors.mean(axis=2).astype(np.float32)

    def distance(self, query: np.ndarray, candidates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """1 - mean column cosine over non-empty column pairs, minimised over circular shifts.

        The yaw returned for a candidate is the query's heading minus the candidate's (radians): query column
        j (sensor angle theta_j) looks where the candidate's column j + shift looks.
        """
        candidates = candidates.reshape(-1, *query.shape).astype(np.float64)
        q = query.astype(np.float64)
        qn, q_valid = _unit_columns(q)
        cn, c_valid = _unit_columns(candidates)
        sectors = q.shape[1]
        # cosine of every query column against every candidate column: (M, sectors, sectors)
        cos = np.einsum("rj,mrk->mjk", qn, cn)
        j = np.arange(sectors)
        shifted = (j[None, :] + j[:, None]) % sectors  # [shift, j] -> candidate column j + shift
        sim_sum = cos[:, j[None, :], shifted].sum(axis=2)  # (M, shifts)
        pairs = (q_valid[j][None, None, :] & c_valid[:, shifted]).sum(axis=2)
        dist = np.where(pairs > 0, 1.0 - sim_sum / np.maximum(pairs, 1), 1.0)
        best = np.argmin(dist, axis=1)
        best_dist = dist[np.arange(len(dist)), best]
        shift = np.where(best > sectors // 2, best - sectors, best)
        return best_dist.astype(np.float32), (shift * (2 * np.pi / sectors)).astype(np.float64)


def _unit_columns(desc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Columns scaled to unit length (empty columns stay zero) and which columns are non-empty."""
    norms = np.linalg.norm(desc, axis=-2, keepdims=True)
    valid = norms > 0
    return np.where(valid, desc / np.where(valid, norms, 1.0), 0.0), valid.squeeze(-2)
