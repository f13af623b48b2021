"""Seeded procedural worlds: ground with slope and curbs, buildings, walls, fences, hedges, trees, lamp posts, signs,
parked cars and lane markings along a street network (layout.py places them), merged into one open3d
RaycastingScene that the LiDAR and the camera cast into.

Only the part of the world within WORLD_MARGIN_M of the drive is built (the sensor sees no further), and every
street side draws its contents from its own random stream, so a place looks the same on every visit.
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
    """Ray-cast answers: distance (inf on a miss), triangle id (-1 on a miss), unit face normal."""

    distance: np.ndarray
    triangle: np.ndarray
    normal: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return np.isfinite(self.distance)


class World:
    """The built world: the merged mesh with its per-triangle attributes, and a RaycastingScene over it."""

    def __init__(self, mesh: MeshArrays, terrain: Terrain, roads: RoadNetwork, windows: np.ndarray, sun: np.ndarray) -> None:
        import open3d as o3d

        self.mesh = mesh
        self.terrain = terrain
        self.roads = roads
        self.windows = windows  # per object id: (horizontal pitch, floor height, first floor z); pitch 0 = no windows
        self.sun = sun / np.linalg.norm(sun)  # unit vector towards the sun
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(mesh.vertices), o3d.core.Tensor(mesh.triangles))

    @property
    def n_triangles(self) -> int:
        return len(self.mesh.triangles)

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        """Cast N rays (unit directions) in one call."""
        import open3d as o3d

        rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
        ans = self.scene.cast_rays(o3d.core.Tensor(rays))
        distance = ans["t_hit"].numpy().astype(np.float64)
        triangle = ans["primitive_ids"].numpy().astype(np.int64)
        triangle[~np.isfinite(distance)] = -1
        return Hits(distance, triangle, ans["primitive_normals"].numpy().astype(np.float64))

    def occluded(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """True where a ray from origin along direction hits anything (shadow rays)."""
        import open3d as o3d

        rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
        return self.scene.test_occlusions(o3d.core.Tensor(rays)).numpy().astype(bool)

    def in_window(self, points: np.ndarray, normals: np.ndarray, triangles: np.ndarray) -> np.ndarray:
        """True for hits on a facade that fall in a window pane of its building's window grid."""
        material = self.mesh.material[triangles]
        params = self.windows[self.mesh.object_id[triangles]]
        wall = FACADES[material] & (np.abs(normals[:, 2]) < 0.3) & (params[:, 0] > 0)
        along = normals[:, 1] * points[:, 0] - normals[:, 0] * points[:, 1]  # coordinate along the facade
        pitch = np.where(params[:, 0] > 0, params[:, 0], 1.0)
        u = np.mod(along / pitch, 1.0)
        v = np.mod((points[:, 2] - params[:, 2]) / np.where(params[:, 1] > 0, params[:, 1], 1.0), 1.0)
        return wall & (points[:, 2] > params[:, 2]) & (u > 0.25) & (u < 0.75) & (v > 0.3) & (v < 0.85)


def build_world(roads: RoadNetwork, terrain: Terrain, path_xy: np.ndarray, seed: int) -> World:
    """Build everything within WORLD_MARGIN_M of the driven path (N x 2) in one RaycastingScene."""
    rng = np.random.default_rng([seed, 100])
    azimuth, elevation = rng.uniform(0, 2 * np.pi), rng.uniform(np.radians(30), np.radians(60))
    sun = np.array([np.cos(azimuth) * np.cos(elevation), np.sin(azimuth) * np.cos(elevation), np.sin(elevation)])
    layout = Layout(roads, terrain, np.asarray(path_xy, dtype=np.float64), seed)
    layout.build_all()
    return World(layout.builder.build(), terrain, roads, layout.window_table(), sun)
