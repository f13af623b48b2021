"""Where things stand: the ground mesh, and what lines each side of each street (lots with buildings, lot fronts,
street trees, lamp posts, signs, parked cars, lane markings), checked against the roads, the driven path and
what already stands.

Positions are given in street coordinates (u along the segment, lateral distance from the centreline to one
side) and turned into world coordinates by the segment's frame, so the same code lines a straight grid street
and a curved real path.
"""

from __future__ import annotations

import itertools

import numpy as np
from scipy.spatial import cKDTree

from lpr_core.sim import meshes, objects
from lpr_core.sim.materials import BASE_COLOR, WINDOWED, Material
from lpr_core.sim.meshes import MeshBuilder
from lpr_core.sim.roads import CURB_EPS_M, RoadNetwork, StreetSegment
from lpr_core.sim.styles import FACADE_COLORS, ROOF_COLORS, StreetStyle, draw_style, jitter_color
from lpr_core.sim.terrain import CURB_HEIGHT_M, Terrain

WORLD_MARGIN_M = 90.0  # build the world this far around the drive
GROUND_CELL_M = 0.5
KEEP_OUT_M = 2.2  # nothing stands closer than this to the driven path
OCCUPANCY_CELL_M = 1.0
SHOP_FLOOR_M = 4.3  # height of a glass shop-front ground floor


