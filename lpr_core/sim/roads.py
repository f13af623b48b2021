"""Street networks the world is built around: a jittered grid of streets, or one street that follows a given path.

Both answer one question for any ground point: how far beyond the nearest curb it lies (negative on the road),
which places the curbs, sidewalks, buildings, trees and parked cars, and keeps everything off the road.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class StreetSegment:
    """A stretch of street (between junctions, or a chunk of a path), lined on each side in one style."""

    points: np.ndarray  # K x 2 centreline, K >= 2
    half_width_m: float  # centreline to curb
    sidewalk_m: float
    clear_ends_m: float = 0.0  # keep parking and crossings this far from each end (the junction)
    arc: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        steps = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        object.__setattr__(self, "arc", np.concatenate([[0.0], np.cumsum(steps)]))

    @property
    def length(self) -> float:
        return float(self.arc[-1])

    def frame(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centreline points and unit tangents at arc lengths u (n,) -> (n x 2, n x 2). Left normal = (-t_y, t_x)."""
        u = np.clip(np.asarray(u, dtype=np.float64), 0.0, self.length)
        p = np.column_stack([np.interp(u, self.arc, self.points[:, k]) for k in range(2)])
        i = np.clip(np.searchsorted(self.arc, u, side="right") - 1, 0, len(self.points) - 2)
        t = self.points[i + 1] - self.points[i]
        return p, t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)


