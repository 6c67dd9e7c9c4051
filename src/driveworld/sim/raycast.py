"""Vectorised ray casting against the embedded world's primitives: ground plane, oriented boxes, ellipsoids.

Rays are handled in *packets* of ``PACKET`` consecutive rays. Each packet gets a bounding cone (apex at its
first ray's origin, widened by the spread of its origins) that is tested against every primitive's bounding
sphere, so a ray is intersected only with the few primitives its packet can reach. Packets with similar
candidate counts are then stacked into (G, S, K) tensors (G packets, S rays, K candidates) of bounded size:
memory stays flat and the number of torch calls stays small. Culling is conservative, so results never depend
on the ray order; a spatially coherent order (image tiles, lidar azimuth columns) only makes it faster.

Conventions: a ray only sees surfaces whose entry point lies ahead of it (t > ``T_MIN``); a ray that starts
inside a box or an ellipsoid does not see that primitive. The ground is one-sided (seen from above only).
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import torch

from driveworld.sim.geometry import TEX_NOISE, TEX_VEHICLE, TEX_WINDOWS, Boxes, Ellipsoids, SceneGeometry

PACKET = 256
T_MIN = 1e-4  # metres; keeps a shadow ray from re-hitting the surface it starts on
_BATCH_ELEMS = 1 << 16  # G*S*K per batch: 256 kB float32 temporaries stay in cache (measured best)
_CULL_ELEMS = 1 << 22  # packets x primitives per culling block: 16 MB float32 temporaries
_REJECT = 1e24  # penalty slope: any float32-representable violation >= 1e-15 lands beyond 1e9 m
_SENTINEL_Z = -1e7  # a padding primitive this far below the ground is never within reach of any ray
_MISS_CLS = 255

# Procedural texture parameters (metres / brightness factors).
_FLOOR, _BAY = 3.0, 2.5
_WINDOW_V, _WINDOW_U = (0.9, 2.3), (0.6, 1.9)
_WINDOW_DIM = 0.4
_NOISE_CELL, _NOISE_AMP = 0.5, 0.15
_NOISE_PERIOD = 64  # lattice cells (32 m at 0.5 m cells); a power of two, for wrapping with a bit mask
_GLASS_FROM = 0.65  # glass band: upper 35 % of a vehicle box's height
_GLASS_DIM, _GLASS_TINT = 0.3, np.array([0.04, 0.05, 0.07])


@dataclass
class RayHits:
    """Nearest surface along each of R rays.

    t: (R,) float32 distance along the (unit) ray, inf on a miss; cls: (R,) uint8 Occ3D class, 255 on a miss;
    inst: (R,) int64 instance id, -1 for ground, unannotated scenery or a miss; normal: (R, 3) float32 unit
    surface normal (zero on a miss); albedo: (R, 3) float32 base colour in [0, 1] after texturing.
    """

    t: np.ndarray
    cls: np.ndarray
    inst: np.ndarray
    normal: np.ndarray
    albedo: np.ndarray


# --------------------------------------------------------------------------- packets, culling and batching
def _packets(x: np.ndarray, s: int) -> np.ndarray:
    """(R, ...) -> (P, s, ...), padding with copies of the last row (keeps the last packet's cone tight)."""
    pad = (-len(x)) % s
    if pad:
        x = np.concatenate([x, np.repeat(x[-1:], pad, axis=0)])
    return x.reshape(len(x) // s, s, *x.shape[1:])


@dataclass
class _Cones:
    """Per-packet bounding cones. apex, axis: (P, 3); cos_t, sin_t, rho: (P,); back: (P, S); shared: (P,)."""

    apex: np.ndarray
    axis: np.ndarray
    cos_t: np.ndarray
    sin_t: np.ndarray
    rho: np.ndarray  # every ray runs within rho of a ray from the apex inside the cone
    back: np.ndarray  # how far each ray was moved back along itself; its reach grows by as much
    shared: np.ndarray  # all rays of the packet start at one point (cameras, lidar)


def _packet_cones(o: np.ndarray, d: np.ndarray) -> _Cones:
    """Bounding cones of packets o, d: (P, S, 3) float64."""
    mean = d.sum(1)
    norm = np.linalg.norm(mean, axis=-1)
    axis = mean / np.maximum(norm, 1e-12)[:, None]
    cos_t = np.clip(np.einsum("psk,pk->ps", d, axis).min(1), -1.0, 1.0)
    cos_t[norm < 1e-9] = -1.0  # directions cancel out: the cone is everything
    rho, back = np.zeros(len(o)), np.zeros(o.shape[:2])
    shared = (o == o[:, :1]).all(axis=(1, 2))
    spread = np.flatnonzero(~shared)
    if len(spread):
        # Moving each origin back along its own ray onto the packet's rearmost plane across the axis only
        # lengthens the ray, so culling stays conservative; for near-parallel rays (shadows) it shrinks the
        # origins' spread to their spread across the axis.
        rel = o[spread] - o[spread, :1]
        along = np.einsum("psk,pk->ps", rel, axis[spread])
        back[spread] = along - along.min(1, keepdims=True)
        rel -= back[spread, :, None] * d[spread]
        rel -= rel[:, :1]
        rho[spread] = np.sqrt(np.einsum("psk,psk->ps", rel, rel).max(1))
    apex = o[:, 0] - back[:, 0, None] * d[:, 0]
    return _Cones(apex, axis, cos_t, np.sqrt(1.0 - cos_t**2), rho, back, shared)


def _candidates(cones: _Cones, bound: np.ndarray, centres: np.ndarray,
                radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Primitives each packet can hit: its cone against each primitive's bounding sphere, plus a range test.

    bound: (P, S) farthest distance each ray may still accept; centres: (M, 3), radii: (M,) bounding spheres.
    Returns cand (P, Kmax) int64 indices padded with M (the sentinel) and counts (P,).
    """
    # float32 (P, M) algebra, 3x faster than float64: coordinates are relative to the packets' mean apex, and
    # the expansions' rounding (bounded by err) is taken off squared distances, so nothing reachable is ever
    # dropped.
    ref = cones.apex.mean(0)
    apex, c = (cones.apex - ref).astype(np.float32), (centres - ref).astype(np.float32)
    c2, a2 = (c * c).sum(1), (apex * apex).sum(1)
    a2 -= np.float32(1e-6 * (c2.max() + a2.max()))
    axis = cones.axis.astype(np.float32)
    cos_t, sin_t = cones.cos_t.astype(np.float32), cones.sin_t.astype(np.float32)
    rho = (cones.rho + 1e-3).astype(np.float32)
    reach = (bound + cones.back).max(1).astype(np.float32)
    r = radii.astype(np.float32)
    keep = np.empty((len(bound), len(centres)), bool)
    step = max(1, _CULL_ELEMS // len(centres))  # packets per block: bounded (P, M) temporaries
    for b in range(0, len(bound), step):
        s = slice(b, b + step)
        along = axis[s] @ c.T
        along -= (axis[s] * apex[s]).sum(1, keepdims=True)
        dist2 = apex[s] @ c.T
        dist2 *= -2.0
        dist2 += c2[None]
        dist2 += a2[s, None]
        lhs = dist2 - along * along
        np.sqrt(np.maximum(lhs, 0.0, out=lhs), out=lhs)  # distance of the sphere centre from the cone's axis
        # perp*cos - along*sin is the signed distance from the centre to the cone's boundary ray (a lower
        # bound on the distance to the solid cone, for any half-angle).
        lhs *= cos_t[s, None]
        lhs -= along * sin_t[s, None]
        rr = r[None] + rho[s, None]
        np.less_equal(lhs, rr, out=keep[s])
        rr += reach[s, None]
        keep[s] &= dist2 <= rr * rr
    counts = keep.sum(1)
    rows, cols = np.nonzero(keep)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    cand = np.full((len(bound), max(int(counts.max(initial=0)), 1)), len(centres), np.int64)
    cand[rows, np.arange(len(rows)) - starts[rows]] = cols
    return cand, counts


def _batches(counts: np.ndarray, s: int) -> Iterator[np.ndarray]:
    """Packet indices grouped so that each group's padded G*S*K stays under the element budget."""
    order = np.argsort(counts, kind="stable")
    order = order[counts[order] > 0]  # packets that can reach nothing need no work at all
    start = 0
    for end in range(1, len(order) + 1):
        if end == len(order) or (end + 1 - start) * s * counts[order[end]] > _BATCH_ELEMS:
            yield order[start:end]
            start = end


_Kernel = Callable[[np.ndarray, np.ndarray, torch.Tensor, torch.Tensor], torch.Tensor]


def _nearest_pass(centres: np.ndarray, radii: np.ndarray, kernel: _Kernel, o: np.ndarray, d: torch.Tensor,
                  bound: np.ndarray, cones: _Cones) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit of one primitive kind that is closer than ``bound``.

    o: (P, S, 3) float64 and d: (P, S, 3) float32 packets with their cones; bound: (P, S). Returns t (P, S)
    (inf where nothing nearer) and the primitive index (P, S) int64 (-1 where nothing nearer).
    """
    t_out = np.full(bound.shape, np.inf, np.float32)
    idx_out = np.full(bound.shape, -1, np.int64)
    if not len(centres):
        return t_out, idx_out
    cand, counts = _candidates(cones, bound, centres, radii)
    for pk in _batches(counts, o.shape[1]):
        ci = cand[pk, : counts[pk].max()]
        oc = o[pk, 0]
        # Packet-relative origins keep float32 accurate far from the world origin; a shared origin is zero and
        # broadcasts over the rays, which makes every origin term per candidate rather than per ray.
        if cones.shared[pk].all():
            o_rel = torch.zeros(len(pk), 1, 3)
        else:
            o_rel = torch.from_numpy((o[pk] - oc[:, None]).astype(np.float32))
        t = kernel(ci, oc, o_rel, d[torch.from_numpy(pk)])  # (G, S, K)
        tbest, kbest = t.min(-1)
        ok = tbest.numpy() < bound[pk]
        t_out[pk] = np.where(ok, tbest.numpy(), np.inf)
        idx_out[pk] = np.where(ok, np.take_along_axis(ci, kbest.numpy(), axis=1), -1)
    return t_out, idx_out


def _per_candidate(x: np.ndarray) -> torch.Tensor:
    """A candidate parameter (G, K) -> (G, 1, K) float32, ready to broadcast over a packet's rays."""
    return torch.from_numpy(x.astype(np.float32))[:, None]


# --------------------------------------------------------------------------- intersection kernels
def _reject(t: torch.Tensor, bad: torch.Tensor) -> torch.Tensor:
    """t where bad <= 0, else pushed far beyond any reach. NaN (a ray running exactly in a face plane) misses.

    Arithmetic instead of torch.where: masked selects over random masks are several times slower on CPU.
    """
    return torch.nan_to_num(torch.add(t, torch.relu(bad), alpha=_REJECT), nan=torch.inf)


class _BoxKernel:
    """Slab test in each box's local frame. Parameters carry a sentinel box at index M."""

    def __init__(self, boxes: Boxes) -> None:
        self.center = np.concatenate([boxes.center, [[0.0, 0.0, _SENTINEL_Z]]]).astype(np.float64)
        self.half = np.concatenate([boxes.size, [[1.0, 1.0, 1.0]]]) / 2.0
        yaw = np.concatenate([boxes.yaw, [0.0]])
        self.cos, self.sin = np.cos(yaw), np.sin(yaw)

    def __call__(self, ci: np.ndarray, oc: np.ndarray, o: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        c = self.center[ci] - oc[:, None]  # (G, K, 3)
        cs, sn = _per_candidate(self.cos[ci]), _per_candidate(self.sin[ci])
        hx, hy, hz = (_per_candidate(self.half[ci, i]) for i in range(3))
        ox, oy, oz = (o[..., i : i + 1] - _per_candidate(c[..., i]) for i in range(3))
        dx, dy, dz = d[..., 0:1], d[..., 1:2], d[..., 2:3]
        # Rotate by -yaw into the box frame; z is shared, so its slab needs no rotation.
        near, far = _slab(cs * ox + sn * oy, cs * dx + sn * dy, hx)
        ny, fy = _slab(cs * oy - sn * ox, cs * dy - sn * dx, hy)
        nz, fz = _slab(oz, dz, hz)
        near = torch.maximum(torch.maximum(near, ny), nz)
        far = torch.minimum(torch.minimum(far, fy), fz)
        # A miss (near > far) or a box behind or around the origin (near <= T_MIN) is rejected.
        return _reject(near, torch.maximum(near - far, T_MIN - near))


def _slab(o: torch.Tensor, d: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Entry and exit distances of the slab |x| <= h along one axis (d == 0 gives +-inf, i.e. in or out)."""
    inv = 1.0 / d
    a, b = (-h - o) * inv, (h - o) * inv
    return torch.minimum(a, b), torch.maximum(a, b)


class _EllipsoidKernel:
    """Axis-aligned ellipsoids, scaled to the unit sphere. Parameters carry a sentinel at index M."""

    def __init__(self, ell: Ellipsoids) -> None:
        self.center = np.concatenate([ell.center, [[0.0, 0.0, _SENTINEL_Z]]]).astype(np.float64)
        self.inv_r = 1.0 / np.concatenate([ell.radii, [[1.0, 1.0, 1.0]]])

    def __call__(self, ci: np.ndarray, oc: np.ndarray, o: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        c = self.center[ci] - oc[:, None]
        lo, ld = [], []
        for i in range(3):
            ir = _per_candidate(self.inv_r[ci, i])
            lo.append((o[..., i : i + 1] - _per_candidate(c[..., i])) * ir)
            ld.append(d[..., i : i + 1] * ir)
        a = ld[0] * ld[0] + ld[1] * ld[1] + ld[2] * ld[2]
        b = lo[0] * ld[0] + lo[1] * ld[1] + lo[2] * ld[2]
        cc = lo[0] * lo[0] + lo[1] * lo[1] + lo[2] * lo[2] - 1.0
        # Entry root of a t^2 + 2 b t + cc. The clamp is to a tiny positive value because sqrt(0) is ~30x
        # slower than sqrt(x > 0) on CPU; a negative discriminant (a miss) is rejected anyway.
        disc = b * b - a * cc
        t = (-b - torch.sqrt(disc.clamp_min(1e-30))) / a
        return _reject(t, torch.maximum(-disc, T_MIN - t))


def _box_spheres(boxes: Boxes) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(boxes.center, np.float64), np.linalg.norm(boxes.size, axis=1) / 2.0


def _ellipsoid_spheres(ell: Ellipsoids) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(ell.center, np.float64), np.asarray(ell.radii, np.float64).max(1, initial=0.0)


# --------------------------------------------------------------------------- procedural textures
def _hash01(i: np.ndarray) -> np.ndarray:
    """Deterministic hash of integer lattice points (N, 3) int64 -> (N,) float in [0, 1)."""
    h = (i * np.array([73856093, 19349663, 83492791])).view(np.uint64)
    h = h[:, 0] ^ h[:, 1] ^ h[:, 2]
    # splitmix64 finaliser: neighbouring lattice points get unrelated values.
    h = (h ^ (h >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    h = (h ^ (h >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    h ^= h >> np.uint64(31)
    return (h >> np.uint64(40)).astype(np.float64) / float(1 << 24)


@functools.cache
def _noise_lattice() -> np.ndarray:
    """Hashed lattice values, tabulated once: (N**3,) float32, N = _NOISE_PERIOD, index (ix*N + iy)*N + iz."""
    n = _NOISE_PERIOD
    lattice = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3)
    return _hash01(lattice).astype(np.float32)


def value_noise(p: np.ndarray, cell: float = _NOISE_CELL) -> np.ndarray:
    """Smooth 3-D value noise at points p (N, 3) -> (N,) in [0, 1], trilinear over a lattice of ``cell`` m.

    The lattice repeats every _NOISE_PERIOD cells, far beyond what one surface shows at a glance.
    """
    q = p / cell
    i = np.floor(q).astype(np.int64)
    f = (q - i).astype(np.float32)
    f = f * f * (3.0 - 2.0 * f)  # smoothstep: no visible lattice creases
    n = _NOISE_PERIOD
    # Per axis, the two neighbouring lattice planes as table offsets, (N, 2); then the corners (N, 2, 2, 2).
    ix, iy, iz = (((i[:, a, None] + np.arange(2)) & (n - 1)) * n ** (2 - a) for a in range(3))
    c = _noise_lattice()[ix[:, :, None, None] + iy[:, None, :, None] + iz[:, None, None, :]]
    c = c[:, 0] + f[:, 0, None, None] * (c[:, 1] - c[:, 0])  # along x -> (N, 2, 2)
    c = c[:, 0] + f[:, 1, None] * (c[:, 1] - c[:, 0])  # along y -> (N, 2)
    return c[:, 0] + f[:, 2] * (c[:, 1] - c[:, 0])


def _noise_factor(p: np.ndarray) -> np.ndarray:
    return 1.0 + _NOISE_AMP * (2.0 * value_noise(p) - 1.0)


# --------------------------------------------------------------------------- surfaces at the hits
def _box_surface(boxes: Boxes, k: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normal (N, 3) and textured albedo (N, 3) at hit points p (N, 3) on boxes k (N,)."""
    cs, sn = np.cos(boxes.yaw)[k], np.sin(boxes.yaw)[k]
    rel = p - boxes.center[k]
    local = np.stack([cs * rel[:, 0] + sn * rel[:, 1], cs * rel[:, 1] - sn * rel[:, 0], rel[:, 2]], 1)
    half = boxes.size[k] * 0.5
    face = np.argmax(np.abs(local) / half, axis=1)  # the face the point lies on is the one it is closest to
    sign = np.sign(local[np.arange(len(k)), face])
    on_x, on_y = face == 0, face == 1
    # The local face normal (sign along one axis), rotated back by the box's yaw.
    normal = np.stack([sign * (cs * on_x - sn * on_y), sign * (sn * on_x + cs * on_y), sign * (face == 2)], 1)

    albedo = boxes.color[k].astype(np.float32)
    tex = boxes.tex[k]
    win = np.flatnonzero((tex == TEX_WINDOWS) & (face < 2))
    height = local[win, 2] + half[win, 2]  # above the box's bottom
    across = np.where(on_x[win], local[win, 1] + half[win, 1], local[win, 0] + half[win, 0])  # along the face
    win = win[_in_band(height % _FLOOR, _WINDOW_V) & _in_band(across % _BAY, _WINDOW_U)]
    albedo[win] *= _WINDOW_DIM
    glass = np.flatnonzero((tex == TEX_VEHICLE) & (face < 2))
    glass = glass[local[glass, 2] > (_GLASS_FROM - 0.5) * boxes.size[k[glass], 2]]  # local z: from the centre
    albedo[glass] = albedo[glass] * _GLASS_DIM + _GLASS_TINT
    noisy = np.flatnonzero(tex == TEX_NOISE)
    albedo[noisy] *= _noise_factor(p[noisy])[:, None]
    return normal, albedo


def _in_band(x: np.ndarray, band: tuple[float, float]) -> np.ndarray:
    return (x > band[0]) & (x < band[1])


def _ellipsoid_surface(ell: Ellipsoids, k: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normal and albedo on ellipsoids; crowns and heads always get value noise (foliage / hair variation)."""
    n = (p - ell.center[k]) / ell.radii[k] ** 2  # gradient of the implicit function
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return n, ell.color[k] * _noise_factor(p)[:, None]


# --------------------------------------------------------------------------- public entry points
@contextlib.contextmanager
def _one_torch_thread() -> Iterator[None]:
    """Run torch single-threaded inside, restoring the caller's setting after.

    The kernels' batches are small (_BATCH_ELEMS), so intra-op threads gave no measurable speed-up on 2 cores,
    and under CPU contention (other processes on the cores) their hand-offs made rendering 3-10x slower.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def _first_hits(geom: SceneGeometry, o: np.ndarray, d: np.ndarray, tmax: np.ndarray,
                ground: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest hit per ray. o, d: (R, 3); tmax: (R,). Returns t (R,) float32 (inf on a miss), kind (R,)
    (0 miss, 1 ground, 2 box, 3 ellipsoid) and the primitive index (R,) (-1 for ground / miss)."""
    n = len(o)
    if not n:
        return np.zeros(0, np.float32), np.zeros(0, np.int8), np.zeros(0, np.int64)
    with torch.inference_mode(), _one_torch_thread():
        po, pd = _packets(np.asarray(o, np.float64), PACKET), _packets(np.asarray(d, np.float64), PACKET)
        bound = np.zeros(po.shape[:2])  # padding rays accept nothing
        bound.reshape(-1)[:n] = tmax
        kind = np.zeros(bound.shape, np.int8)
        if ground:
            with np.errstate(divide="ignore", invalid="ignore"):
                tg = np.where((pd[..., 2] < 0) & (po[..., 2] > 0), -po[..., 2] / pd[..., 2], np.inf)
            hit = (tg > T_MIN) & (tg <= bound)
            bound = np.where(hit, tg, bound)
            kind[hit] = 1
        best = np.where(kind > 0, bound, np.inf)
        idx = np.full(bound.shape, -1, np.int64)
        passes = ((_box_spheres(geom.boxes), _BoxKernel(geom.boxes), 2),
                  (_ellipsoid_spheres(geom.ellipsoids), _EllipsoidKernel(geom.ellipsoids), 3))
        cones = _packet_cones(po, pd)
        d32 = torch.from_numpy(pd.astype(np.float32))
        for (centres, radii), kernel, code in passes:
            t, k = _nearest_pass(centres, radii, kernel, po, d32, bound, cones)
            hit = k >= 0
            best[hit], idx[hit], kind[hit], bound[hit] = t[hit], k[hit], code, t[hit]
    return best.reshape(-1)[:n].astype(np.float32), kind.reshape(-1)[:n], idx.reshape(-1)[:n]


def cast_rays(geom: SceneGeometry, origins: np.ndarray, dirs: np.ndarray, max_dist: float) -> RayHits:
    """Nearest surface along each ray, within ``max_dist``.

    origins: (R, 3), dirs: (R, 3) unit, both global. Consecutive rays form culling packets, so a coherent
    order (image tiles, lidar columns) is faster; results do not depend on it.
    """
    origins, dirs = np.asarray(origins, np.float64), np.asarray(dirs, np.float64)
    r = len(origins)
    t, kind, idx = _first_hits(geom, origins, dirs, np.full(r, max_dist), ground=True)
    cls = np.full(r, _MISS_CLS, np.uint8)
    inst = np.full(r, -1, np.int64)
    normal = np.zeros((r, 3), np.float32)
    albedo = np.zeros((r, 3), np.float32)

    g = np.flatnonzero(kind == 1)
    gm = geom.ground
    xy = origins[g, :2] + t[g, None] * dirs[g, :2]
    row, col = gm.lookup(xy[:, 0], xy[:, 1])
    flat = row * gm.classes.shape[1] + col
    cls[g] = gm.classes.reshape(-1)[flat]
    albedo[g] = gm.albedo.reshape(-1, 3)[flat] * np.float32(1.0 / 255.0)
    normal[g, 2] = 1.0
    for code, prims, surface in ((2, geom.boxes, _box_surface), (3, geom.ellipsoids, _ellipsoid_surface)):
        m = np.flatnonzero(kind == code)
        k = idx[m]
        cls[m], inst[m] = prims.cls[k], prims.inst[k]
        normal[m], albedo[m] = surface(prims, k, origins[m] + t[m, None] * dirs[m])
    return RayHits(t, cls, inst, normal, np.clip(albedo, 0.0, 1.0, out=albedo))


def occluded(geom: SceneGeometry, origins: np.ndarray, dirs: np.ndarray, max_dist: np.ndarray) -> np.ndarray:
    """(R,) bool: whether a box or ellipsoid lies along each ray within max_dist (R,) (shadow rays)."""
    _, kind, _ = _first_hits(geom, origins, dirs, max_dist, ground=False)
    return kind > 0
