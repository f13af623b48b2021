"""Street networks the world is built around: a grid of curved streets meeting at varied angles, or one street that
follows a given path.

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
    def nearest(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """For N x 2 points, about the nearest street: (distance beyond its curb, negative on the road; its sidewalk
        width; the foot point on its centreline, N x 2; the distance to that point; its half width)."""

    def clearance(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For N x 2 points: (distance beyond the nearest curb, negative on the road; sidewalk width there)."""
        clear, sidewalk, *_ = self.nearest(xy)
        return clear, sidewalk

    def ground_lines(self) -> tuple[np.ndarray, np.ndarray]:
        """Extra x and y coordinates the ground mesh needs vertices on (straight curbs become sharp steps)."""
        return np.zeros(0), np.zeros(0)

    def snap_to_edges(self, xy: np.ndarray, tolerance_m: float) -> np.ndarray:
        """Points moved onto the nearest curb or sidewalk edge when within tolerance_m of it (just on their own
        side), so that the ground mesh has sharp curb steps along curved curbs."""
        _, sidewalk, foot, dist, hw = self.nearest(xy)
        return snap_points(xy, foot, dist, hw, sidewalk, tolerance_m)[0]


CURB_EPS_M = 0.01  # half the horizontal width of a curb step in the ground mesh


@dataclass(frozen=True)
class LineWaves:
    """How one family of street lines departs from straight and parallel to an axis: line k is offset sideways by
    shear * s + amplitude[k] * sin(wavenumber[k] * s + phase[k]), s being the coordinate along it. The shear (shared
    by the family, so its lines stay parallel) tilts every junction off the right angle; the waves curve the
    streets. All zeros keep the lines straight."""

    amplitude: np.ndarray
    wavenumber: np.ndarray
    phase: np.ndarray
    shear: float = 0.0

    @classmethod
    def straight(cls, n: int) -> LineWaves:
        return cls(np.zeros(n), np.zeros(n), np.zeros(n))

    def offset(self, k: np.ndarray, s: np.ndarray) -> np.ndarray:
        return self.shear * s + self.amplitude[k] * np.sin(self.wavenumber[k] * s + self.phase[k])


MAX_WAVE_M = 8.0  # a line strays at most this far from its leaning straight line (blocks are >= 40 m across)


