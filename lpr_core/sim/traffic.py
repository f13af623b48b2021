"""Moving cars: other traffic driving along the streets near the route, cast as an Overlay per time step.

Each car keeps to the right-hand lane of one street, driving it end to end at its own speed and starting again
at its beginning (it leaves at one junction and a new car enters at the other). Its mesh is built once at the
origin and moved per time step, so a step costs a tiny RaycastingScene (a few hundred triangles per car), not a
rebuild of the world. A car within HIDE_RADIUS_M of the ego vehicle is left out at that instant: the simulator
has no collision avoidance, and a car driving through the sensor would be nonsense. Positions depend on the
absolute stamp, so a later session sees the traffic elsewhere.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from lpr_core.sim import objects
from lpr_core.sim.meshes import MeshArrays, MeshBuilder
from lpr_core.sim.roads import RoadNetwork
from lpr_core.sim.terrain import Terrain
from lpr_core.sim.world import Overlay

HIDE_RADIUS_M = 6.0
NEAR_ROUTE_M = 60.0  # cars drive streets that come this close to the route


@dataclass(frozen=True)
class MovingCar:
    segment: int  # index into roads.segments
    direction: int  # +1 along the segment, -1 against it
    lateral_m: float  # right of the centreline, in its direction of travel
    speed_m_s: float
    phase_m: float
    template: MeshArrays  # the car at the origin, heading +x, standing on z = 0


class Traffic:
    """`count` moving cars on streets near the route, drawn from `seed`."""

    def __init__(self, roads: RoadNetwork, terrain: Terrain, path_xy: np.ndarray, count: int, seed: int) -> None:
        self.roads, self.terrain = roads, terrain
        rng = np.random.default_rng([seed, 500])
        tree = cKDTree(path_xy)
        near = [k for k, seg in enumerate(roads.segments)
                if seg.length > 20.0 and np.min(tree.query(seg.points[:: max(1, len(seg.points) // 8)])[0]) < NEAR_ROUTE_M]
        self.cars: list[MovingCar] = []
        for _ in range(count if near else 0):
            k = int(near[int(rng.integers(len(near)))])
            seg = roads.segments[k]
            builder = MeshBuilder()
            van = rng.random() < 0.15
            length = float(rng.uniform(4.8, 5.6) if van else rng.uniform(3.8, 4.9))
            width = float(rng.uniform(1.85, 2.0) if van else rng.uniform(1.7, 1.9))
            objects.car(builder, np.zeros(2), 0.0, 0.0, length, width, van, rng)
            lateral = min(0.45 * seg.half_width_m, seg.half_width_m - 3.3)  # clear of the parked cars
            self.cars.append(MovingCar(k, int(rng.choice([-1, 1])), max(1.2, lateral), float(rng.uniform(5.0, 12.0)),
                                       float(rng.uniform(0.0, seg.length)), builder.build()))

    def __len__(self) -> int:
        return len(self.cars)

    def overlay(self, t_s: float, ego_xy: np.ndarray | None = None) -> Overlay:
        """The moving cars at t_s seconds (of the session clock), leaving out those near the ego vehicle."""
        parts = []
        for car in self.cars:
            seg = self.roads.segments[car.segment]
            s = (car.phase_m + car.speed_m_s * t_s) % seg.length
            u = s if car.direction > 0 else seg.length - s
            p, t = seg.frame(np.array([u]))
            t = t[0] * car.direction
            right = np.array([t[1], -t[0]])
            xy = p[0] + car.lateral_m * right
            if ego_xy is not None and np.linalg.norm(xy - ego_xy) < HIDE_RADIUS_M:
                continue
            c, sn = t
            R = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
            z = float(self.terrain.height(xy[0], xy[1]))
            parts.append((car.template.vertices.astype(np.float64) @ R.T + [xy[0], xy[1], z], car.template))
        builder = MeshBuilder()
        for vertices, template in parts:
            builder.add((vertices, template.triangles.astype(np.int64)), template.material, template.color,
                        reflectivity=template.reflectivity)
        if not parts:
            return Overlay(_empty())
        return Overlay(builder.build())


def _empty() -> MeshArrays:
    return MeshArrays(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32), np.zeros(0, np.uint8),
                      np.zeros((0, 3), np.uint8), np.zeros(0, np.int32), np.zeros(0, np.float32))
