"""Street objects as meshes at a world position: cars, trees, bushes, lamp posts, signs, utility poles, traffic
lights, bollards, bins, fences, hedges and balconies.

Each function adds one object (under one new object id, unless it is given one) to a MeshBuilder; where it
stands is layout.py's business. Objects vary their colour and their LiDAR reflectivity.
"""

from __future__ import annotations

import numpy as np

from lpr_core.sim import meshes
from lpr_core.sim.materials import Material, object_reflectivity, paint_reflectivity
from lpr_core.sim.meshes import MeshBuilder
from lpr_core.sim.styles import CAR_COLOR_WEIGHTS, CAR_COLORS, FOLIAGE_COLORS, jitter_color

METAL_GREY = (110, 115, 118)
BARK_BROWN = (92, 70, 50)
TINTED_GLASS = (40, 50, 60)
TIRE_BLACK = (28, 28, 30)
SIGN_COLORS = ((200, 30, 30), (30, 70, 160), (230, 190, 40), (235, 235, 235))


def car(builder: MeshBuilder, xy: np.ndarray, z0: float, yaw: float, length: float, width: float, van: bool,
        rng: np.random.Generator, obj: int | None = None) -> None:
    """Body (a sloped bonnet and boot around the cabin), glass cabin with a painted roof (or a van's tall body
    with a windscreen), four wheels; the paint's colour sets its reflectivity."""
    paint = jitter_color(rng, CAR_COLORS[int(rng.choice(len(CAR_COLORS), p=CAR_COLOR_WEIGHTS))], 8.0)
    rho = paint_reflectivity(paint) * float(rng.lognormal(0.0, 0.1))
    obj = builder.new_object() if obj is None else obj
    fwd, left = np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])
    body_top = 1.9 if van else float(rng.uniform(0.95, 1.1))
    if van:
        builder.add(meshes.box(*xy, z0 + 0.3, length, width, body_top - 0.3, yaw), Material.CAR_PAINT, paint, obj, rho)
        screen = xy + (length / 2 - 0.45) * fwd
        builder.add(meshes.box(*screen, z0 + 1.1, 0.12, width - 0.1, 0.7, yaw), Material.GLASS, TINTED_GLASS, obj)
    else:
        # a lower nose and tail: the body's ends drop 0.15-0.25 m, like a real car's bonnet and boot
        core = length * 0.7
        builder.add(meshes.box(*xy, z0 + 0.3, core, width, body_top - 0.3, yaw), Material.CAR_PAINT, paint, obj, rho)
        for sign, drop in ((1.0, float(rng.uniform(0.12, 0.25))), (-1.0, float(rng.uniform(0.05, 0.2)))):
            end = xy + sign * (core / 2 + 0.15 * length / 2) * fwd
            builder.add(meshes.box(*end, z0 + 0.3, 0.15 * length + 0.02, width - 0.04, body_top - 0.3 - drop, yaw),
                        Material.CAR_PAINT, paint, obj, rho)
        cabin_len, cabin_h = length * float(rng.uniform(0.42, 0.55)), float(rng.uniform(0.4, 0.55))
        cabin = xy - 0.06 * length * fwd
        builder.add(meshes.box(*cabin, z0 + body_top, cabin_len, width - 0.14, cabin_h, yaw), Material.GLASS, TINTED_GLASS, obj)
        roof = meshes.box(*cabin, z0 + body_top + cabin_h, cabin_len - 0.2, width - 0.2, 0.06, yaw)
        builder.add(roof, Material.CAR_PAINT, paint, obj, rho)
    for along in (length / 2 - 0.85, -length / 2 + 0.85):
        for across in (width / 2 - 0.12, -(width / 2 - 0.12)):
            hub = xy + along * fwd + across * left
            a = np.array([*(hub - 0.11 * left), z0 + 0.33])
            b = np.array([*(hub + 0.11 * left), z0 + 0.33])
            builder.add(meshes.cylinder_between(a, b, 0.33, resolution=10), Material.TIRE, TIRE_BLACK, obj)