class RoadNetwork(ABC):
    """Streets as segments, plus the signed distance beyond the nearest curb."""

    segments: list[StreetSegment]

    @abstractmethod
    def clearance(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For N x 2 points: (distance beyond the nearest curb, negative on the road; sidewalk width there)."""

    def ground_lines(self) -> tuple[np.ndarray, np.ndarray]:
        """Extra x and y coordinates the ground mesh needs vertices on (straight curbs become sharp steps)."""
        return np.zeros(0), np.zeros(0)

    def snap_to_edges(self, xy: np.ndarray, tolerance_m: float) -> np.ndarray:
        """Ground-mesh vertices moved onto the nearest curb or sidewalk edge when within tolerance_m of it (just on
        their own side), so that curved curbs are sharp steps and edges smooth; grids need no snapping."""
        return xy


CURB_EPS_M = 0.01  # half the horizontal width of a curb step in the ground mesh


class GridRoads(RoadNetwork):
    """Streets along x = x_lines[i] and y = y_lines[j], blocks of varied size, each street its own width."""

    def __init__(self, x_lines: np.ndarray, y_lines: np.ndarray, half_widths: tuple[np.ndarray, np.ndarray],
                 sidewalks: tuple[np.ndarray, np.ndarray]) -> None:
        self.x_lines, self.y_lines = np.asarray(x_lines, dtype=np.float64), np.asarray(y_lines, dtype=np.float64)
        self.hw_x, self.hw_y = half_widths
        self.sw_x, self.sw_y = sidewalks
        self.segments = self._segments()

    @classmethod
    def random(cls, rng: np.random.Generator, blocks: int = 40, block_m: tuple[float, float] = (40.0, 75.0)) -> GridRoads:
        """A grid of `blocks` x `blocks` blocks (~2 km across) centred on the origin: line blocks // 2 lies at 0."""
        lines = []
        for _ in range(2):
            gaps = rng.uniform(*block_m, size=blocks)
            pos = np.concatenate([[0.0], np.cumsum(gaps)])
            lines.append(pos - pos[blocks // 2])
        n = blocks + 1
        half_widths = tuple(rng.choice([4.5, 5.5, 6.5, 7.5], p=[0.25, 0.35, 0.25, 0.15], size=n) for _ in range(2))
        sidewalks = tuple(rng.uniform(2.0, 4.5, size=n) for _ in range(2))
        return cls(lines[0], lines[1], half_widths, sidewalks)

    def intersection(self, i: int, j: int) -> np.ndarray:
        return np.array([self.x_lines[i], self.y_lines[j]])

    def _segments(self) -> list[StreetSegment]:
        segments = []
        for i, x in enumerate(self.x_lines):  # streets running along y
            for j in range(len(self.y_lines) - 1):
                ends = max(self.hw_y[j] + self.sw_y[j], self.hw_y[j + 1] + self.sw_y[j + 1])
                pts = np.array([[x, self.y_lines[j]], [x, self.y_lines[j + 1]]])
                segments.append(StreetSegment(pts, float(self.hw_x[i]), float(self.sw_x[i]), float(ends)))
        for j, y in enumerate(self.y_lines):  # streets running along x
            for i in range(len(self.x_lines) - 1):
                ends = max(self.hw_x[i] + self.sw_x[i], self.hw_x[i + 1] + self.sw_x[i + 1])
                pts = np.array([[self.x_lines[i], y], [self.x_lines[i + 1], y]])
                segments.append(StreetSegment(pts, float(self.hw_y[j]), float(self.sw_y[j]), float(ends)))
        return segments

    @staticmethod
    def _axis_clearance(coord: np.ndarray, lines: np.ndarray, hw: np.ndarray, sw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Clearance to the nearer of the two streets either side of each coordinate (the lines are sorted)."""
        right = np.clip(np.searchsorted(lines, coord), 1, len(lines) - 1)
        candidates = np.stack([right - 1, right], axis=1)
        s = np.abs(coord[:, None] - lines[candidates]) - hw[candidates]
        k = candidates[np.arange(len(coord)), np.argmin(s, axis=1)]
        return np.abs(coord - lines[k]) - hw[k], sw[k]

    def clearance(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        sx, wx = self._axis_clearance(xy[:, 0], self.x_lines, self.hw_x, self.sw_x)
        sy, wy = self._axis_clearance(xy[:, 1], self.y_lines, self.hw_y, self.sw_y)
        nearer_x = sx <= sy
        return np.where(nearer_x, sx, sy), np.where(nearer_x, wx, wy)

    def ground_lines(self) -> tuple[np.ndarray, np.ndarray]:
        def edges(lines: np.ndarray, hw: np.ndarray) -> np.ndarray:
            curbs = np.concatenate([lines - hw, lines + hw])
            return np.concatenate([curbs - CURB_EPS_M, curbs + CURB_EPS_M])

        return edges(self.x_lines, self.hw_x), edges(self.y_lines, self.hw_y)


class PathRoads(RoadNetwork):
    """One street whose centreline is a given path (e.g. a real KITTI drive); repeated passes share the road."""

    def __init__(self, centreline: np.ndarray, half_width_m: float, sidewalk_m: float, segment_m: float = 120.0) -> None:
        self.centreline = np.asarray(centreline, dtype=np.float64)
        self.half_width_m, self.sidewalk_m = float(half_width_m), float(sidewalk_m)
        self._tree = cKDTree(self.centreline)
        self.segments = self._segments(segment_m)

    def _first_pass(self, min_gap_m: float = 40.0, radius_m: float = 8.0) -> np.ndarray:
        """True for centreline samples not lying on road an earlier part of the path already covered."""
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.centreline, axis=0), axis=1))])
        first = np.ones(len(self.centreline), dtype=bool)
        for i, near in enumerate(self._tree.query_ball_point(self.centreline, radius_m)):
            first[i] = not any(arc[j] < arc[i] - min_gap_m for j in near)
        return first

    def _segments(self, segment_m: float) -> list[StreetSegment]:
        first = self._first_pass()
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.centreline, axis=0), axis=1))])
        segments, start = [], None
        for i in range(len(first) + 1):
            run_ends = i == len(first) or not first[i] or (start is not None and arc[i] - arc[start] >= segment_m)
            if start is not None and run_ends:
                if i - start >= 2:
                    segments.append(StreetSegment(self.centreline[start:i], self.half_width_m, self.sidewalk_m))
                start = None
            if i < len(first) and first[i] and start is None:
                start = i
        return segments

    def clearance(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        dist, _ = self._tree.query(xy)
        return dist - self.half_width_m, np.full(len(xy), self.sidewalk_m)

    def snap_to_edges(self, xy: np.ndarray, tolerance_m: float) -> np.ndarray:
        dist, nearest = self._tree.query(xy)
        centre = self.centreline[nearest]
        away = (xy - centre) / np.maximum(dist, 1e-9)[:, None]
        snapped = dist.copy()
        for edge in (self.half_width_m, self.half_width_m + self.sidewalk_m):
            near = np.abs(dist - edge) < tolerance_m
            snapped[near] = np.where(dist[near] < edge, edge - CURB_EPS_M, edge + CURB_EPS_M)
        return centre + away * snapped[:, None]
