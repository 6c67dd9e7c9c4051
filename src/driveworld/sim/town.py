"""The procedural town: a road graph on a jittered grid, turned into a lane graph.

Nodes sit on an ``nx x ny`` grid with random spacing; edges join grid neighbours, and a random subset is
removed (keeping every node at degree >= 2 and the graph connected), which leaves 4-way junctions, T junctions
and corners. Each road has 1-3 lanes per direction and may be curved (a sinusoidal bulge). Traffic drives on
the right. Junctions hold connector lanes (cubic Beziers) for the allowed left / straight / right manoeuvres.
All coordinates are global metres; the town starts at a positive offset so that nuScenes-style map rasters,
whose origin is (0, 0), cover it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

ORIGIN_OFFSET = 120.0  # global (x, y) of the first grid node; leaves room for the map raster's margin


@dataclass
class Lane:
    """A directed lane centreline. points: (K, 2); s: (K,) cumulative arc length; heading: (K,) rad."""

    id: int
    points: np.ndarray
    width: float
    edge: int  # road edge id, or -1 for a junction connector
    node: int  # junction node of a connector (-1 for road lanes)
    end_node: int  # node the lane drives towards
    index: int  # 0 = innermost lane (next to the centre divider) for road lanes
    turn: str = "straight"  # for connectors: "left" | "straight" | "right"
    succ: list[int] = field(default_factory=list)
    s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    heading: np.ndarray = field(default_factory=lambda: np.zeros(0))
    curvature: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        d = np.diff(self.points, axis=0)
        seg = np.linalg.norm(d, axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        head = np.arctan2(d[:, 1], d[:, 0])
        self.heading = np.concatenate([head, head[-1:]])
        dh = np.diff(np.unwrap(self.heading))
        kappa = np.concatenate([dh / np.maximum(seg, 1e-6), [0.0]])
        # A 3-tap box filter: polyline curvature is piecewise constant and noisy at the vertices.
        self.curvature = np.convolve(np.pad(kappa, 1, mode="edge"), np.ones(3) / 3, mode="valid")

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def pose_at(self, s: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position (..., 2), heading (...) and curvature (...) at arc length s (clipped to the lane)."""
        s = np.clip(s, 0.0, self.length)
        x = np.interp(s, self.s, self.points[:, 0])
        y = np.interp(s, self.s, self.points[:, 1])
        head = np.interp(s, self.s, np.unwrap(self.heading))
        kappa = np.interp(s, self.s, self.curvature)
        return np.stack([x, y], axis=-1), head, kappa


@dataclass
class Edge:
    """A two-way road between nodes a and b. centerline: (K, 2) from a to b, trimmed to the junctions."""

    id: int
    a: int
    b: int
    centerline: np.ndarray
    lanes_per_dir: int
    lane_width: float
    axis: int  # 0 = runs along x (east-west), 1 = along y; traffic-light phases are per axis
    forward: list[int] = field(default_factory=list)  # lane ids a -> b, innermost first
    backward: list[int] = field(default_factory=list)  # lane ids b -> a, innermost first

    @property
    def half_width(self) -> float:
        return self.lanes_per_dir * self.lane_width


@dataclass
class Town:
    name: str
    nodes: np.ndarray  # (N, 2)
    node_radius: np.ndarray  # (N,) junction radius
    edges: list[Edge]
    lanes: list[Lane]
    speed_limit: float

    def node_edges(self, n: int) -> list[Edge]:
        return [e for e in self.edges if n in (e.a, e.b)]

    def bounds(self, margin: float) -> tuple[float, float, float, float]:
        lo = self.nodes.min(0) - margin
        hi = self.nodes.max(0) + margin
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def offset_polyline(points: np.ndarray, offset: float) -> np.ndarray:
    """Shift a polyline (K, 2) by ``offset`` metres to its left (negative: right), using vertex normals."""
    d = np.gradient(points, axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    normal = np.stack([-d[:, 1], d[:, 0]], axis=1)
    return points + offset * normal


def _bezier(p0: np.ndarray, d0: np.ndarray, p3: np.ndarray, d3: np.ndarray, step: float = 1.0) -> np.ndarray:
    """Cubic Bezier from p0 (tangent d0) to p3 (tangent d3), sampled about every ``step`` metres."""
    k = 0.45 * np.linalg.norm(p3 - p0)
    p1, p2 = p0 + k * d0, p3 - k * d3
    n = max(int(np.ceil(1.6 * np.linalg.norm(p3 - p0) / step)), 4)
    u = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - u) ** 3 * p0 + 3 * (1 - u) ** 2 * u * p1 + 3 * (1 - u) * u**2 * p2 + u**3 * p3