class Layout:
    """Accumulates the world's meshes in a MeshBuilder; each street side draws from its own random stream."""

    def __init__(self, roads: RoadNetwork, terrain: Terrain, path_xy: np.ndarray, seed: int) -> None:
        self.roads, self.terrain, self.seed = roads, terrain, seed
        self.path_tree = cKDTree(path_xy)
        self.lo = path_xy.min(axis=0) - WORLD_MARGIN_M
        self.hi = path_xy.max(axis=0) + WORLD_MARGIN_M
        self.occupied = np.zeros(np.ceil((self.hi - self.lo) / OCCUPANCY_CELL_M).astype(int) + 1, dtype=bool)
        self.builder = MeshBuilder()
        self.windows: dict[int, tuple[float, float, float]] = {}

    def build_all(self) -> None:
        self.ground()
        for k, segment in enumerate(self.roads.segments):
            if self.near_drive(segment):
                self.line_street(k, segment)

    def window_table(self) -> np.ndarray:
        """Per object id: (window pitch along the facade, floor height, first-floor z); zeros for no windows."""
        table = np.zeros((self.builder.n_objects, 3))
        for obj, params in self.windows.items():
            table[obj] = params
        return table

    # --- bookkeeping -------------------------------------------------------------------------------------------
    def near_drive(self, segment: StreetSegment) -> bool:
        p, _ = segment.frame(np.linspace(0.0, segment.length, max(2, int(segment.length / 5.0) + 1)))
        return bool(np.any(self.path_tree.query(p)[0] < WORLD_MARGIN_M))

    def _cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ij = np.clip(np.floor((xy - self.lo) / OCCUPANCY_CELL_M).astype(int), 0, np.array(self.occupied.shape) - 1)
        return ij[:, 0], ij[:, 1]

    def footprint_ok(self, samples: np.ndarray, min_clear: float, max_clear: float = np.inf, max_occupied: float = 0.1) -> bool:
        """Every sample lies min_clear..max_clear beyond the curb, off the driven path, near the drive, on mostly free ground."""
        clear, _ = self.roads.clearance(samples)
        if np.any(clear < min_clear) or np.any(clear > max_clear):
            return False
        to_path = self.path_tree.query(samples)[0]
        if np.any(to_path < KEEP_OUT_M) or np.any(to_path > WORLD_MARGIN_M):
            return False
        return float(self.occupied[self._cells(samples)].mean()) <= max_occupied

    def claim(self, samples: np.ndarray) -> None:
        self.occupied[self._cells(samples)] = True

    def ground_z(self, xy: np.ndarray) -> np.ndarray:
        return self.terrain.height(xy[..., 0], xy[..., 1])

    def local(self, segment: StreetSegment, side: int, u: np.ndarray | float, lateral: np.ndarray | float
              ) -> tuple[np.ndarray, np.ndarray]:
        """Street coordinates -> world xy (n x 2) and the street's heading there (n,)."""
        u, lateral = np.atleast_1d(u).astype(np.float64), np.atleast_1d(lateral).astype(np.float64)
        p, t = segment.frame(u)
        n = np.column_stack([-t[:, 1], t[:, 0]])
        return p + side * lateral[:, None] * n, np.arctan2(t[:, 1], t[:, 0])

    def rect_samples(self, segment: StreetSegment, side: int, u0: float, u1: float, l0: float, l1: float) -> np.ndarray:
        """Points covering a street-aligned rectangle ~0.7 m apart, edges included."""
        us = np.linspace(u0, u1, max(2, int((u1 - u0) / 0.7) + 2))
        ls = np.linspace(l0, l1, max(2, int((l1 - l0) / 0.7) + 2))
        U, L = np.meshgrid(us, ls, indexing="ij")
        return self.local(segment, side, U.ravel(), L.ravel())[0]

    def box_at(self, segment: StreetSegment, side: int, u0: float, u1: float, l0: float, l1: float, z0: float,
               height: float) -> meshes.Mesh:
        centre, yaw = self.local(segment, side, 0.5 * (u0 + u1), 0.5 * (l0 + l1))
        return meshes.box(centre[0, 0], centre[0, 1], z0, u1 - u0, l1 - l0, height, float(yaw[0]))

    # --- ground ------------------------------------------------------------------------------------------------
    def ground(self) -> None:
        """Heightfield around the drive: road, curb step, sidewalk, lots; per-triangle material and a mottled shade."""
        axes = []
        for k, extra in enumerate(self.roads.ground_lines()):
            regular = np.arange(self.lo[k], self.hi[k] + GROUND_CELL_M, GROUND_CELL_M)
            axes.append(np.unique(np.concatenate([regular, extra[(extra > regular[0]) & (extra < regular[-1])]])))
        xs, ys = axes
        CX, CY = np.meshgrid(0.5 * (xs[1:] + xs[:-1]), 0.5 * (ys[1:] + ys[:-1]), indexing="ij")
        keep = self.path_tree.query(np.column_stack([CX.ravel(), CY.ravel()]), distance_upper_bound=WORLD_MARGIN_M)[0]
        keep = (keep < WORLD_MARGIN_M).reshape(CX.shape)
        vertices, triangles = meshes.heightfield(xs, ys, np.zeros((len(xs), len(ys))), keep)
        xy = self.roads.snap_to_edges(vertices[:, :2], np.sqrt(2.0) * GROUND_CELL_M)  # both ends of any crossing edge
        clear, _ = self.roads.clearance(xy)
        vertices = np.column_stack([xy, self.terrain.height(xy[:, 0], xy[:, 1]) + CURB_HEIGHT_M * (clear >= 0.0)])
        mesh = (vertices, triangles)
        tri_centres = vertices[triangles, :2].mean(axis=1)
        clear_c, sidewalk_c = self.roads.clearance(tri_centres)
        clear_c += 2 * CURB_EPS_M  # the step's own (vertical) triangles are the curb stone, not road
        material = np.where(clear_c < 0, Material.ASPHALT, np.where(clear_c < sidewalk_c, Material.CONCRETE, Material.GRASS))
        rng = np.random.default_rng([self.seed, 101])
        shade = 0.9 + 0.1 * np.sin(tri_centres[:, 0] / 7.3 + 1.7 * np.sin(tri_centres[:, 1] / 11.1))
        shade += rng.normal(0.0, 0.04, size=len(tri_centres))
        self.builder.add(mesh, material.astype(np.uint8), BASE_COLOR[material] * shade[:, None], object_id=0)

    # --- one street --------------------------------------------------------------------------------------------
    def line_street(self, k: int, segment: StreetSegment) -> None:
        for side in (1, -1):
            rng = np.random.default_rng([self.seed, 200, k, side + 1])
            style = draw_style(rng)
            self.lots(segment, side, style, rng)
            self.street_trees(segment, side, style, rng)
            self.lamps(segment, side, style, rng)
            self.parked_cars(segment, side, style, rng)
            self.sign(segment, side, rng)
        self.markings(segment, np.random.default_rng([self.seed, 300, k]))

    def lots(self, segment: StreetSegment, side: int, style: StreetStyle, rng: np.random.Generator) -> None:
        """Lots of varied frontage, one after another: a building (or an empty lot with trees), maybe a lot front."""
        u = float(rng.uniform(0.0, 4.0))
        front = segment.half_width_m + segment.sidewalk_m
        while u < segment.length:
            width = float(rng.uniform(*style.frontage_m))
            if rng.random() >= style.empty_lot:
                self.building(segment, side, u, min(width, segment.length - u), front, style, rng)
            else:
                for _ in range(rng.poisson(style.yard_trees + 1.0)):
                    self.tree_at(segment, side, u + rng.uniform(0, width), front + rng.uniform(2.0, 15.0), rng, min_clear=1.5)
            if style.boundary and rng.random() < 0.6:
                kind = str(rng.choice(style.boundary))
                self.lot_front(segment, side, u, min(u + width, segment.length), front + 0.3, kind, rng)
            for _ in range(rng.poisson(style.yard_trees)):
                self.tree_at(segment, side, u + rng.uniform(0, width), front + rng.uniform(1.5, 4.0), rng, min_clear=1.0)
            u += width + float(rng.uniform(0.0, 3.0))

    def building(self, segment: StreetSegment, side: int, u0: float, width: float, front: float, style: StreetStyle,
                 rng: np.random.Generator) -> None:
        """One to three street-aligned blocks of different height and setback, maybe a shop floor, an upper tier,
        a gable roof or rooftop plant; plaster, brick and concrete facades get a window grid."""
        if width < 5.0:
            return
        depth, height = float(rng.uniform(*style.depth_m)), float(rng.uniform(*style.height_m))
        setback = float(rng.uniform(*style.setback_m))
        facade = Material(rng.choice(style.facades))
        palette = FACADE_COLORS[facade]
        color = jitter_color(rng, palette[int(rng.integers(len(palette)))])
        n_parts = int(rng.integers(2, 4)) if rng.random() < style.stepped else 1
        edges = np.concatenate([[0.0], np.sort(rng.uniform(0.25, 0.75, size=n_parts - 1)) * width, [width]]) + u0
        obj = self.builder.new_object()
        shop = rng.random() < style.glass_ground_floor
        floor_m = float(rng.uniform(3.0, 3.6))
        z_first = None
        for a, b in itertools.pairwise(edges):
            h = height if z_first is None else max(3.0, height * float(rng.uniform(0.6, 1.4)))
            l0 = front + setback + (float(rng.uniform(0.0, 2.5)) if z_first is not None else 0.0)
            samples = self.rect_samples(segment, side, a, b, l0, l0 + depth)
            if not self.footprint_ok(samples, min_clear=segment.sidewalk_m + 0.3):
                continue
            self.claim(samples)
            z0 = float(self.ground_z(samples).min()) + CURB_HEIGHT_M - 0.5  # sunk into the slope
            z_body = z0
            if shop:
                glass = jitter_color(rng, FACADE_COLORS[Material.GLASS][0])
                shop_floor = self.box_at(segment, side, a, b, l0 + 0.4, l0 + depth, z0, SHOP_FLOOR_M)
                self.builder.add(shop_floor, Material.GLASS, glass, obj)
                z_body = z0 + SHOP_FLOOR_M
            top = z0 + 0.5 + h
            self.builder.add(self.box_at(segment, side, a, b, l0, l0 + depth, z_body, top - z_body), facade, color, obj)
            self.roof(segment, side, a, b, l0, depth, top, h, facade, color, style, obj, rng)
            if z_first is None:
                z_first = z_body + (0.0 if shop else 0.8)
        if z_first is not None and facade in WINDOWED:
            self.windows[obj] = (float(rng.uniform(2.2, 3.6)), floor_m, z_first)

    def roof(self, segment: StreetSegment, side: int, a: float, b: float, l0: float, depth: float, top: float, h: float,
             facade: Material, color: np.ndarray, style: StreetStyle, obj: int, rng: np.random.Generator) -> None:
        if h > 10.0 and rng.random() < style.upper_tier:
            inset = float(rng.uniform(2.0, 4.0))
            tier = self.box_at(segment, side, a + 1.0, b - 1.0, l0 + inset, l0 + depth, top, float(rng.uniform(3.0, 10.0)))
            self.builder.add(tier, facade, color * 0.93, obj)
        elif h < 12.0 and rng.random() < style.gable:
            centre, yaw = self.local(segment, side, 0.5 * (a + b), l0 + depth / 2)
            roof = meshes.gable_roof(centre[0, 0], centre[0, 1], top, b - a + 0.6, depth + 0.6, float(rng.uniform(1.5, 3.5)),
                                     float(yaw[0]))
            self.builder.add(roof, Material.ROOF, jitter_color(rng, ROOF_COLORS[int(rng.integers(len(ROOF_COLORS)))]), obj)
        elif rng.random() < 0.3:
            plant = self.box_at(segment, side, a + 2.0, a + 5.0, l0 + 4.0, l0 + 7.0, top, 2.0)
            self.builder.add(plant, Material.METAL, (130, 130, 130), obj)

    def lot_front(self, segment: StreetSegment, side: int, u0: float, u1: float, lateral: float, kind: str,
                  rng: np.random.Generator) -> None:
        """A garden wall, a metal fence or a hedge along the back of the sidewalk, with a 3 m gate gap."""
        gate = float(rng.uniform(u0, max(u0, u1 - 3.0)))
        for a, b in ((u0 + 0.5, gate), (gate + 3.0, u1 - 0.5)):
            if b - a < 1.0:
                continue
            samples = self.rect_samples(segment, side, a, b, lateral - 0.2, lateral + 0.2)
            if not self.footprint_ok(samples, min_clear=segment.sidewalk_m + 0.05, max_occupied=0.0):
                continue
            self.claim(samples)
            z0 = float(self.ground_z(samples).min()) + CURB_HEIGHT_M - 0.2
            h = float(rng.uniform(0.8, 2.2) if kind == "wall" else rng.uniform(1.0, 1.8))
            if kind == "wall":
                stone = jitter_color(rng, FACADE_COLORS[Material.STONE][int(rng.integers(2))])
                wall = self.box_at(segment, side, a, b, lateral - 0.15, lateral + 0.15, z0, h + 0.2)
                self.builder.add(wall, Material.STONE, stone, self.builder.new_object())
            elif kind == "fence":
                posts, _ = self.local(segment, side, np.arange(a, b + 1e-6, 2.4), lateral)
                rails = [self.box_at(segment, side, a, b, lateral - 0.02, lateral + 0.02, z, 0.06)
                         for z in (z0 + 0.45, z0 + h + 0.1)]
                objects.fence(self.builder, posts, rails, z0, h + 0.2)
            else:
                starts = np.arange(a, b, 4.0)
                ends = np.minimum(starts + 4.0, b)
                centres, yaws = self.local(segment, side, 0.5 * (starts + ends), lateral)
                objects.hedge(self.builder, centres, yaws, ends - starts, z0 + 0.2, h, rng)

    # --- vegetation and street furniture -----------------------------------------------------------------------
    def street_trees(self, segment: StreetSegment, side: int, style: StreetStyle, rng: np.random.Generator) -> None:
        if style.tree_spacing_m is None or rng.random() < 0.3:
            return
        lateral = segment.half_width_m + min(1.2, segment.sidewalk_m / 2)
        u = float(rng.uniform(2.0, 8.0)) + segment.clear_ends_m
        while u < segment.length - segment.clear_ends_m:
            self.tree_at(segment, side, u + rng.uniform(-1.0, 1.0), lateral, rng, min_clear=0.5)
            u += float(rng.uniform(*style.tree_spacing_m))

    def tree_at(self, segment: StreetSegment, side: int, u: float, lateral: float, rng: np.random.Generator,
                min_clear: float) -> None:
        xy, _ = self.local(segment, side, u, lateral)
        trunk_r = float(rng.uniform(0.12, 0.3))
        ring = xy + trunk_r * np.column_stack([np.cos(np.arange(6)), np.sin(np.arange(6))])
        if not self.footprint_ok(np.vstack([xy, ring]), min_clear=min_clear, max_occupied=0.0):
            return
        self.claim(xy)
        z0 = float(self.ground_z(xy)[0]) + CURB_HEIGHT_M - 0.1
        objects.tree(self.builder, float(xy[0, 0]), float(xy[0, 1]), z0, trunk_r, rng)

    def lamps(self, segment: StreetSegment, side: int, style: StreetStyle, rng: np.random.Generator) -> None:
        if rng.random() < 0.25:
            return
        u = float(rng.uniform(3.0, 15.0)) + segment.clear_ends_m
        while u < segment.length - segment.clear_ends_m:
            xy, yaw = self.local(segment, side, u, segment.half_width_m + 0.45)
            if self.footprint_ok(xy, min_clear=0.2, max_occupied=0.0):
                self.claim(xy)
                towards_road = -side * np.array([-np.sin(yaw[0]), np.cos(yaw[0])])
                z0 = float(self.ground_z(xy)[0]) + CURB_HEIGHT_M - 0.1
                objects.lamp_post(self.builder, float(xy[0, 0]), float(xy[0, 1]), z0, towards_road, float(yaw[0]), rng)
            u += float(rng.uniform(*style.lamp_spacing_m))

    def sign(self, segment: StreetSegment, side: int, rng: np.random.Generator) -> None:
        """A sign near the junction ahead of the traffic on this side (right-hand traffic)."""
        if rng.random() < 0.4 or segment.length < 2 * segment.clear_ends_m + 6.0:
            return
        u = segment.clear_ends_m + 1.5 if side > 0 else segment.length - segment.clear_ends_m - 1.5
        xy, yaw = self.local(segment, side, u, segment.half_width_m + 0.4)
        if self.footprint_ok(xy, min_clear=0.1, max_occupied=0.0):
            self.claim(xy)
            z0 = float(self.ground_z(xy)[0]) + CURB_HEIGHT_M - 0.1
            objects.sign_post(self.builder, float(xy[0, 0]), float(xy[0, 1]), z0, float(yaw[0]), rng)

    def parked_cars(self, segment: StreetSegment, side: int, style: StreetStyle, rng: np.random.Generator) -> None:
        """Cars (one in seven a van) along the curb, with traffic, at varied gaps; not in junctions."""
        if rng.random() < 0.2:
            return
        u = segment.clear_ends_m + 5.0 + float(rng.uniform(0.0, 3.0))
        while u < segment.length - segment.clear_ends_m - 5.0:
            van = rng.random() < 0.15
            length = float(rng.uniform(4.8, 5.6) if van else rng.uniform(3.7, 4.9))
            width = float(rng.uniform(1.85, 2.0) if van else rng.uniform(1.65, 1.9))
            if rng.random() < style.parking:
                lateral = segment.half_width_m - 0.25 - width / 2 - float(rng.uniform(0.0, 0.25))
                samples = self.rect_samples(segment, side, u, u + length, lateral - width / 2, lateral + width / 2)
                if self.footprint_ok(samples, min_clear=-2.6, max_clear=-0.1, max_occupied=0.0):
                    self.claim(samples)
                    centre, yaw = self.local(segment, side, u + length / 2, lateral)
                    heading = float(yaw[0]) + (0.0 if side < 0 else np.pi) + float(rng.normal(0.0, 0.03))
                    z0 = float(self.ground_z(centre)[0])
                    objects.car(self.builder, centre[0], z0, heading, length, width, van, rng)
            u += length + float(rng.uniform(0.7, 3.5))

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
        self.builder.add(meshes.quads(corners), Material.LANE_PAINT, (225, 225, 215), object_id=0)