class GridRoads(RoadNetwork):
    """A street grid whose lines bend and lean: 'x-line' i runs along y at x = x_lines[i] + offset_i(y), 'y-line' j
    along x at y = y_lines[j] + offset_j(x) (LineWaves). Sideways waves (up to MAX_WAVE_M, wavelengths of 100-300 m:
    bends down to ~35 m radius) curve the streets, and the y-lines lean by up to 22 degrees, so junctions meet at 55-125 degrees;
    each street has its own width. Junction (i, j) is where x-line i meets y-line j."""

    def __init__(self, x_lines: np.ndarray, y_lines: np.ndarray, half_widths: tuple[np.ndarray, np.ndarray],
                 sidewalks: tuple[np.ndarray, np.ndarray], waves: tuple[LineWaves, LineWaves] | None = None) -> None:
        self.x_lines, self.y_lines = np.asarray(x_lines, dtype=np.float64), np.asarray(y_lines, dtype=np.float64)
        self.hw_x, self.hw_y = half_widths
        self.sw_x, self.sw_y = sidewalks
        self.waves = waves or (LineWaves.straight(len(self.x_lines)), LineWaves.straight(len(self.y_lines)))
        self.junctions = self._junctions()
        self.segments = self._segments()

    @classmethod
    def random(cls, rng: np.random.Generator, blocks: int = 40, block_m: tuple[float, float] = (40.0, 75.0),
               curved: bool = True) -> GridRoads:
        """A grid of `blocks` x `blocks` blocks (~2 km across) centred on the origin: line blocks // 2 lies near 0."""
        lines = []
        for _ in range(2):
            gaps = rng.uniform(*block_m, size=blocks)
            pos = np.concatenate([[0.0], np.cumsum(gaps)])
            lines.append(pos - pos[blocks // 2])
        n = blocks + 1
        half_widths = tuple(rng.choice([4.5, 5.5, 6.5, 7.5], p=[0.4, 0.3, 0.2, 0.1], size=n) for _ in range(2))
        sidewalks = tuple(rng.uniform(1.8, 4.0, size=n) for _ in range(2))
        waves = None
        if curved:  # a quarter of the lines stay nearly straight, the rest bend; the y-lines lean by up to 22 degrees
            waves = tuple(LineWaves(np.where(rng.random(n) < 0.25, rng.uniform(0.0, 1.0, n), rng.uniform(3.0, MAX_WAVE_M, n)),
                                    2 * np.pi / rng.uniform(100.0, 300.0, n), rng.uniform(0, 2 * np.pi, n),
                                    float(np.tan(np.radians(rng.uniform(-22.0, 22.0)))) if family else 0.0)
                          for family in range(2))
        return cls(lines[0], lines[1], half_widths, sidewalks, waves)

    # --- geometry of the lines ---------------------------------------------------------------------------------
    def _junctions(self) -> np.ndarray:
        """(len(x_lines), len(y_lines), 2): where each x-line meets each y-line (fixed-point iteration)."""
        wx, wy = self.waves
        i, j = np.meshgrid(np.arange(len(self.x_lines)), np.arange(len(self.y_lines)), indexing="ij")
        x, y = self.x_lines[i].astype(np.float64), self.y_lines[j].astype(np.float64)
        for _ in range(30):
            x = self.x_lines[i] + wx.offset(i, y)
            y = self.y_lines[j] + wy.offset(j, x)
        return np.stack([x, y], axis=-1)

    def intersection(self, i: int, j: int) -> np.ndarray:
        return self.junctions[i, j].copy()

    def line_points(self, family: int, k: int, s: np.ndarray) -> np.ndarray:
        """Points of x-line k (family 0, s = y) or y-line k (family 1, s = x) at the coordinates s along it."""
        s = np.asarray(s, dtype=np.float64)
        kk = np.full(s.shape, k)
        if family == 0:
            return np.column_stack([self.x_lines[k] + self.waves[0].offset(kk, s), s])
        return np.column_stack([s, self.y_lines[k] + self.waves[1].offset(kk, s)])

    def edge(self, a: tuple[int, int], b: tuple[int, int], step_m: float = 0.1) -> np.ndarray:
        """The dense centreline (about step_m apart) of the street from junction a to the adjacent junction b."""
        if a[0] == b[0] and abs(a[1] - b[1]) == 1:
            family, k, axis = 0, a[0], 1
        elif a[1] == b[1] and abs(a[0] - b[0]) == 1:
            family, k, axis = 1, a[1], 0
        else:
            raise ValueError(f"junctions {a} and {b} are not adjacent")
        s0, s1 = self.junctions[a][axis], self.junctions[b][axis]
        n = max(2, int(np.ceil(abs(s1 - s0) * 1.1 / step_m)) + 1)
        return self.line_points(family, k, np.linspace(s0, s1, n))

    def _segments(self) -> list[StreetSegment]:
        segments = []
        for i in range(len(self.x_lines)):  # streets along the x-lines (running along y)
            for j in range(len(self.y_lines) - 1):
                ends = max(self.hw_y[j] + self.sw_y[j], self.hw_y[j + 1] + self.sw_y[j + 1])
                pts = self.edge((i, j), (i, j + 1), step_m=1.0)
                segments.append(StreetSegment(pts, float(self.hw_x[i]), float(self.sw_x[i]), float(ends)))
        for j in range(len(self.y_lines)):  # streets along the y-lines (running along x)
            for i in range(len(self.x_lines) - 1):
                ends = max(self.hw_x[i] + self.sw_x[i], self.hw_x[i + 1] + self.sw_x[i + 1])
                pts = self.edge((i, j), (i + 1, j), step_m=1.0)
                segments.append(StreetSegment(pts, float(self.hw_y[j]), float(self.sw_y[j]), float(ends)))
        return segments

    # --- distances to the curbs --------------------------------------------------------------------------------
    def _nearest_on_family(self, xy: np.ndarray, family: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """For each point, the nearest line of one family: (clearance beyond its curb, its sidewalk width, the
        foot point on its centreline, the distance to that point)."""
        lines, waves = (self.x_lines, self.waves[0]) if family == 0 else (self.y_lines, self.waves[1])
        hw, sw = (self.hw_x, self.sw_x) if family == 0 else (self.hw_y, self.sw_y)
        across, along = (xy[:, 0], xy[:, 1]) if family == 0 else (xy[:, 1], xy[:, 0])
        right = np.searchsorted(lines, across - waves.shear * along)
        best = np.full(len(xy), np.inf)
        out_k = np.zeros(len(xy), dtype=np.int64)
        out_s = along.copy()
        out_d = np.zeros(len(xy))
        for dk in (-1, 0):  # the lines either side (a line strays <= 8 m, lines lie >= 40 m apart: never one further)
            k = np.clip(right + dk, 0, len(lines) - 1)
            amp, wn, ph, shear = waves.amplitude[k], waves.wavenumber[k], waves.phase[k], waves.shear
            s = along.copy()
            for _ in range(3):  # Newton steps to the foot point: (c(s) - p) . c'(s) = 0, with c(s) = (line + offset(s), s)
                sin, cos = np.sin(wn * s + ph), np.cos(wn * s + ph)
                off = lines[k] + shear * s + amp * sin - across
                f1, f2 = shear + amp * wn * cos, -amp * wn * wn * sin
                dg = f1 * f1 + 1.0 + off * f2
                s = s - (off * f1 + s - along) / np.where(np.abs(dg) > 1e-6, dg, 1.0)
            d = np.hypot(lines[k] + shear * s + amp * np.sin(wn * s + ph) - across, s - along)
            clear = d - hw[k]
            better = clear < best
            best = np.where(better, clear, best)
            out_k, out_s, out_d = np.where(better, k, out_k), np.where(better, s, out_s), np.where(better, d, out_d)
        foot_across = lines[out_k] + waves.offset(out_k, out_s)
        foot = np.column_stack([foot_across, out_s]) if family == 0 else np.column_stack([out_s, foot_across])
        return best, sw[out_k], foot, out_d

    def nearest(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        cx, wx, fx, dx = self._nearest_on_family(xy, 0)
        cy, wy, fy, dy = self._nearest_on_family(xy, 1)
        nearer_x = cx <= cy
        clear, dist = np.where(nearer_x, cx, cy), np.where(nearer_x, dx, dy)
        return clear, np.where(nearer_x, wx, wy), np.where(nearer_x[:, None], fx, fy), dist, dist - clear

    def ground_lines(self) -> tuple[np.ndarray, np.ndarray]:
        """The curb lines of straight streets (curved ones are snapped instead)."""
        def edges(lines: np.ndarray, hw: np.ndarray, waves: LineWaves) -> np.ndarray:
            straight = (waves.amplitude == 0) & (waves.shear == 0)
            curbs = np.concatenate([lines[straight] - hw[straight], lines[straight] + hw[straight]])
            return np.concatenate([curbs - CURB_EPS_M, curbs + CURB_EPS_M])

        return edges(self.x_lines, self.hw_x, self.waves[0]), edges(self.y_lines, self.hw_y, self.waves[1])


def snap_points(xy: np.ndarray, foot: np.ndarray, dist: np.ndarray, hw: np.ndarray, sidewalk: np.ndarray,
                tolerance_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Move points lying within tolerance_m of a curb (distance hw from the centreline foot point) or a sidewalk's
    back edge (hw + sidewalk) onto it, just on their own side, along the line from the foot point; also returns
    their new distances from the foot points."""
    away = (xy - foot) / np.maximum(dist, 1e-9)[:, None]
    snapped = dist.copy()
    for edge in (hw, hw + sidewalk):
        near = np.abs(dist - edge) < tolerance_m
        snapped[near] = np.where(dist[near] < edge[near], edge[near] - CURB_EPS_M, edge[near] + CURB_EPS_M)
    moved = snapped != dist
    out = xy.copy()
    out[moved] = foot[moved] + away[moved] * snapped[moved, None]
    return out, snapped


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

    def nearest(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        dist, index = self._tree.query(xy)
        n = len(xy)
        return dist - self.half_width_m, np.full(n, self.sidewalk_m), self.centreline[index], dist, np.full(n, self.half_width_m)