def _connected(n_nodes: int, pairs: list[tuple[int, int]]) -> bool:
    adj: dict[int, set[int]] = {i: set() for i in range(n_nodes)}
    for a, b in pairs:
        adj[a].add(b)
        adj[b].add(a)
    seen, stack = {0}, [0]
    while stack:
        for m in adj[stack.pop()] - seen:
            seen.add(m)
            stack.append(m)
    return len(seen) == n_nodes


def _road_graph(rng: np.random.Generator, nx: int, ny: int, drop: float) -> tuple[np.ndarray, list]:
    xs = ORIGIN_OFFSET + np.concatenate([[0.0], np.cumsum(rng.uniform(60.0, 90.0, nx - 1))])
    ys = ORIGIN_OFFSET + np.concatenate([[0.0], np.cumsum(rng.uniform(60.0, 90.0, ny - 1))])
    nodes = np.array([[x, y] for y in ys for x in xs]) + rng.uniform(-4.0, 4.0, (nx * ny, 2))
    pairs = [(j * nx + i, j * nx + i + 1) for j in range(ny) for i in range(nx - 1)]
    pairs += [(j * nx + i, (j + 1) * nx + i) for j in range(ny - 1) for i in range(nx)]
    pairs_all = list(pairs)
    for idx in rng.permutation(len(pairs)):
        candidate = pairs_all[idx]
        if rng.random() > drop:
            continue
        trial = [p for p in pairs if p != candidate]
        degree = np.bincount(np.array(trial).ravel(), minlength=nx * ny)
        if degree.min() >= 2 and _connected(nx * ny, trial):
            pairs = trial
    return nodes, pairs


def generate_town(rng: np.random.Generator, name: str, nx: int = 3, ny: int = 3, drop: float = 0.25) -> Town:
    """Build a town: road graph, per-road lane counts and curvature, lanes and junction connectors."""
    nodes, pairs = _road_graph(rng, nx, ny, drop)
    lanes_per_dir = {p: int(rng.choice([1, 2, 3], p=[0.35, 0.45, 0.2])) for p in pairs}
    lane_width = {p: float(rng.uniform(3.2, 3.7)) for p in pairs}
    radius = np.zeros(len(nodes))
    for (a, b), n in lanes_per_dir.items():
        hw = n * lane_width[(a, b)]
        radius[a] = max(radius[a], hw + 6.0)
        radius[b] = max(radius[b], hw + 6.0)

    edges: list[Edge] = []
    lanes: list[Lane] = []
    for eid, (a, b) in enumerate(pairs):
        pa, pb = nodes[a], nodes[b]
        length = float(np.linalg.norm(pb - pa))
        u = np.linspace(0.0, 1.0, max(int(length / 2.0), 8))[:, None]
        direction = (pb - pa) / length
        normal = np.array([-direction[1], direction[0]])
        bulge = rng.choice([-1.0, 1.0]) * rng.uniform(5.0, 12.0) if rng.random() < 0.35 else 0.0
        line = pa + u * (pb - pa) + bulge * np.sin(np.pi * u) ** 2 * normal
        keep = (np.linalg.norm(line - pa, axis=1) > radius[a]) & (np.linalg.norm(line - pb, axis=1) > radius[b])
        line = line[keep]
        axis = int(abs(direction[1]) > abs(direction[0]))
        edge = Edge(eid, a, b, line, lanes_per_dir[(a, b)], lane_width[(a, b)], axis)
        for i in range(edge.lanes_per_dir):
            off = -(i + 0.5) * edge.lane_width  # right-hand traffic: lanes to the right of the centreline
            fwd = Lane(len(lanes), offset_polyline(line, off), edge.lane_width, eid, -1, b, i)
            lanes.append(fwd)
            edge.forward.append(fwd.id)
            bwd = Lane(len(lanes), offset_polyline(line[::-1], off), edge.lane_width, eid, -1, a, i)
            lanes.append(bwd)
            edge.backward.append(bwd.id)
        edges.append(edge)

    town = Town(name, nodes, radius, edges, lanes, speed_limit=float(rng.uniform(9.0, 13.0)))
    _add_connectors(town)
    return town


