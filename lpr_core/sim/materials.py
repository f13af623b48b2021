"""Surface materials of the simulated world: how each one answers a LiDAR pulse and what colour a camera sees.

Every triangle of the world carries one material id (uint8). The LiDAR reads reflectivity (Lambertian albedo at
905 nm, which sets both intensity and whether a weak return is detected), an extra dropout probability (glass
mostly passes or mirrors the pulse away, foliage and chain-link let part of it through), extra range scatter (leaves
return from inside the crown) and how much of the intensity survives a grazing incidence (`diffuse`: rough
asphalt keeps most of it, car paint little). The camera reads the base colour, which each object jitters; each
object also varies its reflectivity around the material's (a white car reads brighter than a black one).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np


class Material(IntEnum):
    ASPHALT = 0
    LANE_PAINT = 1
    CONCRETE = 2  # sidewalks, curbs, plazas
    GRASS = 3
    PLASTER = 4  # facades
    BRICK = 5
    GLASS = 6  # curtain-wall facades, car windows
    METAL = 7  # poles, lamp arms, fences
    BARK = 8
    FOLIAGE = 9
    CAR_PAINT = 10
    STONE = 11  # garden and boundary walls
    ROOF = 12
    SIGN = 13  # retro-reflective sheeting
    TIRE = 14
    FENCE_MESH = 15  # chain-link panels: most pulses pass through
    WOOD = 16  # utility poles, benches


@dataclass(frozen=True)
class MaterialProps:
    reflectivity: float  # 0..1 at the LiDAR wavelength (objects vary it, see MeshArrays.reflectivity)
    dropout: float  # extra probability that a hit gives no return
    range_scatter_m: float  # mean of an extra exponential range offset (penetration), metres
    retro: bool  # retro-reflective: intensity barely falls with incidence angle
    color: tuple[int, int, int]  # base RGB for the camera
    diffuse: float = 0.5  # share of the intensity that does not fall with incidence (rough surfaces keep more)
    pass_through: float = 0.0  # probability that a pulse goes on through the surface (leaves, chain-link)


MATERIALS: dict[Material, MaterialProps] = {
    Material.ASPHALT: MaterialProps(0.12, 0.0, 0.0, False, (72, 72, 76), diffuse=0.85),
    Material.LANE_PAINT: MaterialProps(0.65, 0.0, 0.0, True, (228, 228, 218), diffuse=0.85),
    Material.CONCRETE: MaterialProps(0.19, 0.0, 0.0, False, (168, 165, 158), diffuse=0.8),
    Material.GRASS: MaterialProps(0.22, 0.05, 0.04, False, (86, 122, 58), diffuse=0.85),
    Material.PLASTER: MaterialProps(0.38, 0.0, 0.0, False, (205, 195, 175), diffuse=0.6),
    Material.BRICK: MaterialProps(0.30, 0.0, 0.0, False, (150, 80, 60), diffuse=0.7),
    Material.GLASS: MaterialProps(0.05, 0.45, 0.0, False, (95, 120, 140), diffuse=0.1),
    Material.METAL: MaterialProps(0.32, 0.0, 0.0, False, (120, 124, 128), diffuse=0.4),
    Material.BARK: MaterialProps(0.25, 0.0, 0.02, False, (92, 70, 50), diffuse=0.8),
    Material.FOLIAGE: MaterialProps(0.30, 0.08, 0.2, False, (60, 105, 45), diffuse=0.9, pass_through=0.45),
    Material.CAR_PAINT: MaterialProps(0.30, 0.0, 0.0, False, (160, 160, 165), diffuse=0.3),
    Material.STONE: MaterialProps(0.25, 0.0, 0.0, False, (150, 145, 135), diffuse=0.75),
    Material.ROOF: MaterialProps(0.20, 0.0, 0.0, False, (120, 70, 60), diffuse=0.7),
    Material.SIGN: MaterialProps(0.95, 0.0, 0.0, True, (230, 230, 235), diffuse=0.9),
    Material.TIRE: MaterialProps(0.04, 0.10, 0.0, False, (30, 30, 32), diffuse=0.7),
    Material.FENCE_MESH: MaterialProps(0.30, 0.1, 0.0, False, (110, 115, 110), diffuse=0.6, pass_through=0.75),
    Material.WOOD: MaterialProps(0.28, 0.0, 0.0, False, (105, 85, 60), diffuse=0.8),
}

# Lookup tables indexed by material id, for vectorised per-hit queries.
_IDS = np.array([int(m) for m in Material])
REFLECTIVITY = np.zeros(len(Material), dtype=np.float32)
DROPOUT = np.zeros(len(Material), dtype=np.float32)
RANGE_SCATTER_M = np.zeros(len(Material), dtype=np.float32)
RETRO = np.zeros(len(Material), dtype=bool)
PASS_THROUGH = np.zeros(len(Material), dtype=np.float32)
DIFFUSE = np.zeros(len(Material), dtype=np.float32)
BASE_COLOR = np.zeros((len(Material), 3), dtype=np.uint8)
for _m, _p in MATERIALS.items():
    REFLECTIVITY[_m] = _p.reflectivity
    DROPOUT[_m] = _p.dropout
    RANGE_SCATTER_M[_m] = _p.range_scatter_m
    RETRO[_m] = _p.retro
    DIFFUSE[_m] = _p.diffuse
    PASS_THROUGH[_m] = _p.pass_through
    BASE_COLOR[_m] = _p.color

WINDOWED = (Material.PLASTER, Material.BRICK, Material.CONCRETE)  # building walls that get windows (camera and LiDAR)
FACADES = np.isin(_IDS, WINDOWED)


def object_reflectivity(rng: np.random.Generator, material: Material, spread: float = 0.2) -> float:
    """One object's reflectivity: the material's, varied by a lognormal factor (sigma `spread`), at most 1."""
    return float(min(1.0, REFLECTIVITY[material] * rng.lognormal(0.0, spread)))


def paint_reflectivity(color: np.ndarray) -> float:
    """A car paint's reflectivity at 905 nm from its colour: black ~0.05, white ~0.55."""
    luminance = float(np.dot(np.asarray(color, dtype=np.float64), [0.3, 0.59, 0.11])) / 255.0
    return 0.04 + 0.55 * luminance**1.5
