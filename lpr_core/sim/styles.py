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
    boundary: tuple[str, ...]  # what may stand at the front of a lot: "wall", "fence", "mesh", "hedge"
    lamp_spacing_m: Range
    balconies: float = 0.0  # chance a building has balconies
    relief: float = 0.0  # chance of pilasters and a cornice on the facade
    wing: float = 0.0  # chance of a wing behind the building (an L-shaped footprint)
    turned: float = 0.0  # chance the building stands turned off the street's line (detached houses)
    arcade: float = 0.0  # chance the ground floor is recessed behind columns
    bushes: float = 0.0  # shrubs per lot, in front yards and along lot fronts
    clusters: float = 0.0  # tree clusters (3-8 trees with undergrowth) per lot
    parking_lot: float = 0.0  # chance an empty lot is a car park
    driveway: float = 0.0  # chance a front yard holds a car
    utility_poles: float = 0.0  # chance a street side has wooden poles with wires
    furniture: float = 0.0  # bins, cabinets and bollards per 100 m of sidewalk


STYLES: tuple[StreetStyle, ...] = (
    StreetStyle("downtown", 0.25, (12, 30), (14, 25), (12, 40), (0.0, 1.0), 0.05,
                (Material.PLASTER, Material.BRICK, Material.GLASS), 0.5, 0.35, 0.4, 0.0,
                (8, 12), 0.2, 0.8, (), (22, 30),
                balconies=0.35, relief=0.4, wing=0.3, arcade=0.15, bushes=0.3, parking_lot=0.2, furniture=4.0),
    StreetStyle("residential", 0.3, (8, 14), (8, 12), (4, 9), (1.5, 5.0), 0.15,
                (Material.PLASTER, Material.BRICK), 0.0, 0.1, 0.2, 0.6,
                (6, 11), 1.3, 0.75, ("wall", "fence", "hedge", "hedge"), (28, 40),
                balconies=0.25, relief=0.1, wing=0.4, turned=0.4, bushes=3.0, clusters=0.15, driveway=0.35,
                utility_poles=0.5, furniture=1.0),
    StreetStyle("suburban", 0.15, (12, 20), (8, 12), (3.5, 7), (4.0, 9.0), 0.25,
                (Material.PLASTER, Material.BRICK, Material.STONE), 0.0, 0.0, 0.3, 0.7,
                (7, 12), 2.0, 0.6, ("hedge", "fence", "hedge", "mesh"), (30, 45),
                balconies=0.1, wing=0.5, turned=0.6, bushes=4.0, clusters=0.35, driveway=0.5, utility_poles=0.6,
                furniture=0.5),
    StreetStyle("industrial", 0.15, (25, 50), (20, 35), (6, 12), (4.0, 12.0), 0.25,
                (Material.METAL, Material.CONCRETE, Material.BRICK), 0.0, 0.0, 0.3, 0.0,
                None, 0.4, 0.5, ("wall", "mesh", "mesh"), (30, 45),
                relief=0.2, wing=0.5, bushes=0.8, clusters=0.1, parking_lot=0.5, utility_poles=0.4, furniture=1.5),
    StreetStyle("park", 0.15, (15, 25), (10, 15), (3, 6), (10.0, 25.0), 0.75,
                (Material.STONE, Material.PLASTER), 0.0, 0.0, 0.0, 0.3,
                (5, 9), 2.5, 0.35, ("mesh", "hedge", "fence"), (25, 35),
                bushes=3.0, clusters=0.8, furniture=1.5),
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
