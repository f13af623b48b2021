"""Street objects as meshes at a world position: parked cars, trees, lamp posts, signs, fences, hedges.

Each function adds one object (under one new object id) to a MeshBuilder; where it stands is layout.py's business.
"""

from __future__ import annotations

import numpy as np

from lpr_core.sim import meshes
from lpr_core.sim.materials import Material
from lpr_core.sim.meshes import MeshBuilder
from lpr_core.sim.styles import CAR_COLOR_WEIGHTS, CAR_COLORS, FOLIAGE_COLORS, jitter_color

METAL_GREY = (110, 115, 118)
BARK_BROWN = (92, 70, 50)
TINTED_GLASS = (40, 50, 60)
TIRE_BLACK = (28, 28, 30)
SIGN_COLORS = ((200, 30, 30), (30, 70, 160), (230, 190, 40), (235, 235, 235))


def car(builder: MeshBuilder, xy: np.ndarray, z0: float, yaw: float, length: float, width: float, van: bool,
        rng: np.random.Generator) -> None:
    """Body box, glass cabin with a painted roof (or a van's tall body with a windscreen), four wheels."""
    paint = jitter_color(rng, CAR_COLORS[int(rng.choice(len(CAR_COLORS), p=CAR_COLOR_WEIGHTS))], 8.0)
    obj = builder.new_object()
    fwd, left = np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])
    body_top = 1.9 if van else float(rng.uniform(0.95, 1.1))
    builder.add(meshes.box(*xy, z0 + 0.3, length, width, body_top - 0.3, yaw), Material.CAR_PAINT, paint, obj)
    if van:
        screen = xy + (length / 2 - 0.45) * fwd
        builder.add(meshes.box(*screen, z0 + 1.1, 0.12, width - 0.1, 0.7, yaw), Material.GLASS, TINTED_GLASS, obj)
    else:
        cabin_len, cabin_h = length * float(rng.uniform(0.45, 0.58)), float(rng.uniform(0.4, 0.55))
        cabin = xy - 0.06 * length * fwd
        builder.add(meshes.box(*cabin, z0 + body_top, cabin_len, width - 0.14, cabin_h, yaw), Material.GLASS, TINTED_GLASS, obj)
        roof = meshes.box(*cabin, z0 + body_top + cabin_h, cabin_len - 0.2, width - 0.2, 0.06, yaw)
        builder.add(roof, Material.CAR_PAINT, paint, obj)
    for along in (length / 2 - 0.85, -length / 2 + 0.85):
        for across in (width / 2 - 0.12, -(width / 2 - 0.12)):
            hub = xy + along * fwd + across * left
            a = np.array([*(hub - 0.11 * left), z0 + 0.33])
            b = np.array([*(hub + 0.11 * left), z0 + 0.33])
            builder.add(meshes.cylinder_between(a, b, 0.33, resolution=10), Material.TIRE, TIRE_BLACK, obj)


def tree(builder: MeshBuilder, x: float, y: float, z0: float, trunk_r: float, rng: np.random.Generator) -> None:
    """A conifer (trunk and cone) one time in four, else a broadleaf (trunk and a lumpy crown)."""
    obj = builder.new_object()
    foliage = jitter_color(rng, FOLIAGE_COLORS[int(rng.integers(len(FOLIAGE_COLORS)))], 10.0)
    if rng.random() < 0.25:
        trunk_h = float(rng.uniform(1.2, 2.5))
        builder.add(meshes.cylinder(x, y, z0, trunk_r * 0.8, trunk_h + 1.0, resolution=8), Material.BARK, BARK_BROWN, obj)
        crown = meshes.cone(x, y, z0 + trunk_h, float(rng.uniform(1.4, 2.6)), float(rng.uniform(4.0, 9.0)), resolution=10)
        builder.add(crown, Material.FOLIAGE, foliage * 0.8, obj)
    else:
        trunk_h = float(rng.uniform(2.2, 4.0))
        rx, rz = float(rng.uniform(1.8, 3.6)), float(rng.uniform(1.6, 3.0))
        builder.add(meshes.cylinder(x, y, z0, trunk_r, trunk_h + 0.8 * rz, resolution=8), Material.BARK, BARK_BROWN, obj)
        radii = np.array([rx, rx * rng.uniform(0.85, 1.15), rz])
        builder.add(meshes.blob(np.array([x, y, z0 + trunk_h + rz]), radii, rng), Material.FOLIAGE, foliage, obj)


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
    """A thin pole with a retro-reflective plate facing along the street."""
    obj = builder.new_object()
    builder.add(meshes.cylinder(x, y, z0, 0.04, 2.5, resolution=6), Material.METAL, (140, 140, 140), obj)
    plate = SIGN_COLORS[int(rng.integers(len(SIGN_COLORS)))]
    builder.add(meshes.box(x, y, z0 + 1.9, 0.04, 0.65, 0.65, yaw), Material.SIGN, plate, obj)


def fence(builder: MeshBuilder, posts_xy: np.ndarray, rails: list[meshes.Mesh], z0: float, height: float) -> None:
    """Metal posts at posts_xy joined by the given rail boxes (the caller lays them along the street)."""
    obj = builder.new_object()
    for x, y in posts_xy:
        builder.add(meshes.cylinder(x, y, z0, 0.04, height, resolution=6), Material.METAL, (70, 75, 70), obj)
    for rail in rails:
        builder.add(rail, Material.METAL, (70, 75, 70), obj)


def hedge(builder: MeshBuilder, centres_xy: np.ndarray, yaws: np.ndarray, lengths: np.ndarray, z0: float, height: float,
          rng: np.random.Generator) -> None:
    """A row of clipped, lumpy shrub blobs."""
    obj = builder.new_object()
    green = jitter_color(rng, FOLIAGE_COLORS[2])
    for (x, y), yaw, length in zip(centres_xy, yaws, lengths, strict=True):
        v, f = meshes.blob(np.zeros(3), np.array([length / 2 + 0.4, 0.5, height / 2]), rng, roughness=0.1)
        c, s = np.cos(yaw), np.sin(yaw)
        v = v @ np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]]) + [x, y, z0 + height / 2]
        builder.add((v, f), Material.FOLIAGE, green, obj)
