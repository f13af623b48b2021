"""Triangle-mesh primitives (boxes, cylinders, cones, blobby spheres, gable roofs) and the builder that merges them.

Each primitive is a unit template (built once with open3d.geometry, or by hand) scaled, turned and moved with
numpy. The builder keeps per-triangle material, colour, object id and LiDAR reflectivity, so a ray's primitive id
tells the LiDAR and the camera what they hit.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np
from scipy.spatial.transform import Rotation

from lpr_core.sim.materials import REFLECTIVITY

Mesh = tuple[np.ndarray, np.ndarray]  # (vertices V x 3 float64, triangles T x 3 int64)


@dataclass(frozen=True)
class MeshArrays:
    """A merged world mesh: one row per vertex / triangle, ready for a RaycastingScene."""

    vertices: np.ndarray  # V x 3 float32
    triangles: np.ndarray  # T x 3 uint32
    material: np.ndarray  # T uint8 (lpr_core.sim.materials.Material)
    color: np.ndarray  # T x 3 uint8 RGB
    object_id: np.ndarray  # T int32 (one id per placed object; the ground is 0)
    reflectivity: np.ndarray  # T float32: the surface's reflectivity at 905 nm (material base, varied per object)


class MeshBuilder:
    """Collects primitives; build() concatenates them into MeshArrays."""

    def __init__(self) -> None:
        self._vertices: list[np.ndarray] = []
        self._triangles: list[np.ndarray] = []
        self._material: list[np.ndarray] = []
        self._color: list[np.ndarray] = []
        self._object: list[np.ndarray] = []
        self._reflectivity: list[np.ndarray] = []
        self._n_vertices = 0
        self._next_object = 1

    def new_object(self) -> int:
        """A fresh object id (buildings, trees, cars...) for the triangles that follow."""
        self._next_object += 1
        return self._next_object - 1

    @property
    def n_objects(self) -> int:
        """Object ids handed out so far, plus one for the ground (id 0)."""
        return self._next_object

    def add(self, mesh: Mesh, material: int | np.ndarray, color: np.ndarray | tuple[int, int, int], object_id: int = 0,
            reflectivity: float | np.ndarray | None = None) -> None:
        """Append a mesh; material, colour and reflectivity are one value for all its triangles or one per triangle
        (reflectivity defaults to the material's)."""
        vertices, triangles = mesh
        n = len(triangles)
        if reflectivity is None:
            reflectivity = REFLECTIVITY[np.asarray(material, dtype=np.uint8)]
        self._reflectivity.append(np.broadcast_to(np.asarray(reflectivity, dtype=np.float32), (n,)))
        self._vertices.append(np.asarray(vertices, dtype=np.float64))
        self._triangles.append(np.asarray(triangles, dtype=np.int64) + self._n_vertices)
        self._material.append(np.broadcast_to(np.asarray(material, dtype=np.uint8), (n,)))
        self._color.append(np.broadcast_to(np.clip(np.asarray(color), 0, 255).astype(np.uint8), (n, 3)))
        self._object.append(np.full(n, object_id, dtype=np.int32))
        self._n_vertices += len(vertices)

    def build(self) -> MeshArrays:
        return MeshArrays(
            vertices=np.concatenate(self._vertices).astype(np.float32),
            triangles=np.concatenate(self._triangles).astype(np.uint32),
            material=np.concatenate(self._material),
            color=np.concatenate(self._color),
            object_id=np.concatenate(self._object),
            reflectivity=np.concatenate(self._reflectivity),
        )


def _legacy(mesh: object) -> Mesh:
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.triangles, dtype=np.int64)


@cache
def _unit_box() -> Mesh:
    import open3d as o3d

    v, f = _legacy(o3d.geometry.TriangleMesh.create_box())
    return v - [0.5, 0.5, 0.0], f  # centred in x/y, base at z=0


@cache
def _unit_cylinder(resolution: int) -> Mesh:
    import open3d as o3d

    v, f = _legacy(o3d.geometry.TriangleMesh.create_cylinder(radius=1.0, height=1.0, resolution=resolution, split=1))
    return v + np.array([0.0, 0.0, 0.5]), f  # axis +z from 0 to 1


@cache
def _unit_cone(resolution: int) -> Mesh:
    import open3d as o3d

    return _legacy(o3d.geometry.TriangleMesh.create_cone(radius=1.0, height=1.0, resolution=resolution, split=1))


