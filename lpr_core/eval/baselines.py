"""The references `lpr eval` runs beside every learned model: a trivial range-height histogram and MapClosures.

- RangeHeightHistogram: a fixed-size 2-D histogram of horizontal range x height of a model's preprocessed points
  (back in metres), L2-normalised and flattened, compared by L2. It knows nothing but the distribution of points
  around the sensor: what a network must beat to have learned anything.
- MapClosures (PRBonn, PyPI map-closures) matches local maps, not scans: KISS-ICP odometry deskews and registers
  every scan, the scans are accumulated into a local map until the sensor has moved `map_length_m` from the map's
  origin (the reference pipeline's 100 m), and each finished map's density-image ORB features are matched against
  all earlier maps but the last three. Each scan of a map inherits that map's closures: its match is the scan of
  a reference map that a closure's alignment puts within gate_m of it (the most inliers first), scored by the
  inlier count. Its time per scan is everything it needs: odometry, map building and matching.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from lpr_core.datasets.base import PlaceSequence
from lpr_core.models.base import DescriptorModel, ModelParams, l2_distance
from lpr_core.preprocess import PreparedScan

# MapClosures' distances are 1 / (1 + inliers) <= 1/3. A scan without a closure gets this at some older scan (the
# metrics need one per scan); the runner drops PR points at this distance, so such scans count as never reported.
NO_MATCH_DISTANCE = 2.0


@dataclass(frozen=True)
class HistogramParams(ModelParams):
    range_bins: int = 20  # over [0, preprocessing.max_range_m]
    height_bins: int = 16  # over [min_height_m, max_height_m], relative to the sensor
    min_height_m: float = -3.0
    max_height_m: float = 5.0


class RangeHeightHistogram(DescriptorModel):
    """The trivial baseline: where the preprocessed points lie in (range, height), nothing else."""

    name = "range_height_histogram"
    Params = HistogramParams
    params: HistogramParams

    @property
    def descriptor_shape(self) -> tuple[int, ...]:
        return (self.params.range_bins * self.params.height_bins,)

    @property
    def key_dim(self) -> int:
        return self.descriptor_shape[0]

    def describe(self, batch: Sequence[PreparedScan]) -> np.ndarray:
        return np.stack([self.histogram(s) for s in batch]).astype(np.float32)

    def histogram(self, prepared: PreparedScan) -> np.ndarray:
        """The L2-normalised, flattened range x height histogram of one prepared scan (in metres)."""
        p = self.params
        offset = np.zeros(3) if prepared.offset is None else np.asarray(prepared.offset, np.float64)
        points = np.asarray(prepared.points, np.float64) * prepared.scale + offset
        r = np.hypot(points[:, 0], points[:, 1])
        z = np.clip(points[:, 2], p.min_height_m, p.max_height_m)
        counts, _, _ = np.histogram2d(r, z, bins=(p.range_bins, p.height_bins),
                                      range=((0.0, self.preprocessing.max_range_m), (p.min_height_m, p.max_height_m)))
        norm = np.linalg.norm(counts)
        return (counts / norm if norm > 0 else counts).reshape(-1)

    def key(self, descriptors: np.ndarray) -> np.ndarray:
        return descriptors.reshape(len(descriptors), -1).astype(np.float32)

    def distance(self, query: np.ndarray, candidates: np.ndarray) -> tuple[np.ndarray, None]:
        return l2_distance(query, candidates)


@dataclass
class MapClosuresOutcome:
    """What MapClosures found on one sequence, as a scan x scan distance matrix for lpr_core.eval.metrics."""

    distance: np.ndarray  # N x N: 1 / (1 + inliers) at each scan's match, NO_MATCH_DISTANCE at a wrong scan otherwise
    seconds: float  # odometry + local maps + matching, all scans
    maps: int
    closures: int  # map pairs with a closure candidate (more than two RANSAC inliers)
    map_spans: list[tuple[int, int]] = field(default_factory=list)  # [first, last + 1) scans of each local map

    @property
    def ms_per_scan(self) -> float:
        return 1000.0 * self.seconds / max(self.distance.shape[0], 1)


def map_closures_sequence(sequence: PlaceSequence, map_length_m: float = 100.0, exclusion_window_s: float = 30.0,
                          gate_m: float = 3.0, progress: bool = True) -> MapClosuresOutcome:
    """Run MapClosures over a sequence the way its reference pipeline does (KISS-ICP with 1 m voxels and 100 m
    range, a new local map every map_length_m of travel) and give each scan its best match older than the
    exclusion window (see _scan_matches)."""
    from kiss_icp.kiss_icp import KissICP
    from map_closures.config import MapClosuresConfig
    from map_closures.map_closures import MapClosures
    from map_closures.voxel_map import VoxelMap
    from tqdm import tqdm

    from lpr_core.datasets.bag import kiss_icp_config, kiss_icp_frame

    kiss_config = kiss_icp_config({"voxel_size": 1.0, "max_range": 100.0})
    odometry = KissICP(kiss_config)
    closure_config = MapClosuresConfig()
    matcher = MapClosures(closure_config)
    local_map = VoxelMap(closure_config.density_map_resolution, kiss_config.data.max_range)
    n = len(sequence)
    odom = np.zeros((n, 4, 4))
    map_pose, start = np.eye(4), 0
    spans: list[tuple[int, int]] = []
    origins: list[np.ndarray] = []
    found: list[list[tuple[int, int, np.ndarray]]] = []  # per query map: (reference map, inliers, T_query_reference)
    seconds = 0.0
    for i in tqdm(range(n), desc=f"map_closures {sequence.name}", unit="scan", file=sys.stderr, disable=not progress,
                  dynamic_ncols=True, leave=False):
        scan = sequence.scan(i)
        t0 = time.perf_counter()
        deskewed, _ = odometry.register_frame(*kiss_icp_frame(scan))
        odom[i] = odometry.last_pose
        frame_to_map = np.linalg.inv(map_pose) @ odom[i]
        local_map.integrate_frame(np.asarray(deskewed), frame_to_map)
        if np.linalg.norm(frame_to_map[:3, 3]) > map_length_m or i == n - 1:
            map_id = len(spans)
            candidates = matcher.get_top_k_closures(map_id, local_map.point_cloud(), -1)
            found.append([(int(c.source_id), int(c.number_of_inliers), np.asarray(c.pose)) for c in candidates])
            spans.append((start, i + 1))
            origins.append(map_pose.copy())
            # the reference pipeline carries the points near the sensor over into the next map
            local_map.remove_far_away_points(frame_to_map[:3, 3])
            kept = local_map.point_cloud()
            local_map.clear()
            local_map.integrate_frame(kept, np.linalg.inv(odom[i]) @ map_pose)
            map_pose, start = odom[i].copy(), i
        seconds += time.perf_counter() - t0
    distance = _scan_matches(sequence, odom, spans, origins, found, exclusion_window_s, gate_m)
    return MapClosuresOutcome(distance, seconds, len(spans), sum(len(f) for f in found), spans)


def _scan_matches(sequence: PlaceSequence, odom: np.ndarray, spans: list[tuple[int, int]], origins: list[np.ndarray],
                  found: list[list[tuple[int, int, np.ndarray]]], window_s: float, gate_m: float) -> np.ndarray:
    """Each scan's match from its map's closures. A map closure aligns two local maps that overlap, which they do
    tens of metres apart; it names a revisit of a scan only where its alignment puts the scan within gate_m of a
    reference-map scan older than the window (MapClosures' own estimate, no ground truth). Of those, the closure
    with the most inliers gives the match and its score. A scan without one gets NO_MATCH_DISTANCE at the older
    scan farthest away (by the sequence's poses): a placeholder that the runner's PR curve leaves out."""
    n = len(sequence)
    stamps_s = np.asarray(sequence.stamps_ns, np.float64) * 1e-9
    distance = np.full((n, n), np.inf)
    for q, (first, last) in enumerate(spans):
        for i in range(first, last):
            local_i = np.linalg.inv(origins[q]) @ odom[i]
            best: tuple[int, int] | None = None  # (scan, inliers)
            for ref, inliers, T in found[q]:
                older = [j for j in range(*spans[ref]) if stamps_s[j] < stamps_s[i] - window_s]
                if not older or (best is not None and inliers <= best[1]):
                    continue
                where = (np.linalg.inv(T) @ local_i)[:3, 3]
                gaps = np.linalg.norm((np.linalg.inv(origins[ref])[None] @ odom[older])[:, :3, 3] - where, axis=1)
                if gaps.min() <= gate_m:
                    best = (older[int(np.argmin(gaps))], inliers)
            if best is not None:
                distance[i, best[0]] = 1.0 / (1.0 + best[1])
                continue
            older_all = np.flatnonzero(stamps_s < stamps_s[i] - window_s)
            if len(older_all):
                gaps = np.linalg.norm(sequence.positions[older_all] - sequence.positions[i], axis=1)
                distance[i, older_all[int(np.argmax(gaps))]] = NO_MATCH_DISTANCE
    return distance