def tree(builder: MeshBuilder, x: float, y: float, z0: float, trunk_r: float, rng: np.random.Generator,
         scale: float = 1.0) -> None:
    """A conifer (trunk and cone) one time in four, else a broadleaf (trunk and a crown of one to three lumpy blobs)."""
    obj = builder.new_object()
    foliage = jitter_color(rng, FOLIAGE_COLORS[int(rng.integers(len(FOLIAGE_COLORS)))], 10.0)
    leaves, bark = object_reflectivity(rng, Material.FOLIAGE, 0.2), object_reflectivity(rng, Material.BARK, 0.15)
    if rng.random() < 0.25:
        trunk_h = float(rng.uniform(1.2, 2.5)) * scale
        builder.add(meshes.cylinder(x, y, z0, trunk_r * 0.8, trunk_h + 1.0, resolution=8), Material.BARK, BARK_BROWN, obj, bark)
        crown = meshes.cone(x, y, z0 + trunk_h, float(rng.uniform(1.4, 2.6)) * scale, float(rng.uniform(4.0, 9.0)) * scale,
                            resolution=10)
        builder.add(crown, Material.FOLIAGE, foliage * 0.8, obj, leaves)
        return
    trunk_h = float(rng.uniform(2.0, 4.0)) * scale
    rx, rz = float(rng.uniform(1.8, 3.6)) * scale, float(rng.uniform(1.6, 3.0)) * scale
    builder.add(meshes.cylinder(x, y, z0, trunk_r, trunk_h + 0.8 * rz, resolution=8), Material.BARK, BARK_BROWN, obj, bark)
    centre = np.array([x, y, z0 + trunk_h + rz])
    builder.add(meshes.blob(centre, np.array([rx, rx * rng.uniform(0.8, 1.2), rz]), rng, roughness=0.2), Material.FOLIAGE,
                foliage, obj, leaves)
    for _ in range(int(rng.integers(0, 3))):  # side lobes make the crown irregular
        direction = rng.uniform(0, 2 * np.pi)
        offset = np.array([np.cos(direction), np.sin(direction), 0.0]) * rx * rng.uniform(0.5, 0.9)
        offset[2] = rz * rng.uniform(-0.5, 0.3)
        radii = np.array([rx, rx, rz]) * rng.uniform(0.45, 0.7)
        builder.add(meshes.blob(centre + offset, radii, rng, roughness=0.2), Material.FOLIAGE, foliage * 0.95, obj, leaves)


def bush(builder: MeshBuilder, x: float, y: float, z0: float, radius: float, height: float, rng: np.random.Generator) -> None:
    """A lumpy shrub standing on z0."""
    obj = builder.new_object()
    green = jitter_color(rng, FOLIAGE_COLORS[int(rng.integers(len(FOLIAGE_COLORS)))], 12.0)
    radii = np.array([radius, radius * rng.uniform(0.7, 1.2), height / 2])
    builder.add(meshes.blob(np.array([x, y, z0 + height / 2 - 0.05]), radii, rng, roughness=0.25, resolution=4),
                Material.FOLIAGE, green, obj, object_reflectivity(rng, Material.FOLIAGE, 0.2))


def lamp_post(builder: MeshBuilder, x: float, y: float, z0: float, towards_road: np.ndarray, yaw: float,
              rng: np.random.Generator) -> None:
    """A 6.5-9 m pole with an arm reaching over the road and a lamp head."""
    obj = builder.new_object()
    h, arm = float(rng.uniform(6.5, 9.0)), float(rng.uniform(1.2, 2.4))
    builder.add(meshes.cylinder(x, y, z0, 0.09, h, resolution=8), Material.METAL, METAL_GREY, obj)
    tip = np.array([x + arm * towards_road[0], y + arm * towards_road[1], z0 + h])
    builder.add(meshes.cylinder_between(np.array([x, y, z0 + h - 0.3]), tip, 0.05, resolution=6), Material.METAL, METAL_GREY, obj)
    builder.add(meshes.box(tip[0], tip[1], tip[2] - 0.15, 0.6, 0.3, 0.18, yaw), Material.METAL, (200, 200, 190), obj)


def sign_post(builder: MeshBuilder, x: float, y: float, z0: float, yaw: float, rng: np.random.Generator) -> None:
    """A thin pole with a retro-reflective plate (round, square or two stacked) facing along the street."""
    obj = builder.new_object()
    builder.add(meshes.cylinder(x, y, z0, 0.04, 2.5, resolution=6), Material.METAL, (140, 140, 140), obj)
    plate = SIGN_COLORS[int(rng.integers(len(SIGN_COLORS)))]
    size = float(rng.uniform(0.5, 0.8))
    for k in range(1 if rng.random() < 0.7 else 2):
        builder.add(meshes.box(x, y, z0 + 1.9 - k * (size + 0.1), 0.04, size, size, yaw), Material.SIGN, plate, obj)


def utility_pole(builder: MeshBuilder, x: float, y: float, z0: float, yaw: float, rng: np.random.Generator) -> np.ndarray:
    """A wooden pole 8.5-11 m high with a cross arm; returns where its wires hang (the arm's ends, 2 x 3)."""
    obj = builder.new_object()
    h = float(rng.uniform(8.5, 11.0))
    builder.add(meshes.cylinder(x, y, z0, 0.13, h, resolution=8), Material.WOOD, (100, 80, 58), obj)
    across = np.array([-np.sin(yaw), np.cos(yaw)])
    ends = np.array([[x, y] + 0.9 * across, [x, y] - 0.9 * across])
    builder.add(meshes.box(x, y, z0 + h - 0.6, 0.12, 1.9, 0.12, yaw), Material.WOOD, (100, 80, 58), obj)
    return np.column_stack([ends, np.full(2, z0 + h - 0.5)])


def wires(builder: MeshBuilder, a: np.ndarray, b: np.ndarray) -> None:
    """Thin sagging-free wires between two poles' arm ends (rows of a and b)."""
    obj = builder.new_object()
    for p, q in zip(a, b, strict=True):
        if np.linalg.norm(q - p) > 1.0:
            builder.add(meshes.cylinder_between(p, q, 0.012, resolution=4), Material.METAL, (40, 40, 40), obj)