@cache
def _unit_sphere(resolution: int) -> Mesh:
    import open3d as o3d

    return _legacy(o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=resolution))


def _place(mesh: Mesh, scale: np.ndarray | tuple[float, ...], yaw: float, offset: np.ndarray | tuple[float, ...]) -> Mesh:
    v, f = mesh
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return (v * np.asarray(scale)) @ R.T + np.asarray(offset), f


def box(x: float, y: float, z0: float, length: float, width: float, height: float, yaw: float = 0.0) -> Mesh:
    """A box standing on z0, centred at (x, y), `length` along the heading yaw."""
    return _place(_unit_box(), (length, width, height), yaw, (x, y, z0))


def cylinder(x: float, y: float, z0: float, radius: float, height: float, resolution: int = 10) -> Mesh:
    """A vertical cylinder standing on z0."""
    return _place(_unit_cylinder(resolution), (radius, radius, height), 0.0, (x, y, z0))


def cylinder_between(p0: np.ndarray, p1: np.ndarray, radius: float, resolution: int = 10) -> Mesh:
    """A cylinder whose axis runs from p0 to p1 (wheels, lamp arms)."""
    v, f = _unit_cylinder(resolution)
    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    rot, _ = Rotation.align_vectors([axis / length], [[0.0, 0.0, 1.0]])
    return (v * [radius, radius, length]) @ rot.as_matrix().T + p0, f


def cone(x: float, y: float, z0: float, radius: float, height: float, resolution: int = 10) -> Mesh:
    """A vertical cone with its base disc on z0 (conifer crowns)."""
    return _place(_unit_cone(resolution), (radius, radius, height), 0.0, (x, y, z0))


def blob(centre: np.ndarray, radii: np.ndarray, rng: np.random.Generator, roughness: float = 0.15, resolution: int = 5) -> Mesh:
    """A lumpy ellipsoid (deciduous crowns, hedges): a sphere with each vertex pushed in or out at random."""
    v, f = _unit_sphere(resolution)
    lumps = 1.0 + roughness * rng.uniform(-1.0, 1.0, size=(len(v), 1))
    return v * lumps * np.asarray(radii) + np.asarray(centre), f


def gable_roof(x: float, y: float, z0: float, length: float, width: float, height: float, yaw: float = 0.0) -> Mesh:
    """A triangular prism roof on a length x width footprint, ridge along the length."""
    hl, hw = 0.5, 0.5
    v = np.array(
        [[-hl, -hw, 0], [hl, -hw, 0], [hl, hw, 0], [-hl, hw, 0], [-hl, 0, 1], [hl, 0, 1]],
        dtype=np.float64,
    )
    f = np.array([[0, 1, 5], [0, 5, 4], [3, 4, 5], [3, 5, 2], [0, 4, 3], [1, 2, 5], [0, 3, 2], [0, 2, 1]])
    return _place((v, f), (length, width, height), yaw, (x, y, z0))


def quads(corners: np.ndarray) -> Mesh:
    """Q x 4 x 3 corner arrays (in order around each quad) -> two triangles per quad (lane markings)."""
    corners = np.asarray(corners, dtype=np.float64)
    base = 4 * np.arange(len(corners))[:, None]
    f = np.concatenate([base + np.array([0, 1, 2]), base + np.array([0, 2, 3])])
    return corners.reshape(-1, 3), f


def heightfield(xs: np.ndarray, ys: np.ndarray, z: np.ndarray, keep_cells: np.ndarray | None = None) -> Mesh:
    """A ground mesh on the rectilinear grid xs x ys with heights z[len(xs), len(ys)]; optionally only some cells.

    Triangles come in cell order (two per cell: cell (i, j) gives rows 2k and 2k+1 of the kept cells).
    """
    nx, ny = len(xs), len(ys)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    v = np.column_stack([X.ravel(), Y.ravel(), z.ravel()])
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
    a = (i * ny + j).ravel()
    if keep_cells is not None:
        a = a[keep_cells.ravel()]
    b, c, d = a + ny, a + 1, a + ny + 1
    f = np.stack([np.column_stack([a, b, d]), np.column_stack([a, d, c])], axis=1).reshape(-1, 3)
    return v, f
