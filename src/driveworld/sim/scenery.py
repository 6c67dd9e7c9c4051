"""Static scenery of a town: the painted ground raster, the vector map, and fixed objects.

The ground raster carries Occ3D ground classes (driveable_surface, sidewalk, terrain, other_flat) and an albedo
with lane paint, stop lines and zebra crossings. Objects are buildings (manmade), trees (vegetation), street
lights and traffic-light poles (manmade, thinner than a voxel: they test that thin structures survive
voxelisation), benches and bins (others). Barriers, cones, parked cars and parked construction vehicles are
*annotated* objects and are returned as static actors for the traffic module.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw
from shapely.geometry import MultiPoint

from driveworld.classes import OCC
from driveworld.sim.geometry import TEX_NOISE, TEX_PLAIN, TEX_WINDOWS, Boxes, Ellipsoids, GroundMap
from driveworld.sim.record import MapLayers
from driveworld.sim.town import Town, offset_polyline

SIDEWALK_WIDTH = 3.0


@dataclass
class StaticActor:
    """An annotated object that never moves. size: (length, width, height)."""

    category: str
    center: np.ndarray  # (3,)
    size: np.ndarray  # (3,) l, w, h
    yaw: float
    color: np.ndarray


@dataclass
class Palette:
    """Per-scene appearance so that images are not trivially separable across scenes."""

    asphalt: np.ndarray
    sidewalk: np.ndarray
    grass: np.ndarray
    flat: np.ndarray
    building: list[np.ndarray]
    foliage: np.ndarray

    @staticmethod
    def sample(rng: np.random.Generator) -> Palette:
        def jitter(base: tuple[float, float, float], amount: float) -> np.ndarray:
            return np.clip(np.array(base) * rng.uniform(1 - amount, 1 + amount) + rng.normal(0, 0.02, 3), 0, 1)

        return Palette(
            asphalt=jitter((0.27, 0.27, 0.29), 0.25),
            sidewalk=jitter((0.62, 0.6, 0.56), 0.15),
            grass=jitter((0.3, 0.48, 0.22), 0.25),
            flat=jitter((0.45, 0.43, 0.4), 0.2),
            building=[jitter(c, 0.2) for c in ((0.7, 0.62, 0.52), (0.55, 0.57, 0.62), (0.75, 0.72, 0.68),
                                               (0.5, 0.35, 0.3), (0.85, 0.83, 0.78))],
            foliage=jitter((0.18, 0.38, 0.15), 0.25),
        )


def _disk(center: np.ndarray, radius: float, n: int = 32) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return center + radius * np.stack([np.cos(a), np.sin(a)], axis=1)


def _band(line: np.ndarray, left: float, right: float) -> np.ndarray:
    """Polygon between two offsets of a polyline (left > right)."""
    return np.concatenate([offset_polyline(line, left), offset_polyline(line, right)[::-1]])


def _dashes(line: np.ndarray, dash: float, gap: float) -> list[np.ndarray]:
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    out = []
    for start in np.arange(0.0, s[-1] - dash, dash + gap):
        ss = np.linspace(start, start + dash, 4)
        out.append(np.stack([np.interp(ss, s, line[:, 0]), np.interp(ss, s, line[:, 1])], axis=1))
    return out


def junction_polygon(town: Town, n: int) -> np.ndarray:
    """Convex hull of the junction disk and the corners of every road end meeting at node n.

    Roads are trimmed at the junction radius along their centreline, so their outer corners lie outside the
    disk; the hull closes those gaps and contains every connector lane.
    """
    pts = [_disk(town.nodes[n], town.node_radius[n])]
    for e in town.node_edges(n):
        end = e.centerline[:2] if e.a == n else e.centerline[::-1][:2]
        pts.append(np.stack([offset_polyline(end, e.half_width)[0], offset_polyline(end, -e.half_width)[0]]))
    hull = MultiPoint(np.concatenate(pts).tolist()).convex_hull
    return np.asarray(hull.exterior.coords)[:-1]


def build_map_layers(town: Town) -> MapLayers:
    """The town's vector map (global frame), the embedded world's counterpart of nuScenes' map expansion."""
    drivable = [_band(e.centerline, e.half_width, -e.half_width) for e in town.edges]
    drivable += [junction_polygon(town, n) for n in range(len(town.nodes))]
    lanes = [{"centerline": ln.points, "polygon": _band(ln.points, ln.width / 2, -ln.width / 2),
              "width": ln.width, "connector": ln.edge < 0} for ln in town.lanes]
    dividers, crossings, sidewalks = [], [], []
    for e in town.edges:
        dividers.append({"line": e.centerline, "type": "road_divider", "dashed": False})
        for k in range(1, e.lanes_per_dir):
            for side in (1, -1):
                line = offset_polyline(e.centerline, side * k * e.lane_width)
                dividers.append({"line": line, "type": "lane_divider", "dashed": True})
        sidewalks.append(_band(e.centerline, e.half_width + SIDEWALK_WIDTH, e.half_width))
        sidewalks.append(_band(e.centerline, -e.half_width, -e.half_width - SIDEWALK_WIDTH))
        for end in (e.centerline[:5], e.centerline[::-1][:5]):
            crossings.append(_crossing_polygon(end, e.half_width))
    return MapLayers(drivable, lanes, dividers, crossings, sidewalks)


