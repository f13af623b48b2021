"""Surface materials of the simulated world: how each one answers a LiDAR pulse and what colour a camera sees.

Every triangle of the world carries one material id (uint8). The LiDAR reads reflectivity (Lambertian albedo at
905 nm, which sets both intensity and whether a weak return is detected), an extra dropout probability (glass
mostly passes or mirrors the pulse away, foliage lets part of it through) and extra range scatter (leaves return
from inside the crown). The camera reads the base colour, which each object jitters.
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


@dataclass(frozen=True)
class MaterialProps:
    reflectivity: float  # 0..1 at the LiDAR wavelength
    dropout: float  # extra probability that a hit gives no return
    range_scatter_m: float  # mean of an extra exponential range offset (penetration), metres
    retro: bool  # retro-reflective: intensity barely falls with incidence angle
    color: tuple[int, int, int]  # base RGB for the camera


MATERIALS: dict[Material, MaterialProps] = {
    Material.ASPHALT: MaterialProps(0.12, 0.0, 0.0, False, (72, 72, 76)),
    Material.LANE_PAINT: MaterialProps(0.65, 0.0, 0.0, True, (228, 228, 218)),
    Material.CONCRETE: MaterialProps(0.30, 0.0, 0.0, False, (168, 165, 158)),
    Material.GRASS: MaterialProps(0.40, 0.05, 0.03, False, (86, 122, 58)),
    Material.PLASTER: MaterialProps(0.50, 0.0, 0.0, False, (205, 195, 175)),
    Material.BRICK: MaterialProps(0.30, 0.0, 0.0, False, (150, 80, 60)),
    Material.GLASS: MaterialProps(0.08, 0.45, 0.0, False, (95, 120, 140)),
    Material.METAL: MaterialProps(0.45, 0.0, 0.0, False, (120, 124, 128)),
    Material.BARK: MaterialProps(0.25, 0.0, 0.0, False, (92, 70, 50)),
    Material.FOLIAGE: MaterialProps(0.45, 0.20, 0.25, False, (60, 105, 45)),
    Material.CAR_PAINT: MaterialProps(0.35, 0.0, 0.0, False, (160, 160, 165)),
    Material.STONE: MaterialProps(0.35, 0.0, 0.0, False, (150, 145, 135)),
    Material.ROOF: MaterialProps(0.20, 0.0, 0.0, False, (120, 70, 60)),
    Material.SIGN: MaterialProps(0.95, 0.0, 0.0, True, (230, 230, 235)),
    Material.TIRE: MaterialProps(0.05, 0.10, 0.0, False, (30, 30, 32)),
}

# Lookup tables indexed by material id, for vectorised per-hit queries.
_IDS = np.array([int(m) for m in Material])
REFLECTIVITY = np.zeros(len(Material), dtype=np.float32)
DROPOUT = np.zeros(len(Material), dtype=np.float32)
RANGE_SCATTER_M = np.zeros(len(Material), dtype=np.float32)
RETRO = np.zeros(len(Material), dtype=bool)
BASE_COLOR = np.zeros((len(Material), 3), dtype=np.uint8)
for _m, _p in MATERIALS.items():
    REFLECTIVITY[_m] = _p.reflectivity
    DROPOUT[_m] = _p.dropout
    RANGE_SCATTER_M[_m] = _p.range_scatter_m
    RETRO[_m] = _p.retro
    BASE_COLOR[_m] = _p.color

WINDOWED = (Material.PLASTER, Material.BRICK, Material.CONCRETE)  # building walls that get windows (camera and LiDAR)
FACADES = np.isin(_IDS, WINDOWED)
