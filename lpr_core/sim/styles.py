"""Street styles: what lines one side of one street, so that different streets look different.

Each side of each street segment draws one style (and its own random variations within it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lpr_core.sim.materials import Material

Range = tuple[float, float]


@dataclass(frozen=True)
class StreetStyle:
    name: str
    weight: float  # how often a side of a street draws this style
    frontage_m: Range  # building width along the street
    depth_m: Range
    height_m: Range
    setback_m: Range  # from the back of the sidewalk to the facade
    empty_lot: float  # chance a lot has no building
    facades: tuple[Material, ...]
    glass_ground_floor: float  # chance of a shop-front (glass) ground floor
    upper_tier: float  # chance of a set-back upper tier
    stepped: float  # chance the building is split into parts of different height and setback
    gable: float  # chance of a gable roof (low buildings only)
    tree_spacing_m: Range | None  # street trees along the sidewalk, None: no street trees
    yard_trees: float  # trees per lot behind the sidewalk
    parking: float  # fraction of parking slots taken
    boundary: tuple[str, ...]  # what may stand at the front of a lot: "wall", "fence", "hedge"
    lamp_spacing_m: Range


STYLES: tuple[StreetStyle, ...] = (
    StreetStyle("downtown", 0.3, (12, 30), (14, 25), (12, 40), (0.0, 1.0), 0.05,
                (Material.PLASTER, Material.BRICK, Material.GLASS), 0.5, 0.35, 0.4, 0.0,
                (8, 12), 0.0, 0.6, (), (22, 30)),
    StreetStyle("residential", 0.35, (8, 14), (8, 12), (4, 9), (3.0, 7.0), 0.2,
                (Material.PLASTER, Material.BRICK), 0.0, 0.1, 0.2, 0.6,
                (9, 15), 0.8, 0.45, ("wall", "fence", "hedge"), (28, 40)),
    StreetStyle("industrial", 0.2, (25, 50), (20, 35), (6, 12), (4.0, 12.0), 0.25,
                (Material.METAL, Material.CONCRETE, Material.BRICK), 0.0, 0.0, 0.3, 0.0,
                None, 0.1, 0.25, ("wall", "fence"), (30, 45)),
    StreetStyle("park", 0.15, (15, 25), (10, 15), (3, 6), (10.0, 25.0), 0.75,
                (Material.STONE, Material.PLASTER), 0.0, 0.0, 0.0, 0.3,
                (6, 10), 2.5, 0.2, ("fence", "hedge"), (25, 35)),
)


def draw_style(rng: np.random.Generator) -> StreetStyle:
    weights = np.array([s.weight for s in STYLES])
    return STYLES[int(rng.choice(len(STYLES), p=weights / weights.sum()))]


# Camera colours: (base RGB, per-channel jitter) per facade material, cars, foliage.
FACADE_COLORS: dict[Material, tuple[tuple[int, int, int], ...]] = {
    Material.PLASTER: ((222, 212, 190), (235, 232, 225), (215, 190, 140), (200, 150, 125), (175, 185, 190), (190, 200, 170)),
    Material.BRICK: ((150, 75, 55), (125, 65, 50), (170, 110, 80), (110, 90, 80)),
    Material.GLASS: ((80, 110, 130), (90, 125, 120), (70, 85, 105)),
    Material.METAL: ((140, 150, 155), (95, 120, 140), (110, 130, 105), (170, 170, 165)),
    Material.CONCRETE: ((160, 158, 150), (135, 135, 130)),
    Material.STONE: ((165, 158, 140), (140, 135, 125)),
}
CAR_COLORS = ((235, 235, 235), (30, 30, 35), (170, 172, 175), (110, 112, 115), (150, 30, 30), (35, 60, 120), (60, 80, 60))
CAR_COLOR_WEIGHTS = (0.25, 0.2, 0.2, 0.12, 0.09, 0.09, 0.05)
ROOF_COLORS = ((120, 65, 55), (80, 80, 85), (150, 90, 60))
FOLIAGE_COLORS = ((60, 105, 45), (75, 115, 50), (45, 85, 40), (95, 120, 60))


def jitter_color(rng: np.random.Generator, base: tuple[int, int, int], amount: float = 12.0) -> np.ndarray:
    return np.clip(np.asarray(base, dtype=np.float64) + rng.normal(0.0, amount, size=3), 0, 255)