def _crossing_polygon(end: np.ndarray, half_width: float, depth: float = 3.0) -> np.ndarray:
    """A zebra crossing across a road, starting 0.5 m from the road's trimmed end (end[0] is at the junction)."""
    d = (end[-1] - end[0]) / np.linalg.norm(end[-1] - end[0])
    n = np.array([-d[1], d[0]])
    a, b = end[0] + 0.5 * d, end[0] + (0.5 + depth) * d
    return np.array([a + half_width * n, b + half_width * n, b - half_width * n, a - half_width * n])


class _Canvas:
    """PIL drawing in global metres onto the class and albedo rasters."""

    def __init__(self, bounds: tuple[float, float, float, float], res: float) -> None:
        self.x0, self.y0, x1, y1 = bounds
        self.res = res
        self.w, self.h = int(np.ceil((x1 - self.x0) / res)), int(np.ceil((y1 - self.y0) / res))
        self.cls = Image.new("L", (self.w, self.h), OCC["terrain"])
        self.paint = Image.new("RGB", (self.w, self.h), (0, 0, 0))
        self.paint_mask = Image.new("L", (self.w, self.h), 0)
        self.dc, self.dp, self.dm = (ImageDraw.Draw(im) for im in (self.cls, self.paint, self.paint_mask))

    def px(self, pts: np.ndarray) -> list[tuple[float, float]]:
        return [((x - self.x0) / self.res, (y - self.y0) / self.res) for x, y in pts]

    def fill(self, poly: np.ndarray, cls: int) -> None:
        self.dc.polygon(self.px(poly), fill=cls)

    def line(self, pts: np.ndarray, width_m: float, rgb: tuple[int, int, int]) -> None:
        width = max(int(round(width_m / self.res)), 1)
        self.dp.line(self.px(pts), fill=rgb, width=width)
        self.dm.line(self.px(pts), fill=255, width=width)

    def poly_paint(self, poly: np.ndarray, rgb: tuple[int, int, int]) -> None:
        self.dp.polygon(self.px(poly), fill=rgb)
        self.dm.polygon(self.px(poly), fill=255)


