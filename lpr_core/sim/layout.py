"""Where things stand: the ground mesh, and what lines each side of each street (lots with buildings and their
facade relief, lot fronts, yards with bushes and tree clusters, car parks, street trees, lamp posts, utility poles,
signs, street furniture, parked cars, lane markings) and each junction (traffic lights), checked against the
roads, the driven path and what already stands.

Positions are given in street coordinates (u along the segment, lateral distance from the centreline to one
side) and turned into world coordinates by the segment's frame, so the same code lines a curved grid street
and a real path. The ground is one height function (terrain, road camber, curb step, lot banks) that the
ground mesh and every object's base share.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from lpr_core.sim import meshes, objects
from lpr_core.sim.materials import BASE_COLOR, REFLECTIVITY, WINDOWED, Material, object_reflectivity
from lpr_core.sim.meshes import MeshBuilder
from lpr_core.sim.roads import CURB_EPS_M, GridRoads, RoadNetwork, StreetSegment, snap_points
from lpr_core.sim.styles import FACADE_COLORS, ROOF_COLORS, StreetStyle, draw_style, jitter_color
from lpr_core.sim.terrain import CURB_HEIGHT_M, Banks, Terrain

WORLD_MARGIN_M = 90.0  # build the world this far around the drive
GROUND_CELL_M = 0.5
KEEP_OUT_M = 2.2  # nothing stands closer than this to the driven path
OCCUPANCY_CELL_M = 1.0
SHOP_FLOOR_M = 4.3  # height of a glass shop-front ground floor
CAMBER = 0.015  # the road falls this much per metre from its centreline to the curbs


@dataclass(frozen=True)
class _Raster:
    """The nearest street's clearance, sidewalk width and centreline distance on the ground grid (bilinear)."""

    xs: np.ndarray
    ys: np.ndarray
    fields: np.ndarray  # len(xs) x len(ys) x 3

    def sample(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        xy = np.atleast_2d(xy)
        out = []
        for axis, coords in enumerate((self.xs, self.ys)):
            k = np.clip(np.searchsorted(coords, xy[:, axis]) - 1, 0, len(coords) - 2)
            t = np.clip((xy[:, axis] - coords[k]) / (coords[k + 1] - coords[k]), 0.0, 1.0)
            out.append((k, t[:, None]))
        (i, tx), (j, ty) = out
        f = self.fields
        v = (f[i, j] * (1 - tx) + f[i + 1, j] * tx) * (1 - ty) + (f[i, j + 1] * (1 - tx) + f[i + 1, j + 1] * tx) * ty
        return v[:, 0], v[:, 1], v[:, 2]


def _turn(points: np.ndarray, pivot: np.ndarray, angle: float) -> np.ndarray:
    """Points (n x 2) turned by angle about pivot (2,)."""
    if angle == 0.0:
        return points
    c, s = np.cos(angle), np.sin(angle)
    return (points - pivot) @ np.array([[c, s], [-s, c]]) + pivot


class Layout:
    """Accumulates the world's meshes in a MeshBuilder; each street side draws from its own random streams (one
    for its lots and buildings, one for vegetation, one for cars, one for poles and furniture), so that changing
    the vegetation or parked-car density leaves the buildings where they were."""

    def __init__(self, roads: RoadNetwork, terrain: Terrain, path_xy: np.ndarray, seed: int,
                 parked_car_density: float = 1.0, vegetation_density: float = 1.0) -> None:
        self.roads, self.terrain, self.seed = roads, terrain, seed
        self.cars, self.vegetation = float(parked_car_density), float(vegetation_density)
        self.path_tree = cKDTree(path_xy)
        self.lo = path_xy.min(axis=0) - WORLD_MARGIN_M
        self.hi = path_xy.max(axis=0) + WORLD_MARGIN_M
        self.occupied = np.zeros(np.ceil((self.hi - self.lo) / OCCUPANCY_CELL_M).astype(int) + 1, dtype=bool)
        self.builder = MeshBuilder()
        self.windows: dict[int, tuple[float, float, float]] = {}
        self.banks = Banks.random(np.random.default_rng([seed, 102]))
        self.raster: _Raster | None = None

    def build_all(self) -> None:
        self.ground()
        near = self.near_drive(self.roads.segments)
        for k, segment in enumerate(self.roads.segments):
            if near[k]:
                self.line_street(k, segment)
        if isinstance(self.roads, GridRoads):
            self.junction_lights(self.roads)

    def window_table(self) -> np.ndarray:
        """Per object id: (window pitch along the facade, floor height, first-floor z); zeros for no windows."""
        table = np.zeros((self.builder.n_objects, 3))
        for obj, params in self.windows.items():
            table[obj] = params
        return table

    # --- bookkeeping -------------------------------------------------------------------------------------------
    def near_drive(self, segments: list[StreetSegment]) -> np.ndarray:
        """For each segment: does any of it lie within WORLD_MARGIN_M of the drive?"""
        samples = [seg.frame(np.linspace(0.0, seg.length, max(2, int(seg.length / 5.0) + 1)))[0] for seg in segments]
        owner = np.concatenate([np.full(len(p), k) for k, p in enumerate(samples)])
        close = self.path_tree.query(np.concatenate(samples), distance_upper_bound=WORLD_MARGIN_M)[0] < WORLD_MARGIN_M
        return np.bincount(owner[close], minlength=len(segments)) > 0

    def _cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ij = np.clip(np.floor((xy - self.lo) / OCCUPANCY_CELL_M).astype(int), 0, np.array(self.occupied.shape) - 1)
        return ij[:, 0], ij[:, 1]

    def clearance(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distance beyond the nearest curb, sidewalk width) from the ground raster."""
        clear, sidewalk, _ = self.raster.sample(xy)
        return clear, sidewalk

    def footprint_ok(self, samples: np.ndarray, min_clear: float, max_clear: float = np.inf, max_occupied: float = 0.1) -> bool:
        """Every sample lies min_clear..max_clear beyond the curb, off the driven path, near the drive, on mostly free ground."""
        clear, _ = self.clearance(samples)
        if np.any(clear < min_clear) or np.any(clear > max_clear):
            return False
        to_path = self.path_tree.query(samples)[0]
        if np.any(to_path < KEEP_OUT_M) or np.any(to_path > WORLD_MARGIN_M):
            return False
        return float(self.occupied[self._cells(samples)].mean()) <= max_occupied

    def claim(self, samples: np.ndarray) -> None:
        self.occupied[self._cells(samples)] = True

    def surface_z(self, xy: np.ndarray, clear: np.ndarray, sidewalk: np.ndarray, centre_dist: np.ndarray) -> np.ndarray:
        """Ground height: terrain, minus the camber on the road; plus the curb, and a lot's bank beyond the sidewalk."""
        z = self.terrain.height(xy[:, 0], xy[:, 1])
        lot = z + CURB_HEIGHT_M + self.banks.height(xy, clear - sidewalk)
        return np.where(clear < 0, z - CAMBER * centre_dist, lot)

    def ground_z(self, xy: np.ndarray) -> np.ndarray:
        """Ground height (road, sidewalk or lot) at N x 2 points."""
        xy = np.atleast_2d(xy)
        return self.surface_z(xy, *self.raster.sample(xy))

    def local(self, segment: StreetSegment, side: int, u: np.ndarray | float, lateral: np.ndarray | float
              ) -> tuple[np.ndarray, np.ndarray]:
        """Street coordinates -> world xy (n x 2) and the street's heading there (n,)."""
        u, lateral = np.atleast_1d(u).astype(np.float64), np.atleast_1d(lateral).astype(np.float64)
        p, t = segment.frame(u)
        n = np.column_stack([-t[:, 1], t[:, 0]])
        return p + side * lateral[:, None] * n, np.arctan2(t[:, 1], t[:, 0])

    def rect_samples(self, segment: StreetSegment, side: int, u0: float, u1: float, l0: float, l1: float,
                     turn: float = 0.0, pivot: np.ndarray | None = None) -> np.ndarray:
        """Points covering a street-aligned rectangle ~0.7 m apart, edges included (turned about pivot)."""
        us = np.linspace(u0, u1, max(2, int((u1 - u0) / 0.7) + 2))
        ls = np.linspace(l0, l1, max(2, int((l1 - l0) / 0.7) + 2))
        U, L = np.meshgrid(us, ls, indexing="ij")
        points = self.local(segment, side, U.ravel(), L.ravel())[0]
        return points if pivot is None else _turn(points, pivot, turn)

    def box_at(self, segment: StreetSegment, side: int, u0: float, u1: float, l0: float, l1: float, z0: float,
               height: float, turn: float = 0.0, pivot: np.ndarray | None = None) -> meshes.Mesh:
        centre, yaw = self.local(segment, side, 0.5 * (u0 + u1), 0.5 * (l0 + l1))
        if pivot is not None:
            centre = _turn(centre, pivot, turn)
        return meshes.box(centre[0, 0], centre[0, 1], z0, u1 - u0, l1 - l0, height, float(yaw[0]) + turn)

    # --- ground ------------------------------------------------------------------------------------------------
    def ground(self) -> None:
        """Heightfield around the drive: road, curb step, sidewalk, lots; per-triangle material, a mottled shade and
        a patchy reflectivity (worn and repaired asphalt)."""
        axes = []
        for k, extra in enumerate(self.roads.ground_lines()):
            regular = np.arange(self.lo[k], self.hi[k] + GROUND_CELL_M, GROUND_CELL_M)
            axes.append(np.unique(np.concatenate([regular, extra[(extra > regular[0]) & (extra < regular[-1])]])))
        xs, ys = axes
        X, Y = np.meshgrid(xs, ys, indexing="ij")
        grid = np.column_stack([X.ravel(), Y.ravel()])
        clear, sidewalk, foot, dist, hw = self.roads.nearest(grid)
        self.raster = _Raster(xs, ys, np.stack([clear, sidewalk, dist], axis=-1).reshape(*X.shape, 3))
        CX, CY = np.meshgrid(0.5 * (xs[1:] + xs[:-1]), 0.5 * (ys[1:] + ys[:-1]), indexing="ij")
        keep = self.path_tree.query(np.column_stack([CX.ravel(), CY.ravel()]), distance_upper_bound=WORLD_MARGIN_M)[0]
        keep = (keep < WORLD_MARGIN_M).reshape(CX.shape)
        _, triangles = meshes.heightfield(xs, ys, np.zeros(X.shape), keep)
        # vertices near a curb or sidewalk edge move onto it (both ends of any crossing edge): sharp steps
        xy, dist = snap_points(grid, foot, dist, hw, sidewalk, np.sqrt(2.0) * GROUND_CELL_M)
        clear = dist - hw
        vertices = np.column_stack([xy, self.surface_z(xy, clear, sidewalk, dist)])
        tri_centres = (xy[triangles[:, 0]] + xy[triangles[:, 1]] + xy[triangles[:, 2]]) / 3.0
        clear_c = clear[triangles].mean(axis=1) + 2 * CURB_EPS_M  # the step's own (vertical) triangles are curb stone
        sidewalk_c = sidewalk[triangles].mean(axis=1)
        material = np.where(clear_c < 0, Material.ASPHALT, np.where(clear_c < sidewalk_c, Material.CONCRETE, Material.GRASS))
        rng = np.random.default_rng([self.seed, 101])
        cx, cy = tri_centres[:, 0], tri_centres[:, 1]
        mottle = np.sin(cx / 7.3 + 1.7 * np.sin(cy / 11.1))
        shade = 0.9 + 0.1 * mottle + rng.normal(0.0, 0.04, size=len(tri_centres))
        patches = np.sin(cx / 2.9 + np.sin(cy / 5.3)) * np.sin(cy / 3.7 + 0.8 * np.sin(cx / 4.1))
        rho = REFLECTIVITY[material] * np.exp(0.2 * mottle + 0.25 * patches + rng.normal(0.0, 0.15, size=len(tri_centres)))
        self.builder.add((vertices, triangles), material.astype(np.uint8), BASE_COLOR[material] * shade[:, None],
                         object_id=0, reflectivity=np.clip(rho, 0.01, 1.0))

    # --- one street --------------------------------------------------------------------------------------------
    def line_street(self, k: int, segment: StreetSegment) -> None:
        for side in (1, -1):
            streams = [np.random.default_rng([self.seed, 200 + s, k, side + 1]) for s in range(4)]
            lots, plants, cars, furniture = streams
            style = draw_style(lots)
            self.lots(segment, side, style, lots, plants, cars)
            self.street_trees(segment, side, style, plants)
            self.lamps(segment, side, style, furniture)
            self.parked_cars(segment, side, style, cars)
            self.sign(segment, side, furniture)
            self.poles_and_furniture(segment, side, style, furniture)
        self.markings(segment, np.random.default_rng([self.seed, 300, k]))

    def lots(self, segment: StreetSegment, side: int, style: StreetStyle, rng: np.random.Generator,
             plants: np.random.Generator, cars: np.random.Generator) -> None:
        """Lots of varied frontage, one after another: a building (or an empty lot: trees, or a car park), maybe a
        lot front, and a front yard with trees, bushes, a tree cluster or a car in the drive."""
        u = segment.clear_ends_m + float(rng.uniform(0.0, 2.0))
        end = segment.length - segment.clear_ends_m
        front = segment.half_width_m + segment.sidewalk_m
        while u < end - 2.0:
            width = float(rng.uniform(*style.frontage_m))
            u1 = min(u + width, end)
            facade = None
            if rng.random() >= style.empty_lot:
                facade = self.building(segment, side, u, u1 - u, front, style, rng)
            elif rng.random() < style.parking_lot:
                self.car_park(segment, side, u, u1, front, cars)
            else:
                for _ in range(plants.poisson((style.yard_trees + 1.0) * self.vegetation)):
                    self.tree_at(segment, side, u + plants.uniform(0, width), front + plants.uniform(2.0, 15.0), plants,
                                 min_clear=1.5)
                if plants.random() < style.clusters * self.vegetation:
                    self.tree_cluster(segment, side, u + 0.5 * width, front + float(plants.uniform(5.0, 12.0)), plants)
            if style.boundary and rng.random() < 0.75:
                kind = str(rng.choice(style.boundary))
                self.lot_front(segment, side, u, u1, front + 0.3, kind, rng)
            yard = (front + 0.8, (facade if facade is not None else front + 8.0) - 0.6)
            for _ in range(plants.poisson(style.yard_trees * self.vegetation)):
                self.tree_at(segment, side, u + plants.uniform(0, width), front + plants.uniform(1.5, 4.0), plants, min_clear=1.0)
            if yard[1] - yard[0] > 0.8:
                for _ in range(plants.poisson(style.bushes * self.vegetation)):
                    self.bush_at(segment, side, u + plants.uniform(0.5, width - 0.5), plants.uniform(*yard), plants)
            if yard[1] - yard[0] > 9.0 and plants.random() < style.clusters * self.vegetation:
                self.tree_cluster(segment, side, u + 0.5 * width, 0.5 * (yard[0] + yard[1]), plants)
            if facade is not None and yard[1] - yard[0] > 5.5 and cars.random() < style.driveway * self.cars:
                self.driveway_car(segment, side, u + float(cars.uniform(1.5, max(1.6, width - 1.5))), front, cars)
            u += width + float(rng.uniform(0.0, 3.0))

    def building(self, segment: StreetSegment, side: int, u0: float, width: float, front: float, style: StreetStyle,
                 rng: np.random.Generator) -> float | None:
        """One to three blocks of different height and setback, maybe turned off the street's line, with a wing
        behind (an L), a shop floor or an arcade, an upper tier, a gable roof or rooftop plant, balconies, pilasters
        and a cornice; plaster, brick and concrete facades get a window grid. Returns the facade's lateral
        distance from the centreline (None when nothing fitted)."""
        if width < 5.0:
            return None
        depth, height = float(rng.uniform(*style.depth_m)), float(rng.uniform(*style.height_m))
        setback = float(rng.uniform(*style.setback_m))
        facade = Material(rng.choice(style.facades))
        palette = FACADE_COLORS[facade]
        color = jitter_color(rng, palette[int(rng.integers(len(palette)))])
        rho = object_reflectivity(rng, facade, 0.2)
        n_parts = int(rng.integers(2, 4)) if rng.random() < style.stepped else 1
        edges = np.concatenate([[0.0], np.sort(rng.uniform(0.25, 0.75, size=n_parts - 1)) * width, [width]]) + u0
        obj = self.builder.new_object()
        shop = rng.random() < style.glass_ground_floor
        arcade = shop and rng.random() < style.arcade
        floor_m, pitch = float(rng.uniform(3.0, 3.6)), float(rng.uniform(2.2, 3.6))
        turn = float(rng.normal(0.0, np.radians(8.0))) if rng.random() < style.turned else 0.0
        pivot = self.local(segment, side, u0 + width / 2, front + setback + depth / 2)[0][0]
        balconies = rng.random() < style.balconies and facade in WINDOWED
        relief = rng.random() < style.relief
        place = {"turn": turn, "pivot": pivot}
        z_first = facade_l = None
        for a, b in itertools.pairwise(edges):
            h = height if z_first is None else max(3.0, height * float(rng.uniform(0.6, 1.4)))
            step_back = float(rng.uniform(0.0, 2.5)) if z_first is not None else 0.0
            fit = self.fit_footprint(segment, side, a, b, front, setback + step_back, depth, place)
            if fit is None:
                continue
            a, b, l0, depth, samples = fit
            self.claim(samples)
            z0 = float(self.ground_z(samples).min()) - 0.5  # sunk into the slope
            z_body = z0
            if shop:
                glass = jitter_color(rng, FACADE_COLORS[Material.GLASS][0])
                recess = 2.2 if arcade else 0.4
                shop_floor = self.box_at(segment, side, a, b, l0 + recess, l0 + depth, z0, SHOP_FLOOR_M, **place)
                self.builder.add(shop_floor, Material.GLASS, glass, obj)
                if arcade:
                    for u in np.arange(a + 0.4, b - 0.2, float(rng.uniform(3.5, 4.5))):
                        column = self.box_at(segment, side, u - 0.2, u + 0.2, l0, l0 + 0.4, z0, SHOP_FLOOR_M + 0.1, **place)
                        self.builder.add(column, facade, color, obj, rho)
                z_body = z0 + SHOP_FLOOR_M
            top = z0 + 0.5 + h
            self.builder.add(self.box_at(segment, side, a, b, l0, l0 + depth, z_body, top - z_body, **place), facade, color,
                             obj, rho)
            self.roof(segment, side, a, b, l0, depth, top, h, facade, color, style, obj, rng, place)
            z_from = z_body + (0.0 if shop else floor_m)
            if relief:
                self.pilasters(segment, side, a, b, l0, z_body, top, pitch, facade, color, obj, rho, place)
            if balconies and top - z_from > 3.0:
                self.balconies(segment, side, a, b, l0, z_from, top, floor_m, pitch, obj, rng, place)
            if z_first is None:
                z_first, facade_l = z_body + (0.0 if shop else 0.8), l0
                self.wing(segment, side, edges, l0, depth, z0, h, facade, color, obj, rho, rng, style, place)
        if z_first is not None and facade in WINDOWED:
            self.windows[obj] = (pitch, floor_m, z_first)
        return facade_l

    def fit_footprint(self, segment: StreetSegment, side: int, a: float, b: float, front: float, setback: float,
                      depth: float, place: dict) -> tuple[float, float, float, float, np.ndarray] | None:
        """The building part's extent along the street, facade lateral, depth and footprint samples, shrinking its
        setback, depth (to 5 m) and width until it fits the block between the streets; None when it does not fit."""
        trim = 0.2 * (b - a)
        for keep_setback, keep_depth, cut in ((1.0, 1.0, 0.0), (1.0, 0.7, 0.0), (0.6, 0.55, 1.0), (0.6, 0.4, 2.0)):
            d = max(5.0, depth * keep_depth)
            l0 = front + max(0.4, setback * keep_setback)
            samples = self.rect_samples(segment, side, a + cut * trim, b - cut * trim, l0, l0 + d, **place)
            if self.footprint_ok(samples, min_clear=segment.sidewalk_m + 0.3):
                return a + cut * trim, b - cut * trim, l0, d, samples
        return None

    def wing(self, segment: StreetSegment, side: int, edges: np.ndarray, l0: float, depth: float, z0: float, h: float,
             facade: Material, color: np.ndarray, obj: int, rho: float, rng: np.random.Generator, style: StreetStyle,
             place: dict) -> None:
        """A lower wing reaching back from one end of the building: an L-shaped footprint."""
        if rng.random() >= style.wing:
            return
        span = float(edges[-1] - edges[0]) * float(rng.uniform(0.3, 0.5))
        a = float(edges[0]) if rng.random() < 0.5 else float(edges[-1]) - span
        back = l0 + depth
        reach = float(rng.uniform(5.0, 12.0))
        samples = self.rect_samples(segment, side, a, a + span, back, back + reach, **place)
        if self.footprint_ok(samples, min_clear=segment.sidewalk_m + 3.0, max_occupied=0.3):
            self.claim(samples)
            height = max(3.0, h * float(rng.uniform(0.5, 0.9)))
            self.builder.add(self.box_at(segment, side, a, a + span, back - 0.5, back + reach, z0, height + 0.5, **place),
                             facade, color * 0.97, obj, rho)

    def pilasters(self, segment: StreetSegment, side: int, a: float, b: float, l0: float, z_body: float, top: float,
                  pitch: float, facade: Material, color: np.ndarray, obj: int, rho: float, place: dict) -> None:
        """Facade relief: ribs standing 0.25 m proud between the window columns, and a cornice at the top."""
        for u in np.arange(a + pitch, b - 0.3, pitch):
            rib = self.box_at(segment, side, u - 0.2, u + 0.2, l0 - 0.25, l0 + 0.05, z_body, top - z_body, **place)
            self.builder.add(rib, facade, color * 0.95, obj, rho)
        cornice = self.box_at(segment, side, a, b, l0 - 0.45, l0 + 0.3, top - 0.5, 0.5, **place)
        self.builder.add(cornice, facade, color * 0.9, obj, rho)

    def balconies(self, segment: StreetSegment, side: int, a: float, b: float, l0: float, z_from: float, top: float,
                  floor_m: float, pitch: float, obj: int, rng: np.random.Generator, place: dict) -> None:
        """Balconies on up to eight floors in every first or second window column, over the front yard or sidewalk."""
        every = pitch * float(rng.choice([1.0, 2.0, 2.0]))
        width = float(rng.uniform(1.6, max(1.7, min(3.4, every - 0.3))))
        depth = float(rng.uniform(0.9, 1.6))
        glass = bool(rng.random() < 0.5)
        columns = np.arange(a + 0.5 * every + 0.5, b - 0.5 * width - 0.3, every)
        levels = np.arange(z_from, top - 1.6, floor_m)[:8]
        for u in columns:
            centre, yaw = self.local(segment, side, u, l0 - depth / 2)
            centre = _turn(centre, place["pivot"], place["turn"])[0]
            out = float(yaw[0]) + place["turn"] - side * np.pi / 2  # towards the street
            for z in levels:
                objects.balcony(self.builder, centre, out, float(z), width, depth, glass, obj)

    def roof(self, segment: StreetSegment, side: int, a: float, b: float, l0: float, depth: float, top: float, h: float,
             facade: Material, color: np.ndarray, style: StreetStyle, obj: int, rng: np.random.Generator, place: dict) -> None:
        if h > 10.0 and rng.random() < style.upper_tier:
            inset = float(rng.uniform(2.0, 4.0))
            tier = self.box_at(segment, side, a + 1.0, b - 1.0, l0 + inset, l0 + depth, top, float(rng.uniform(3.0, 10.0)),
                               **place)
            self.builder.add(tier, facade, color * 0.93, obj)
        elif h < 12.0 and rng.random() < style.gable:
            centre, yaw = self.local(segment, side, 0.5 * (a + b), l0 + depth / 2)
            centre = _turn(centre, place["pivot"], place["turn"])
            roof = meshes.gable_roof(centre[0, 0], centre[0, 1], top, b - a + 0.6, depth + 0.6, float(rng.uniform(1.5, 3.5)),
                                     float(yaw[0]) + place["turn"])
            self.builder.add(roof, Material.ROOF, jitter_color(rng, ROOF_COLORS[int(rng.integers(len(ROOF_COLORS)))]), obj)
        elif rng.random() < 0.3:
            plant = self.box_at(segment, side, a + 2.0, a + 5.0, l0 + 4.0, l0 + 7.0, top, 2.0, **place)
            self.builder.add(plant, Material.METAL, (130, 130, 130), obj)

    def lot_front(self, segment: StreetSegment, side: int, u0: float, u1: float, lateral: float, kind: str,
                  rng: np.random.Generator) -> None:
        """A garden wall, a railing fence, a chain-link fence or a hedge along the back of the sidewalk, with a 3 m gate."""
        gate = float(rng.uniform(u0, max(u0, u1 - 3.0)))
        for a, b in ((u0 + 0.5, gate), (gate + 3.0, u1 - 0.5)):
            if b - a < 1.0:
                continue
            samples = self.rect_samples(segment, side, a, b, lateral - 0.2, lateral + 0.2)
            if not self.footprint_ok(samples, min_clear=segment.sidewalk_m + 0.05, max_occupied=0.0):
                continue
            self.claim(samples)
            z0 = float(self.ground_z(samples).min()) - 0.2
            h = float(rng.uniform(0.8, 2.2) if kind == "wall" else rng.uniform(1.0, 2.0))
            if kind == "wall":
                stone = jitter_color(rng, FACADE_COLORS[Material.STONE][int(rng.integers(2))])
                wall = self.box_at(segment, side, a, b, lateral - 0.15, lateral + 0.15, z0, h + 0.2)
                self.builder.add(wall, Material.STONE, stone, self.builder.new_object(), object_reflectivity(rng, Material.STONE))
            elif kind in ("fence", "mesh"):
                spacing = 2.4 if kind == "fence" else 2.8
                posts, _ = self.local(segment, side, np.arange(a, b + 1e-6, spacing), lateral)
                rails = [self.box_at(segment, side, a, b, lateral - 0.02, lateral + 0.02, z, 0.06)
                         for z in ((z0 + 0.45, z0 + h + 0.1) if kind == "fence" else (z0 + h + 0.1,))]
                panels = None
                if kind == "mesh":
                    panels = [self.box_at(segment, side, a, b, lateral - 0.015, lateral + 0.015, z0 + 0.2, h)]
                objects.fence(self.builder, posts, rails, z0, h + 0.2, panels)
            else:
                starts = np.arange(a, b, 4.0)
                ends = np.minimum(starts + 4.0, b)
                centres, yaws = self.local(segment, side, 0.5 * (starts + ends), lateral)
                objects.hedge(self.builder, centres, yaws, ends - starts, z0 + 0.2, h, rng)

    # --- vegetation --------------------------------------------------------------------------------------------
    def street_trees(self, segment: StreetSegment, side: int, style: StreetStyle, rng: np.random.Generator) -> None:
        if style.tree_spacing_m is None or rng.random() < 0.15 or self.vegetation <= 0:
            return
        lateral = segment.half_width_m + min(1.2, segment.sidewalk_m / 2)
        u = float(rng.uniform(2.0, 8.0)) + segment.clear_ends_m
        while u < segment.length - segment.clear_ends_m:
            self.tree_at(segment, side, u + rng.uniform(-1.0, 1.0), lateral, rng, min_clear=0.5)
            u += float(rng.uniform(*style.tree_spacing_m)) / self.vegetation

    def tree_at(self, segment: StreetSegment, side: int, u: float, lateral: float, rng: np.random.Generator,
                min_clear: float, scale: float = 1.0) -> None:
        xy, _ = self.local(segment, side, u, lateral)
        trunk_r = float(rng.uniform(0.12, 0.3)) * scale
        ring = xy + trunk_r * np.column_stack([np.cos(np.arange(6)), np.sin(np.arange(6))])
        if not self.footprint_ok(np.vstack([xy, ring]), min_clear=min_clear, max_occupied=0.0):
            return
        self.claim(xy)
        z0 = float(self.ground_z(xy)[0]) - 0.1
        objects.tree(self.builder, float(xy[0, 0]), float(xy[0, 1]), z0, trunk_r, rng, scale)

    def bush_at(self, segment: StreetSegment, side: int, u: float, lateral: float, rng: np.random.Generator,
                min_clear: float | None = None) -> None:
        radius, height = float(rng.uniform(0.4, 1.3)), float(rng.uniform(0.5, 1.7))
        xy, _ = self.local(segment, side, u, lateral)
        ring = xy + radius * 0.8 * np.column_stack([np.cos(np.arange(0, 6.3, 1.05)), np.sin(np.arange(0, 6.3, 1.05))])
        floor = segment.sidewalk_m + 0.2 if min_clear is None else min_clear
        if not self.footprint_ok(np.vstack([xy, ring]), min_clear=floor, max_occupied=0.0):
            return
        self.claim(xy)
        objects.bush(self.builder, float(xy[0, 0]), float(xy[0, 1]), float(self.ground_z(xy)[0]) - 0.05, radius, height, rng)

    def tree_cluster(self, segment: StreetSegment, side: int, u: float, lateral: float, rng: np.random.Generator) -> None:
        """3-8 trees of mixed size a few metres apart, with undergrowth."""
        spread = float(rng.uniform(3.0, 6.0))
        for _ in range(int(rng.integers(3, 9))):
            du, dl = rng.normal(0.0, spread, size=2)
            self.tree_at(segment, side, u + du, lateral + dl, rng, min_clear=segment.sidewalk_m + 0.5,
                         scale=float(rng.uniform(0.6, 1.2)))
        for _ in range(int(rng.integers(2, 8))):
            du, dl = rng.normal(0.0, spread * 1.2, size=2)
            self.bush_at(segment, side, u + du, lateral + dl, rng)

    # --- street furniture ------------------------------------------------------------------------------------------
    def lamps(self, segment: StreetSegment, side: int, style: StreetStyle, rng: np.random.Generator) -> None:
        if rng.random() < 0.25:
            return
        u = float(rng.uniform(3.0, 15.0)) + segment.clear_ends_m
        while u < segment.length - segment.clear_ends_m:
            xy, yaw = self.local(segment, side, u, segment.half_width_m + 0.45)
            if self.footprint_ok(xy, min_clear=0.2, max_occupied=0.0):
                self.claim(xy)
                towards_road = -side * np.array([-np.sin(yaw[0]), np.cos(yaw[0])])
                z0 = float(self.ground_z(xy)[0]) - 0.1
                objects.lamp_post(self.builder, float(xy[0, 0]), float(xy[0, 1]), z0, towards_road, float(yaw[0]), rng)
            u += float(rng.uniform(*style.lamp_spacing_m))

    def sign(self, segment: StreetSegment, side: int, rng: np.random.Generator) -> None:
        """A sign near the junction ahead of the traffic on this side (right-hand traffic), and maybe one mid-block."""
        if rng.random() < 0.4 or segment.length < 2 * segment.clear_ends_m + 6.0:
            return
        u = segment.clear_ends_m + 1.5 if side > 0 else segment.length - segment.clear_ends_m - 1.5
        spots = [u] + ([float(rng.uniform(segment.clear_ends_m, segment.length - segment.clear_ends_m))]
                       if rng.random() < 0.4 else [])
        for u in spots:
            xy, yaw = self.local(segment, side, u, segment.half_width_m + 0.4)
            if self.footprint_ok(xy, min_clear=0.1, max_occupied=0.0):
                self.claim(xy)
                z0 = float(self.ground_z(xy)[0]) - 0.1
                objects.sign_post(self.builder, float(xy[0, 0]), float(xy[0, 1]), z0, float(yaw[0]), rng)

    def poles_and_furniture(self, segment: StreetSegment, side: int, style: StreetStyle, rng: np.random.Generator) -> None:
        """Wooden utility poles with wires between them; bins, cabinets and rows of bollards on the sidewalk."""
        lo, hi = segment.clear_ends_m, segment.length - segment.clear_ends_m
        if rng.random() < style.utility_poles:
            lateral = segment.half_width_m + min(0.7, 0.3 * segment.sidewalk_m)
            u, previous = lo + float(rng.uniform(2.0, 10.0)), None
            while u < hi:
                xy, yaw = self.local(segment, side, u, lateral)
                if self.footprint_ok(xy, min_clear=0.2, max_occupied=0.0):
                    self.claim(xy)
                    ends = objects.utility_pole(self.builder, float(xy[0, 0]), float(xy[0, 1]), float(self.ground_z(xy)[0]) - 0.2,
                                                float(yaw[0]), rng)
                    if previous is not None:
                        objects.wires(self.builder, previous, ends)
                    previous = ends
                u += float(rng.uniform(28.0, 42.0))
        for _ in range(rng.poisson(style.furniture * max(0.0, hi - lo) / 100.0)):
            u = float(rng.uniform(lo, max(lo, hi)))
            if rng.random() < 0.7:
                xy, yaw = self.local(segment, side, u, segment.half_width_m + segment.sidewalk_m - 0.5)
                if self.footprint_ok(xy, min_clear=0.3, max_occupied=0.0):
                    self.claim(xy)
                    objects.bin_box(self.builder, float(xy[0, 0]), float(xy[0, 1]), float(self.ground_z(xy)[0]) - 0.05,
                                    float(yaw[0]), rng)
            else:
                xy, _ = self.local(segment, side, u + np.arange(int(rng.integers(3, 7))) * 1.5, segment.half_width_m + 0.35)
                if self.footprint_ok(xy, min_clear=0.1, max_occupied=0.0):
                    self.claim(xy)
                    objects.bollards(self.builder, xy, self.ground_z(xy) - 0.05)

    def junction_lights(self, roads: GridRoads) -> None:
        """Traffic lights on two opposite corners of a third of the junctions near the drive."""
        n, m = roads.junctions.shape[:2]
        for i in range(1, n - 1):
            for j in range(1, m - 1):
                centre = roads.junctions[i, j]
                if self.path_tree.query(centre)[0] > 60.0:
                    continue
                rng = np.random.default_rng([self.seed, 400, i, j])
                if rng.random() > 0.35:
                    continue
                along_x = roads.junctions[i, j + 1] - roads.junctions[i, j - 1]  # the x-line's direction here
                along_y = roads.junctions[i + 1, j] - roads.junctions[i - 1, j]
                along_x, along_y = along_x / np.linalg.norm(along_x), along_y / np.linalg.norm(along_y)
                sin = abs(along_x[0] * along_y[1] - along_x[1] * along_y[0])
                first = int(rng.integers(2))
                for a, b in ((1, 1), (-1, -1)) if first else ((1, -1), (-1, 1)):
                    corner = centre + (a * (roads.hw_y[j] + 0.7) * along_x + b * (roads.hw_x[i] + 0.7) * along_y) / sin
                    if not self.footprint_ok(corner[None], min_clear=0.2, max_clear=2.5, max_occupied=0.0):
                        continue
                    self.claim(corner[None])
                    towards = centre - corner
                    arm = float(min(4.5, 0.7 * np.linalg.norm(towards)))
                    objects.traffic_light(self.builder, float(corner[0]), float(corner[1]), float(self.ground_z(corner)[0]) - 0.1,
                                          towards / np.linalg.norm(towards), arm, rng)

    # --- cars ----------------------------------------------------------------------------------------------------
    def _car_fits(self, centre: np.ndarray, heading: float, length: float, width: float, min_clear: float,
                  max_clear: float = np.inf) -> np.ndarray | None:
        """The footprint samples of a car (centre, heading) if it fits there, else None."""
        u, v = np.meshgrid(np.linspace(-length / 2, length / 2, 7), np.linspace(-width / 2, width / 2, 3), indexing="ij")
        c, s = np.cos(heading), np.sin(heading)
        samples = centre + np.column_stack([u.ravel() * c - v.ravel() * s, u.ravel() * s + v.ravel() * c])
        return samples if self.footprint_ok(samples, min_clear, max_clear, max_occupied=0.0) else None

    def _car_size(self, rng: np.random.Generator) -> tuple[bool, float, float]:
        van = rng.random() < 0.15
        length = float(rng.uniform(4.8, 5.6) if van else rng.uniform(3.7, 4.9))
        width = float(rng.uniform(1.85, 2.0) if van else rng.uniform(1.65, 1.9))
        return van, length, width

    def parked_cars(self, segment: StreetSegment, side: int, style: StreetStyle, rng: np.random.Generator) -> None:
        """Cars (one in seven a van) along the curb, with traffic, at varied gaps and not quite straight (now and
        then one badly parked); not in junctions."""
        if rng.random() < 0.1:
            return
        u = segment.clear_ends_m + 5.0 + float(rng.uniform(0.0, 3.0))
        while u < segment.length - segment.clear_ends_m - 5.0:
            van, length, width = self._car_size(rng)
            if rng.random() < style.parking * self.cars:
                askew = rng.random() < 0.07
                lateral = segment.half_width_m - 0.25 - width / 2 - float(rng.uniform(0.0, 0.5 if askew else 0.3))
                centre, yaw = self.local(segment, side, u + length / 2, lateral)
                heading = float(yaw[0]) + (0.0 if side < 0 else np.pi) + float(rng.normal(0.0, 0.12 if askew else 0.035))
                samples = self._car_fits(centre[0], heading, length, width, min_clear=-2.6, max_clear=0.05)
                if samples is not None:
                    self.claim(samples)
                    objects.car(self.builder, centre[0], float(self.ground_z(centre)[0]), heading, length, width, van, rng)
            u += length + float(rng.uniform(0.7, 3.5))

    def car_park(self, segment: StreetSegment, side: int, u0: float, u1: float, front: float, rng: np.random.Generator) -> None:
        """An empty lot used as a car park: one or two rows of cars parked nose in or out, at right angles to the street."""
        for row in range(int(rng.integers(1, 3))):
            lateral = front + 3.5 + row * 11.0
            for u in np.arange(u0 + 1.5, u1 - 1.5, float(rng.uniform(2.5, 2.9))):
                if rng.random() >= min(1.0, 0.7 * self.cars):
                    continue
                van, length, width = self._car_size(rng)
                centre, yaw = self.local(segment, side, u, lateral)
                heading = float(yaw[0]) + side * np.pi / 2 + (np.pi if rng.random() < 0.3 else 0.0) + float(rng.normal(0.0, 0.05))
                samples = self._car_fits(centre[0], heading, length, width, min_clear=segment.sidewalk_m + 0.3)
                if samples is not None:
                    self.claim(samples)
                    objects.car(self.builder, centre[0], float(self.ground_z(centre)[0]), heading, length, width, van, rng)

    def driveway_car(self, segment: StreetSegment, side: int, u: float, front: float, rng: np.random.Generator) -> None:
        """A car in a front yard, nose to the house."""
        van, length, width = self._car_size(rng)
        centre, yaw = self.local(segment, side, u, front + 0.8 + length / 2)
        heading = float(yaw[0]) + side * np.pi / 2 + float(rng.normal(0.0, 0.08))
        samples = self._car_fits(centre[0], heading, length, width, min_clear=segment.sidewalk_m + 0.3)
        if samples is not None:
            self.claim(samples)
            objects.car(self.builder, centre[0], float(self.ground_z(centre)[0]), heading, length, width, van, rng)

    def markings(self, segment: StreetSegment, rng: np.random.Generator) -> None:
        """Dashed centre line, parking-lane lines on wide streets, zebra crossings at some junctions (1 cm proud)."""
        lo, hi = segment.clear_ends_m, segment.length - segment.clear_ends_m
        if hi - lo < 4.0:
            return
        strips: list[tuple[float, float, float, float]] = []  # (u0, u1, lateral0, lateral1), lateral to the left
        if segment.half_width_m >= 5.0:
            phase = float(rng.uniform(0.0, 9.0))
            strips += [(u0, u0 + 3.0, -0.075, 0.075) for u0 in np.arange(lo + phase, hi - 3.0, 9.0)]
        if segment.half_width_m >= 6.5:
            edge = segment.half_width_m - 2.3
            for u0 in np.arange(lo, hi - 0.5, 3.0):
                u1 = min(u0 + 3.0, hi)
                strips += [(u0, u1, edge - 0.06, edge + 0.06), (u0, u1, -edge - 0.06, -edge + 0.06)]
        for end in (lo, hi - 3.0):
            if segment.clear_ends_m > 0 and rng.random() < 0.5:
                lats = np.arange(-segment.half_width_m + 0.5, segment.half_width_m - 0.5, 1.0)
                strips += [(end, end + 3.0, lat, lat + 0.5) for lat in lats]
        if not strips:
            return
        s = np.asarray(strips)
        corners_u = np.stack([s[:, 0], s[:, 1], s[:, 1], s[:, 0]], axis=1)
        corners_l = np.stack([s[:, 2], s[:, 2], s[:, 3], s[:, 3]], axis=1)
        xy, _ = self.local(segment, 1, corners_u.ravel(), corners_l.ravel())
        corners = np.column_stack([xy, self.ground_z(xy) + 0.01]).reshape(-1, 4, 3)
        self.builder.add(meshes.quads(corners), Material.LANE_PAINT, (225, 225, 215), object_id=0,
                         reflectivity=object_reflectivity(rng, Material.LANE_PAINT, 0.15))