def _angle(h_in: float, h_out: float) -> float:
    return float((h_out - h_in + np.pi) % (2 * np.pi) - np.pi)


def _classify_turns(angles: list[float]) -> list[str]:
    """Name the manoeuvres at a junction by their relative angles (jittered grids are not square)."""
    order = np.argsort(angles)
    names = [""] * len(angles)
    if len(angles) == 1:
        a = angles[0]
        names[0] = "straight" if abs(a) < np.radians(35) else ("left" if a > 0 else "right")
    elif len(angles) == 2:
        near = int(np.argmin(np.abs(angles)))
        if abs(angles[near]) < np.radians(50):
            names[near] = "straight"
            names[1 - near] = "left" if angles[1 - near] > angles[near] else "right"
        else:
            names[order[0]], names[order[1]] = "right", "left"
    else:
        names[order[0]], names[order[-1]] = "right", "left"
        for k in order[1:-1]:
            names[k] = "straight"
    return names


def _lane_pairs(turn: str, n_in: int, n_out: int, has_straight: bool, n_options: int) -> list[tuple[int, int]]:
    """Which incoming lane feeds which outgoing lane for one manoeuvre (lane 0 = innermost)."""
    if n_options == 1 or turn == "straight":  # a bend, or straight on: every lane continues
        return [(i, min(i, n_out - 1)) for i in range(n_in)]
    if has_straight:  # turns only from the inner (left) / outer (right) lane
        return [(0, 0)] if turn == "left" else [(n_in - 1, n_out - 1)]
    # The stem of a T: the inner half of the lanes turns left, the outer half right.
    half = (n_in + 1) // 2
    lanes = range(half) if turn == "left" else range(half, n_in) if n_in > 1 else range(n_in)
    return [(i, min(i, n_out - 1)) if turn == "left" else (i, n_out - 1 - (n_in - 1 - i)) for i in lanes]


def _add_connectors(town: Town) -> None:
    """Connector lanes through each junction, as cubic Beziers tangent to the lanes they join."""
    for n in range(len(town.nodes)):
        incident = town.node_edges(n)
        for e_in in incident:
            incoming = e_in.forward if e_in.b == n else e_in.backward
            outs = [e.forward if e.a == n else e.backward for e in incident if e is not e_in]
            h_in = town.lanes[incoming[0]].heading[-1]
            turns = _classify_turns([_angle(h_in, town.lanes[o[0]].heading[0]) for o in outs])
            options = list(zip(turns, outs, strict=True))
            has_straight = any(t == "straight" for t, _ in options)
            for turn, outgoing in options:
                for i, o in _lane_pairs(turn, len(incoming), len(outgoing), has_straight, len(options)):
                    li, lo = town.lanes[incoming[i]], town.lanes[outgoing[max(o, 0)]]
                    d0 = np.array([np.cos(li.heading[-1]), np.sin(li.heading[-1])])
                    d3 = np.array([np.cos(lo.heading[0]), np.sin(lo.heading[0])])
                    pts = _bezier(li.points[-1], d0, lo.points[0], d3)
                    conn = Lane(len(town.lanes), pts, li.width, -1, n, n, i, turn=turn, succ=[lo.id])
                    town.lanes.append(conn)
                    li.succ.append(conn.id)