def paint_ground(town: Town, layers: MapLayers, palette: Palette, rng: np.random.Generator,
                 res: float = 0.1, margin: float = 50.0) -> GroundMap:
    """Rasterise the ground: terrain, car parks (other_flat), sidewalks, roads, then paint."""
    cv = _Canvas(town.bounds(margin), res)
    x0, y0, x1, y1 = town.bounds(margin)
    for _ in range(int((x1 - x0) * (y1 - y0) / 4000)):
        c = rng.uniform([x0, y0], [x1, y1])
        half = rng.uniform([6, 6], [18, 14])
        cv.fill(np.array([c - half, [c[0] + half[0], c[1] - half[1]], c + half, [c[0] - half[0], c[1] + half[1]]]),
                OCC["other_flat"])
    for poly in layers.sidewalks:
        cv.fill(poly, OCC["sidewalk"])
    for n in range(len(town.nodes)):
        hull = junction_polygon(town, n)
        grown = town.nodes[n] + (hull - town.nodes[n]) * (1 + SIDEWALK_WIDTH / town.node_radius[n])
        cv.fill(grown, OCC["sidewalk"])
    for poly in layers.drivable:
        cv.fill(poly, OCC["driveable_surface"])

    white, yellow = (235, 235, 230), (225, 190, 60)
    for e in town.edges:
        for side in (0.15, -0.15):
            cv.line(offset_polyline(e.centerline, side), 0.12, yellow)
        for side in (1, -1):
            cv.line(offset_polyline(e.centerline, side * (e.half_width - 0.25)), 0.15, white)
            for k in range(1, e.lanes_per_dir):
                for dash in _dashes(offset_polyline(e.centerline, side * k * e.lane_width), 3.0, 5.0):
                    cv.line(dash, 0.15, white)
    for cross in layers.crossings:
        a, b, c, d = cross  # a-b along one edge of the road, d-a across it
        across = (a - d) / np.linalg.norm(a - d)
        for t in np.arange(0.3, np.linalg.norm(a - d) - 0.3, 1.0):
            p, q = d + t * across, c + t * across
            cv.poly_paint(np.array([p, q, q + 0.5 * across, p + 0.5 * across]), white)
        away = (b - a) / np.linalg.norm(b - a)  # pointing away from the junction: the stop line sits there
        cv.line(np.array([b + 0.8 * away, c + 0.8 * away]), 0.4, white)

    classes = np.asarray(cv.cls, dtype=np.uint8)
    base = np.zeros((cv.h, cv.w, 3), np.float32)
    for cls, colour in ((OCC["terrain"], palette.grass), (OCC["other_flat"], palette.flat),
                        (OCC["sidewalk"], palette.sidewalk), (OCC["driveable_surface"], palette.asphalt)):
        base[classes == cls] = colour
    base *= _value_noise(rng, cv.h, cv.w)[..., None]
    mask = np.asarray(cv.paint_mask, dtype=bool) & (classes == OCC["driveable_surface"])
    base[mask] = np.asarray(cv.paint, dtype=np.float32)[mask] / 255.0
    albedo = (np.clip(base, 0, 1) * 255).astype(np.uint8)
    return GroundMap(cv.x0, cv.y0, res, classes, albedo)


