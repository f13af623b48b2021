"""Seeded procedural worlds: ground with slopes, banks, camber and curbs, buildings with facade relief, walls,
fences, hedges, bushes, trees and tree clusters, lamp and utility poles, traffic lights, signs, street furniture,
parked cars and lane markings along a street network (layout.py places them), merged into one open3d
RaycastingScene that the LiDAR and the camera cast into; moving objects (traffic.py) are cast as a small second
scene per time step (an Overlay) and merged hit by hit.

Only the part of the world within WORLD_MARGIN_M of the drive is built (the sensor sees no further), and every
street side draws its contents from its own random streams, so a place looks the same on every visit.

A World holds a RaycastingScene, which cannot be pickled: it pickles as its WorldSpec (roads, terrain, path,
seed, densities) and is rebuilt where it is unpickled, e.g. in a DataLoader worker.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lpr_core.sim.layout import Layout
from lpr_core.sim.materials import FACADES
from lpr_core.sim.meshes import MeshArrays
from lpr_core.sim.roads import RoadNetwork
from lpr_core.sim.terrain import Terrain


@dataclass(frozen=True)
class Hits:
    """Ray-cast answers: distance (inf on a miss), triangle id in the static world (-1 on a miss or on an overlay
    object), unit face normal, and what was hit: material, reflectivity, colour and object id (0 on a miss)."""

    distance: np.ndarray
    triangle: np.ndarray
    normal: np.ndarray
    material: np.ndarray
    reflectivity: np.ndarray
    color: np.ndarray
    object_id: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return np.isfinite(self.distance)


@dataclass(frozen=True)
class WorldSpec:
    """Everything a world is built from: picklable, so a worker process can rebuild the same world."""

    roads: RoadNetwork
    terrain: Terrain
    path_xy: np.ndarray
    seed: int
    parked_car_density: float = 1.0
    vegetation_density: float = 1.0


class Overlay:
    """A few moving objects at one instant, in a RaycastingScene of their own (cheap: hundreds of triangles)."""

    def __init__(self, mesh: MeshArrays) -> None:
        import open3d as o3d

        self.mesh = mesh
        self.scene = o3d.t.geometry.RaycastingScene()
        if len(mesh.triangles):
            self.scene.add_triangles(o3d.core.Tensor(mesh.vertices), o3d.core.Tensor(mesh.triangles))


def _cast(scene: object, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    import open3d as o3d

    rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    distance = ans["t_hit"].numpy().astype(np.float64)
    triangle = ans["primitive_ids"].numpy().astype(np.int64)
    triangle[~np.isfinite(distance)] = -1
    return distance, triangle, ans["primitive_normals"].numpy().astype(np.float64)


class World:
    """The built world: the merged mesh with its per-triangle attributes, and a RaycastingScene over it."""

    def __init__(self, mesh: MeshArrays, terrain: Terrain, roads: RoadNetwork, windows: np.ndarray, sun: np.ndarray,
                 spec: WorldSpec | None = None) -> None:
        import open3d as o3d

        self.mesh = mesh
        self.terrain = terrain
        self.roads = roads
        self.windows = windows  # per object id: (horizontal pitch, floor height, first floor z); pitch 0 = no windows
        self.sun = sun / np.linalg.norm(sun)  # unit vector towards the sun
        self.spec = spec
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(mesh.vertices), o3d.core.Tensor(mesh.triangles))

    def __reduce__(self) -> tuple:
        if self.spec is None:
            raise TypeError("a World built without a WorldSpec cannot be pickled (its RaycastingScene cannot)")
        return build_world_from, (self.spec,)

    @property
    def n_triangles(self) -> int:
        return len(self.mesh.triangles)

    def cast(self, origins: np.ndarray, directions: np.ndarray, overlay: Overlay | None = None) -> Hits:
        """Cast N rays (unit directions) in one call, into the world and the overlay's moving objects."""
        distance, triangle, normal = _cast(self.scene, origins, directions)
        hit = triangle >= 0
        tri = np.where(hit, triangle, 0)
        m = self.mesh
        material = np.where(hit, m.material[tri], 0).astype(np.uint8)
        reflectivity = np.where(hit, m.reflectivity[tri], 0.0).astype(np.float32)
        color = np.where(hit[:, None], m.color[tri], 0).astype(np.uint8)
        object_id = np.where(hit, m.object_id[tri], 0).astype(np.int32)
        if overlay is not None and len(overlay.mesh.triangles):
            d2, t2, n2 = _cast(overlay.scene, origins, directions)
            nearer = np.flatnonzero(d2 < distance)
            if len(nearer):
                k = t2[nearer]
                distance[nearer], triangle[nearer], normal[nearer] = d2[nearer], -1, n2[nearer]
                material[nearer], reflectivity[nearer] = overlay.mesh.material[k], overlay.mesh.reflectivity[k]
                color[nearer], object_id[nearer] = overlay.mesh.color[k], 0  # object 0: no window grid
        return Hits(distance, triangle, normal, material, reflectivity, color, object_id)

    def occluded(self, origins: np.ndarray, directions: np.ndarray, overlay: Overlay | None = None) -> np.ndarray:
        """True where a ray from origin along direction hits anything (shadow rays)."""
        import open3d as o3d

        rays = o3d.core.Tensor(np.concatenate([origins, directions], axis=1).astype(np.float32))
        blocked = self.scene.test_occlusions(rays).numpy().astype(bool)
        if overlay is not None and len(overlay.mesh.triangles):
            blocked |= overlay.scene.test_occlusions(rays).numpy().astype(bool)
        return blocked

    def in_window(self, points: np.ndarray, normals: np.ndarray, material: np.ndarray, object_id: np.ndarray) -> np.ndarray:
        """True for hits on a facade that fall in a window pane of its building's window grid."""
        out = np.zeros(len(points), dtype=bool)
        k = np.flatnonzero(FACADES[material] & (self.windows[object_id, 0] > 0) & (np.abs(normals[:, 2]) < 0.3))
        pitch, floor, first = self.windows[object_id[k]].T
        p, n = points[k], normals[k]
        along = n[:, 1] * p[:, 0] - n[:, 0] * p[:, 1]  # coordinate along the facade
        u = np.mod(along / pitch, 1.0)
        v = np.mod((p[:, 2] - first) / floor, 1.0)
        out[k] = (p[:, 2] > first) & (u > 0.25) & (u < 0.75) & (v > 0.3) & (v < 0.85)
        return out


def build_world_from(spec: WorldSpec) -> World:
    """Build everything within WORLD_MARGIN_M of the driven path in one RaycastingScene."""
    rng = np.random.default_rng([spec.seed, 100])
    azimuth, elevation = rng.uniform(0, 2 * np.pi), rng.uniform(np.radians(30), np.radians(60))
    sun = np.array([np.cos(azimuth) * np.cos(elevation), np.sin(azimuth) * np.cos(elevation), np.sin(elevation)])
    layout = Layout(spec.roads, spec.terrain, np.asarray(spec.path_xy, dtype=np.float64), spec.seed,
                    spec.parked_car_density, spec.vegetation_density)
    layout.build_all()
    return World(layout.builder.build(), spec.terrain, spec.roads, layout.window_table(), sun, spec)