def traffic_light(builder: MeshBuilder, x: float, y: float, z0: float, towards_road: np.ndarray, arm: float,
                  rng: np.random.Generator) -> None:
    """A 5-6 m mast with an arm over the road, a signal head at its tip and a pedestrian signal on the mast."""
    obj = builder.new_object()
    h = float(rng.uniform(5.0, 6.0))
    yaw = float(np.arctan2(towards_road[1], towards_road[0]))
    builder.add(meshes.cylinder(x, y, z0, 0.11, h, resolution=8), Material.METAL, METAL_GREY, obj)
    tip = np.array([x + arm * towards_road[0], y + arm * towards_road[1], z0 + h - 0.2])
    builder.add(meshes.cylinder_between(np.array([x, y, z0 + h - 0.2]), tip, 0.06, resolution=6), Material.METAL, METAL_GREY, obj)
    builder.add(meshes.box(tip[0], tip[1], tip[2] - 1.1, 0.35, 0.35, 1.0, yaw), Material.METAL, (30, 30, 30), obj)
    builder.add(meshes.box(x, y, z0 + 2.2, 0.3, 0.3, 0.7, yaw), Material.METAL, (30, 30, 30), obj)


def bollards(builder: MeshBuilder, points: np.ndarray, z0: np.ndarray) -> None:
    """A row of 0.9 m bollards."""
    obj = builder.new_object()
    for (x, y), z in zip(points, z0, strict=True):
        builder.add(meshes.cylinder(x, y, z, 0.1, 0.9, resolution=8), Material.METAL, (70, 70, 72), obj)


def bin_box(builder: MeshBuilder, x: float, y: float, z0: float, yaw: float, rng: np.random.Generator) -> None:
    """A street bin or a utility cabinet."""
    obj = builder.new_object()
    cabinet = rng.random() < 0.4
    size = (0.9, 0.45, 1.3) if cabinet else (0.6, 0.6, 1.0)
    color = (150, 155, 150) if cabinet else (45, 80, 50)
    builder.add(meshes.box(x, y, z0, *size, yaw), Material.METAL, color, obj, object_reflectivity(rng, Material.METAL))


def fence(builder: MeshBuilder, posts_xy: np.ndarray, rails: list[meshes.Mesh], z0: float, height: float,
          panels: list[meshes.Mesh] | None = None) -> None:
    """Metal posts at posts_xy joined by the given rail boxes (the caller lays them along the street), and
    chain-link panels that most pulses pass through, when given."""
    obj = builder.new_object()
    for x, y in posts_xy:
        builder.add(meshes.cylinder(x, y, z0, 0.04, height, resolution=6), Material.METAL, (70, 75, 70), obj)
    for rail in rails:
        builder.add(rail, Material.METAL, (70, 75, 70), obj)
    for panel in panels or ():
        builder.add(panel, Material.FENCE_MESH, (110, 115, 110), obj)


def hedge(builder: MeshBuilder, centres_xy: np.ndarray, yaws: np.ndarray, lengths: np.ndarray, z0: float, height: float,
          rng: np.random.Generator) -> None:
    """A row of clipped, lumpy shrub blobs."""
    obj = builder.new_object()
    green = jitter_color(rng, FOLIAGE_COLORS[2])
    rho = object_reflectivity(rng, Material.FOLIAGE, 0.15)
    for (x, y), yaw, length in zip(centres_xy, yaws, lengths, strict=True):
        v, f = meshes.blob(np.zeros(3), np.array([length / 2 + 0.4, 0.5, height / 2]), rng, roughness=0.1)
        c, s = np.cos(yaw), np.sin(yaw)
        v = v @ np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]]) + [x, y, z0 + height / 2]
        builder.add((v, f), Material.FOLIAGE, green, obj, rho)


def balcony(builder: MeshBuilder, xy: np.ndarray, yaw: float, z: float, width: float, depth: float, glass: bool,
            obj: int) -> None:
    """A concrete slab of width x depth (depth along the outward facade normal, xy its centre) with a parapet
    (glass or metal railing) round its front and sides."""
    out = np.array([np.cos(yaw), np.sin(yaw)])  # outward, away from the facade
    along = np.array([-out[1], out[0]])
    builder.add(meshes.box(*xy, z, depth, width, 0.18, yaw), Material.CONCRETE, (180, 178, 170), obj)
    rail = Material.GLASS if glass else Material.METAL
    color = (90, 115, 130) if glass else (60, 60, 62)
    front = xy + (depth / 2 - 0.03) * out
    builder.add(meshes.box(*front, z + 0.18, 0.05, width, 0.95, yaw), rail, color, obj)
    for sign in (1.0, -1.0):
        side = xy + sign * (width / 2 - 0.03) * along
        builder.add(meshes.box(*side, z + 0.18, depth, 0.05, 0.95, yaw), rail, color, obj)