def _value_noise(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Multi-octave brightness noise in [0.8, 1.2] (asphalt patches, grass texture)."""
    out = np.ones((h, w), np.float32)
    for cell, amp in ((64, 0.1), (16, 0.06), (4, 0.04)):
        small = rng.uniform(-1, 1, (h // cell + 2, w // cell + 2)).astype(np.float32)
        big = np.asarray(Image.fromarray(small).resize((w + cell, h + cell), Image.BILINEAR))
        out += amp * big[:h, :w]
    return out


def place_static(town: Town, ground: GroundMap, palette: Palette,
                 rng: np.random.Generator) -> tuple[Boxes, Ellipsoids, list[StaticActor]]:
    """Place scenery and annotated static objects where the ground raster allows them."""
    boxes: list[tuple] = []  # (center, size lwh, yaw, color, cls, tex)
    ells: list[tuple] = []
    actors: list[StaticActor] = []
    cls_at = _class_lookup(ground)

    x0, y0 = ground.x0, ground.y0
    x1, y1 = x0 + ground.classes.shape[1] * ground.res, y0 + ground.classes.shape[0] * ground.res
    taken: list[tuple[np.ndarray, float]] = []
    for _ in range(int((x1 - x0) * (y1 - y0) / 250)):
        c = rng.uniform([x0 + 10, y0 + 10], [x1 - 10, y1 - 10])
        size = np.array([rng.uniform(8, 24), rng.uniform(8, 20), rng.uniform(5, 28)])
        r = 0.5 * np.hypot(size[0], size[1])
        ring = np.linspace(-r - 2, r + 2, 7)
        probe = c + np.stack(np.meshgrid(ring, ring), -1).reshape(-1, 2)
        if np.isin(cls_at(probe), [OCC["driveable_surface"], OCC["sidewalk"], OCC["other_flat"]]).any():
            continue
        if any(np.linalg.norm(c - tc) < r + tr + 1.0 for tc, tr in taken):
            continue
        taken.append((c, r))
        colour = palette.building[rng.integers(len(palette.building))]
        boxes.append((np.r_[c, size[2] / 2], size, 0.0, colour, OCC["manmade"], TEX_WINDOWS))

    for e in town.edges:
        line = e.centerline
        for side in (1, -1):
            side_line = offset_polyline(line, side * (e.half_width + SIDEWALK_WIDTH - 0.7))
            curb_line = offset_polyline(line, side * (e.half_width + 0.45))
            for p in _every(side_line, rng, 9.0, 16.0):
                if cls_at(p[None])[0] != OCC["sidewalk"]:
                    continue
                trunk_h = rng.uniform(1.8, 3.0)
                boxes.append((np.r_[p, trunk_h / 2], np.array([0.35, 0.35, trunk_h]), rng.uniform(0, np.pi),
                              np.array([0.35, 0.25, 0.15]), OCC["vegetation"], TEX_NOISE))
                rad = rng.uniform(1.3, 2.6)
                ells.append((np.r_[p, trunk_h + rad * 0.8], np.array([rad, rad, rad * 0.85]),
                             palette.foliage * rng.uniform(0.8, 1.2), OCC["vegetation"]))
            for p in _every(curb_line, rng, 25.0, 40.0):
                if cls_at(p[None])[0] == OCC["sidewalk"]:
                    boxes.append((np.r_[p, 3.5], np.array([0.2, 0.2, 7.0]), 0.0, np.array([0.4, 0.4, 0.42]),
                                  OCC["manmade"], TEX_PLAIN))
            for p in _every(offset_polyline(line, side * (e.half_width + 1.8)), rng, 30.0, 60.0):
                if cls_at(p[None])[0] == OCC["sidewalk"]:
                    yaw = float(np.arctan2(*(line[-1] - line[0])[::-1]))
                    boxes.append((np.r_[p, 0.4], np.array([1.6, 0.5, 0.8]), yaw, np.array([0.45, 0.3, 0.2]),
                                  OCC["others"], TEX_NOISE))
        # Every town has at least one construction zone (barriers, cones, a construction vehicle).
        if rng.random() < 0.35 or e.id == 0:
            actors += _construction_zone(e, rng, side=int(rng.choice([1, -1])))
    for n in range(len(town.nodes)):
        if len(town.node_edges(n)) < 3:
            continue
        for a in np.linspace(0, 2 * np.pi, 4, endpoint=False) + np.pi / 4:
            p = town.nodes[n] + (town.node_radius[n] + 1.0) * np.array([np.cos(a), np.sin(a)])
            boxes.append((np.r_[p, 2.5], np.array([0.25, 0.25, 5.0]), 0.0, np.array([0.2, 0.2, 0.2]),
                          OCC["manmade"], TEX_PLAIN))
    actors += _car_parks(ground, rng, cls_at)

    def pack_boxes(items: list[tuple]) -> Boxes:
        if not items:
            return Boxes.empty()
        c, s, y, col, cls, tex = zip(*items, strict=True)
        return Boxes(np.array(c), np.array(s), np.array(y, float), np.array(col), np.array(cls, np.int64),
                     -np.ones(len(items), np.int64), np.array(tex, np.int64))

    ell = Ellipsoids.empty() if not ells else Ellipsoids(
        *(np.array(v) for v in zip(*[e[:3] for e in ells], strict=True)),
        np.array([e[3] for e in ells], np.int64), -np.ones(len(ells), np.int64))
    return pack_boxes(boxes), ell, actors


def _class_lookup(ground: GroundMap):
    def lookup(pts: np.ndarray) -> np.ndarray:
        row, col = ground.lookup(pts[:, 0], pts[:, 1])
        return ground.classes[row, col]

    return lookup


def _every(line: np.ndarray, rng: np.random.Generator, lo: float, hi: float) -> list[np.ndarray]:
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    out, pos = [], rng.uniform(2.0, lo)
    while pos < s[-1] - 2.0:
        out.append(np.array([np.interp(pos, s, line[:, 0]), np.interp(pos, s, line[:, 1])]))
        pos += rng.uniform(lo, hi)
    return out


def _construction_zone(edge, rng: np.random.Generator, side: int) -> list[StaticActor]:
    """Barriers and cones along the curb inside the road, plus a parked construction vehicle behind them."""
    line = edge.centerline
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] < 30:
        return []
    start = rng.uniform(5.0, s[-1] - 25.0)
    out = []
    for k, pos in enumerate(np.arange(start, start + 20.0, 2.2)):
        p = np.array([np.interp(pos, s, line[:, 0]), np.interp(pos, s, line[:, 1])])
        i = min(np.searchsorted(s, pos), len(line) - 1)
        d = line[min(i + 1, len(line) - 1)] - line[max(i - 1, 0)]
        yaw = float(np.arctan2(d[1], d[0]))
        normal = np.array([-np.sin(yaw), np.cos(yaw)]) * side
        if k % 2 == 0:
            c = p + normal * (edge.half_width - 0.35)
            out.append(StaticActor("movable_object.barrier", np.r_[c, 0.5], np.array([2.0, 0.5, 1.0]), yaw,
                                   np.array([0.9, 0.5, 0.1])))
        else:
            c = p + normal * (edge.half_width - 0.3)
            out.append(StaticActor("movable_object.trafficcone", np.r_[c, 0.35], np.array([0.4, 0.4, 0.7]), yaw,
                                   np.array([1.0, 0.35, 0.05])))
    p = np.array([np.interp(start + 10, s, line[:, 0]), np.interp(start + 10, s, line[:, 1])])
    d = line[-1] - line[0]
    yaw = float(np.arctan2(d[1], d[0]))
    c = p + np.array([-np.sin(yaw), np.cos(yaw)]) * side * (edge.half_width + SIDEWALK_WIDTH + 4.0)
    out.append(StaticActor("vehicle.construction", np.r_[c, 1.6], np.array([6.5, 2.8, 3.2]), yaw,
                           np.array([0.95, 0.75, 0.1])))
    return out


def _car_parks(ground: GroundMap, rng: np.random.Generator, cls_at) -> list[StaticActor]:
    """Parked cars in rows on other_flat patches (car parks)."""
    out: list[StaticActor] = []
    h, w = ground.classes.shape
    for _ in range(int(h * w * ground.res**2 / 900)):
        c = np.array([ground.x0, ground.y0]) + rng.uniform([0, 0], [w * ground.res, h * ground.res])
        footprint = c + np.array([[-2.6, -1.3], [2.6, -1.3], [2.6, 1.3], [-2.6, 1.3], [0, 0]])
        if not (cls_at(footprint) == OCC["other_flat"]).all():
            continue
        if any(np.linalg.norm(a.center[:2] - c) < 6.0 for a in out):
            continue
        size = np.array([rng.uniform(4.2, 4.9), rng.uniform(1.8, 2.0), rng.uniform(1.45, 1.75)])
        out.append(StaticActor("vehicle.car", np.r_[c, size[2] / 2], size, float(rng.choice([0, np.pi / 2])),
                               rng.uniform(0.1, 0.9, 3)))
    return out
