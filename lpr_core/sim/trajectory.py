"""Drives with revisits: the default tour over four blocks (revisits in the same and the opposite heading, each more
than 30 s after the first pass), laps around a block, a figure-eight over two blocks, an out-and-back drive whose
return leg revisits every place in the opposite direction, or a real KITTI path (poses.txt).

A route is a list of junctions turned into a smooth centreline along the (curved) streets between them (~7 m
radius at turns, a bulb for a U-turn); the vehicle keeps a little right of it, wanders around that line by a few
decimetres, and slows in turns, so that no revisit repeats a pose exactly.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter1d

from lpr_core.errors import ConfigError, FileFormatError
from lpr_core.sim.config import TRAJECTORY_NAMES
from lpr_core.sim.roads import GridRoads

TURN_RADIUS_M = 7.0
UTURN_RADIUS_M = 4.5
LANE_OFFSET_M = 0.8  # the vehicle drives this far right of the street's centreline
WANDER_M = 0.25  # amplitude of the slow lateral wander about the lane
STEP_M = 0.1  # resolution of dense centrelines

_DIRECTIONS = ((1, 0), (0, 1), (-1, 0), (0, -1))  # east, north, west, south in grid index steps


@dataclass(frozen=True)
class Trajectory:
    """Vehicle positions and headings at each scan stamp (plus one more, to interpolate the last sweep)."""

    name: str
    xy: np.ndarray  # (n + 1) x 2
    yaw: np.ndarray  # (n + 1,), unwrapped
    centreline: np.ndarray  # dense centreline (M x 2) of the route the vehicle follows


def parse_trajectory(spec: str) -> tuple[str, Path | None]:
    """'loop' | 'figure8' | 'reverse' | 'kitti:PATH' -> (kind, poses path)."""
    if spec.startswith("kitti:"):
        path = Path(spec[len("kitti:"):])
        if not path.is_file():
            raise ConfigError(f"trajectory {spec!r}: no KITTI poses file at {path}")
        return "kitti", path
    if spec not in TRAJECTORY_NAMES:
        raise ConfigError(f"unknown trajectory {spec!r}; choose from {', '.join(TRAJECTORY_NAMES)}")
    return spec, None


# --- routes on a street grid ---------------------------------------------------------------------------------------
def grid_route(roads: GridRoads, kind: str, length_m: float, rng: np.random.Generator) -> np.ndarray:
    """A dense centreline (M x 2) of at least length_m for 'tour', 'loop', 'figure8' or 'reverse' on the grid."""
    c = len(roads.x_lines) // 2 - 1  # the four blocks around the origin have corners c..c+2

    def perimeter(b: tuple[int, int]) -> float:
        i, j = b
        return _route_length(roads, [(i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1), (i, j)])

    if kind == "tour":
        junctions = _tour(roads, c, length_m)
    elif kind == "loop":  # laps around the smallest central block, so that a short drive already closes the loop
        i, j = min([(c + di, c + dj) for di in (0, 1) for dj in (0, 1)], key=perimeter)
        lap = [(i + 1, j), (i + 1, j + 1), (i, j + 1), (i, j)]
        if rng.random() < 0.5:  # clockwise instead
            lap = [(i, j), (i, j + 1), (i + 1, j + 1), (i + 1, j)]
        junctions = _laps(roads, [lap[-1]], lap, length_m)
    elif kind == "figure8":  # two diagonal blocks, crossing straight through their shared corner (i+1, j+1)
        i, j = c, c
        lap = [(i + 1, j + 1), (i + 1, j + 2), (i + 2, j + 2), (i + 2, j + 1), (i + 1, j + 1), (i, j + 1), (i, j), (i + 1, j)]
        junctions = _laps(roads, [(i + 1, j)], lap, length_m)
    elif kind == "reverse":  # out along a random walk, U-turn at the junction nearest half way, back the same way
        start = (c + 1, c + 1)
        heading = int(rng.integers(4))
        walk = _random_walk(roads, start, heading, 0.5 * length_m, rng)
        back = walk[-2::-1]
        beyond = _random_walk(roads, walk[0], _heading(walk[1], walk[0]), length_m, rng, avoid=set(walk[1:]))
        junctions = [*walk, *back, *beyond[1:]]
    else:
        raise ConfigError(f"unknown grid trajectory {kind!r}")
    return _centreline(roads, junctions)


def tour_junctions(a: int, b: int) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """The default drive over the 2 x 2 blocks with corners (a..a+2, b..b+2), starting half way along the bottom
    street, and the outer lap that extends it. Counter-clockwise round the outside (8 streets), then on past the
    start (revisit 1, same heading), north through the middle, right along the top and right again down the side
    the lap drove up (revisit 2, in reverse), right through the middle and left down the lap's first side
    (revisit 3, same heading); laps of the outside follow as far as the drive goes."""
    lap = [(a + 2, b), (a + 2, b + 1), (a + 2, b + 2), (a + 1, b + 2), (a, b + 2), (a, b + 1), (a, b), (a + 1, b)]
    tour = [(a, b), (a + 1, b), *lap,
            (a + 1, b + 1), (a + 1, b + 2), (a + 2, b + 2), (a + 2, b + 1), (a + 1, b + 1), (a, b + 1), (a, b), (a + 1, b)]
    return tour, lap


TOUR_MIN_LAP_M = 380.0  # the outer lap of the tour: > 30 s at ~9 m/s, so its revisits clear the node's 30 s window


def _tour(roads: GridRoads, c: int, length_m: float) -> list[tuple[int, int]]:
    """The tour on the 2 x 2 blocks near the origin (within 3 streets) whose whole tour is shortest among those with a
    lap of at least TOUR_MIN_LAP_M."""
    options = []
    for a in range(c - 3, c + 4):
        for b in range(c - 3, c + 4):
            tour, lap = tour_junctions(a, b)
            options.append((_route_length(roads, [lap[-1], *lap]) >= TOUR_MIN_LAP_M, -_route_length(roads, tour), a, b))
    _, _, a, b = max(options)
    tour, lap = tour_junctions(a, b)
    return _laps(roads, tour, lap, length_m)


def _route_length(roads: GridRoads, junctions: list[tuple[int, int]]) -> float:
    corners = np.array([roads.intersection(*ij) for ij in junctions])
    return float(np.linalg.norm(np.diff(corners, axis=0), axis=1).sum())


def _laps(roads: GridRoads, start: list[tuple[int, int]], lap: list[tuple[int, int]], length_m: float
          ) -> list[tuple[int, int]]:
    """start, then as many laps as a drive of length_m needs (and one more)."""
    lap_m = _route_length(roads, [lap[-1], *lap])
    return list(start) + lap * (int(np.ceil(length_m / lap_m)) + 1)


def _random_walk(roads: GridRoads, start: tuple[int, int], heading: int, length_m: float, rng: np.random.Generator,
                 avoid: set[tuple[int, int]] | None = None) -> list[tuple[int, int]]:
    """Junctions from `start` (never one twice, nor one in `avoid`), straight on more often than turning, stopping
    at the junction whose distance along the walk is nearest length_m."""
    walk, total = [start], [0.0]
    blocked = set(avoid or ()) | {start}
    n = len(roads.x_lines)
    while total[-1] < length_m:
        i, j = walk[-1]
        options = []
        for turn, weight in ((0, 0.5), (1, 0.25), (3, 0.25)):
            d = (heading + turn) % 4
            nxt = (i + _DIRECTIONS[d][0], j + _DIRECTIONS[d][1])
            if 0 <= nxt[0] < n and 0 <= nxt[1] < n and nxt not in blocked:
                options.append((d, nxt, weight))
        if not options:
            break
        weights = np.array([o[2] for o in options])
        heading, nxt, _ = options[int(rng.choice(len(options), p=weights / weights.sum()))]
        total.append(total[-1] + float(np.linalg.norm(roads.intersection(*nxt) - roads.intersection(i, j))))
        walk.append(nxt)
        blocked.add(nxt)
    if len(walk) > 2 and abs(total[-2] - length_m) < abs(total[-1] - length_m):
        walk.pop()
    return walk


def _heading(a: tuple[int, int], b: tuple[int, int]) -> int:
    """Index in _DIRECTIONS of the grid step from junction a to its neighbour b."""
    return _DIRECTIONS.index((b[0] - a[0], b[1] - a[1]))


# --- smooth centrelines along the streets --------------------------------------------------------------------------
def _centreline(roads: GridRoads, junctions: list[tuple[int, int]]) -> np.ndarray:
    """Junctions -> a dense polyline along the (curved) streets between them, starting half way along the first
    street: straight on through crossings, a ~7 m radius curve at turns, a bulb at a U-turn."""
    legs = [roads.edge(a, b, STEP_M) for a, b in itertools.pairwise(junctions)]
    arcs = [_arc_length(leg) for leg in legs]
    begin = 0.5 * arcs[0][-1]
    out = []
    for k, (leg, arc) in enumerate(zip(legs, arcs, strict=True)):
        end = arc[-1]
        joint = None
        if k + 1 < len(legs):
            a, b = _tangent(leg, arc, end - 1.0, end), _tangent(legs[k + 1], arcs[k + 1], 0.0, 1.0)
            turn = float(np.arctan2(a[0] * b[1] - a[1] * b[0], a @ b))
            if abs(abs(turn) - np.pi) < 0.1:  # U-turn: a bulb that comes back to where it left, heading back
                bulb = _uturn_bulb(UTURN_RADIUS_M, UTURN_RADIUS_M)
                reach = bulb[:, 0].max() - UTURN_RADIUS_M  # put the bulb's circle on the junction centre
                end = arc[-1] - reach
                p = _at(leg, arc, end)
                t = _tangent(leg, arc, end - 1.0, end)
                joint, nxt_begin = bulb @ np.array([[t[0], -t[1]], [t[1], t[0]]]).T + p, reach
            elif abs(turn) > 0.05:
                d = TURN_RADIUS_M * np.tan(abs(turn) / 2)
                end = arc[-1] - d
                p0, t0 = _at(leg, arc, end), _tangent(leg, arc, end - 1.0, end)
                p1, t1 = _at(legs[k + 1], arcs[k + 1], d), _tangent(legs[k + 1], arcs[k + 1], d, d + 1.0)
                joint, nxt_begin = _bend(p0, t0, p1, t1), d
            else:
                nxt_begin = 0.0
        out.append(_cut(leg, arc, begin, end))
        if joint is not None:
            out.append(joint)
        if k + 1 < len(legs):
            begin = nxt_begin
    dense = np.concatenate(out)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(dense, axis=0), axis=1) > 1e-6])
    return dense[keep]


def _arc_length(poly: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])


def _at(poly: np.ndarray, arc: np.ndarray, s: float) -> np.ndarray:
    return np.array([np.interp(s, arc, poly[:, 0]), np.interp(s, arc, poly[:, 1])])


def _tangent(poly: np.ndarray, arc: np.ndarray, s0: float, s1: float) -> np.ndarray:
    return _unit(_at(poly, arc, s1) - _at(poly, arc, s0))


def _cut(poly: np.ndarray, arc: np.ndarray, s0: float, s1: float) -> np.ndarray:
    """The polyline between arc lengths s0 and s1, its ends interpolated."""
    inner = poly[(arc > s0) & (arc < s1)]
    return np.vstack([_at(poly, arc, s0), inner, _at(poly, arc, s1)])


def _bend(p0: np.ndarray, t0: np.ndarray, p1: np.ndarray, t1: np.ndarray) -> np.ndarray:
    """A near-circular cubic Bezier from p0 (heading t0) to p1 (heading t1), ~STEP_M between points."""
    theta = abs(float(np.arctan2(t0[0] * t1[1] - t0[1] * t1[0], t0 @ t1)))
    radius = np.linalg.norm(p1 - p0) / max(2 * np.sin(theta / 2), 1e-6)
    h = 4.0 / 3.0 * np.tan(theta / 4) * radius
    n = max(2, int(np.ceil(theta * radius / STEP_M)))
    u = np.linspace(0.0, 1.0, n + 1)[1:-1, None]
    c0, c1 = p0 + h * t0, p1 - h * t1
    return (1 - u) ** 3 * p0 + 3 * (1 - u) ** 2 * u * c0 + 3 * (1 - u) * u**2 * c1 + u**3 * p1


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _arc(p: np.ndarray, heading: float, radius: float, angle: float) -> np.ndarray:
    """From p at `heading`, turn `angle` (left positive) on a circle of `radius`."""
    sign = np.sign(angle)
    centre = p + sign * radius * np.array([-np.sin(heading), np.cos(heading)])
    n = max(2, int(np.ceil(abs(angle) * radius / STEP_M)))
    phi = heading - sign * np.pi / 2 + np.linspace(0.0, angle, n + 1)[1:]
    return centre + radius * np.column_stack([np.cos(phi), np.sin(phi)])


def _uturn_bulb(r_swerve: float, r_loop: float) -> np.ndarray:
    """A U-turn from the origin heading +x back to the origin heading -x: swerve right, loop left, swerve right."""
    alpha = float(np.arccos(r_swerve / (r_swerve + r_loop)))
    p1 = _arc(np.zeros(2), 0.0, r_swerve, -alpha)
    p2 = _arc(p1[-1], -alpha, r_loop, np.pi + 2 * alpha)
    p3 = _arc(p2[-1], np.pi + alpha, r_swerve, -alpha)
    return np.concatenate([p1, p2, p3])


# --- KITTI paths ---------------------------------------------------------------------------------------------------
def kitti_centreline(poses_txt: Path, length_m: float) -> np.ndarray:
    """A KITTI poses.txt (3x4 camera poses, z forward, y down) -> the first length_m of its ground path, x forward, y left."""
    from lpr_core.io.readers import read_kitti_poses  # the one reader of the format (raises FileFormatError)

    poses = read_kitti_poses(poses_txt)
    if len(poses) < 2:
        raise FileFormatError(f"{poses_txt}: a path needs at least 2 poses, found {len(poses)}")
    cam = poses[:, :3, 3]
    xy = np.column_stack([cam[:, 2], -cam[:, 0]])  # camera z forward -> x; camera x right -> -y
    steps = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    xy = xy[np.concatenate([[True], steps > 1e-3])]  # drop the frames where the car stood still
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    if arc[-1] < length_m:
        raise ConfigError(f"{poses_txt}: the path is {arc[-1]:.0f} m long, too short for {length_m:.0f} m of drive "
                          "(use fewer --scans)")
    s = np.arange(0.0, min(arc[-1], 1.1 * length_m + 30.0), STEP_M)  # room for faster-than-average stretches
    dense = np.column_stack([np.interp(s, arc, xy[:, k]) for k in range(2)])
    return gaussian_filter1d(dense, sigma=20.0, axis=0, mode="nearest")  # 2 m smoothing removes pose jitter


# --- the vehicle on the route --------------------------------------------------------------------------------------
def lane_line(centreline: np.ndarray, lane_offset_m: float, wander_m: np.ndarray | float = 0.0) -> np.ndarray:
    """The line the vehicle follows: lane_offset_m (plus a wander, per centreline point) right of the centreline."""
    tangent = np.gradient(centreline, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    right = np.column_stack([tangent[:, 1], -tangent[:, 0]])
    return centreline + (lane_offset_m + np.asarray(wander_m))[..., None] * right


def route_corridor(centreline: np.ndarray, lane_offset_m: float, length_m: float) -> np.ndarray:
    """The lane line over the first length_m of the route (no wander): what the world is built around, the same
    for every session of a seed whatever its wander and speed."""
    lane = lane_line(centreline, lane_offset_m)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(lane, axis=0), axis=1))])
    s = np.arange(0.0, min(length_m, arc[-1]), 1.0)  # 1 m apart: distances to it are good to centimetres
    return np.column_stack([np.interp(s, arc, lane[:, 0]), np.interp(s, arc, lane[:, 1])])


def drive_along(name: str, centreline: np.ndarray, n_scans: int, spacing_m: float, lane_offset_m: float,
                rng: np.random.Generator) -> Trajectory:
    """Sample n_scans + 1 vehicle poses along the centreline: ~spacing_m apart, slower in turns, wandering a little."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(centreline, axis=0), axis=1))])
    wavelengths = rng.uniform(20.0, 80.0, size=3)
    phases = rng.uniform(0, 2 * np.pi, size=3)
    wander = (WANDER_M / np.sqrt(3)) * np.sin(2 * np.pi * arc[:, None] / wavelengths + phases).sum(axis=1)
    lane = lane_line(centreline, lane_offset_m, wander)
    lane_arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(lane, axis=0), axis=1))])
    heading = np.unwrap(np.arctan2(*np.gradient(lane, axis=0).T[::-1]))
    curvature = np.abs(np.gradient(heading, lane_arc, edge_order=1))
    curvature = gaussian_filter1d(curvature, sigma=30.0)  # look ~3 m ahead and behind
    speed = (0.6 + 0.4 * np.exp(-8.0 * curvature)) * (1.0 + 0.05 * np.sin(2 * np.pi * lane_arc / rng.uniform(60, 120)))
    s = [0.0]
    for _ in range(n_scans):
        s.append(s[-1] + spacing_m * float(np.interp(s[-1], lane_arc, speed)))
    s = np.asarray(s)
    if s[-1] > lane_arc[-1]:
        raise ConfigError(f"the {name} route is {lane_arc[-1]:.0f} m long, too short for {n_scans} scans {spacing_m} m apart")
    xy = np.column_stack([np.interp(s, lane_arc, lane[:, k]) for k in range(2)])
    yaw = np.interp(s, lane_arc, heading)
    return Trajectory(name, xy, yaw, centreline)
