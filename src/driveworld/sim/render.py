"""The embedded world's sensors: a ray-cast camera renderer (RGB, depth, semantics, instances) and a lidar.

Both sit on :mod:`driveworld.sim.raycast`. Rendering is deterministic: no randomness at render time, and the
same geometry, cameras and lighting give byte-identical images.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass

import numpy as np

from driveworld.classes import OCC
from driveworld.sim.geometry import (
    TEX_NOISE,
    TEX_PLAIN,
    TEX_VEHICLE,
    TEX_WINDOWS,
    Boxes,
    Camera,
    Ellipsoids,
    GroundMap,
    Lighting,
    SceneGeometry,
    rigid,
    rot_z,
)
from driveworld.sim.raycast import RayHits, cast_rays, occluded

__all__ = ["LidarScan", "RayHits", "bench_render", "cast_lidar", "cast_rays", "render_cameras"]

_TILE = 16  # 16 x 16 pixel tiles = one culling packet of 256 rays
_SHADOW_OFFSET = 2e-3  # metres along the normal, so shadow rays leave the surface they start on
_FOG = 0.7  # fraction of the horizon colour mixed in at max_dist (quadratic in distance)


@functools.lru_cache(maxsize=8)
def _camera_rays(width: int, height: int, intrinsic: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Pixel order and unit pixel-centre directions in the camera frame, cached per intrinsics (a rig renders
    many frames with the same ones).

    Returns order (H*W,): raster pixel indices listed tile by tile, so that each culling packet is one tile;
    and d_cam (H*W, 3) in that order. Both read-only.
    """
    v, u = np.divmod(np.arange(height * width), width)
    order = np.argsort((v // _TILE) * -(-width // _TILE) + u // _TILE, kind="stable")
    pix = np.stack([u[order] + 0.5, v[order] + 0.5, np.ones(len(order))], 1)
    d_cam = pix @ np.linalg.inv(np.reshape(intrinsic, (3, 3))).T
    d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
    order.setflags(write=False)
    d_cam.setflags(write=False)
    return order, d_cam


def _sky(light: Lighting, dz: np.ndarray) -> np.ndarray:
    """Sky colour (N, 3) by ray elevation: horizon colour at and below the horizon, zenith colour overhead."""
    w = np.sqrt(np.clip(dz, 0.0, 1.0))[:, None]  # sqrt: the horizon band stays narrow, as in a real sky
    return light.sky_horizon * (1.0 - w) + light.sky_zenith * w


def _spread_bits(v: np.ndarray) -> np.ndarray:
    """Spread the low 20 bits of v (int64) to the even bit positions (for a 2-D Morton code)."""
    v = v & 0xFFFFF
    for shift, mask in ((16, 0x0000FFFF0000FFFF), (8, 0x00FF00FF00FF00FF), (4, 0x0F0F0F0F0F0F0F0F),
                        (2, 0x3333333333333333), (1, 0x5555555555555555)):
        v = (v | (v << shift)) & mask
    return v


def _sun_order(p: np.ndarray, sun: np.ndarray, cell: float = 0.25) -> np.ndarray:
    """Order of shadow-ray origins p (N, 3) that keeps culling packets tight.

    Points on one sun line share one shadow ray, so they are sorted by where that line meets the ground, along
    a Morton curve over ``cell``-metre cells: consecutive rays are then nearly the same line.
    """
    foot = p[:, :2] - p[:, 2:3] / sun[2] * sun[None, :2]
    ij = np.clip(np.floor(foot / cell).astype(np.int64) + (1 << 19), 0, (1 << 20) - 1)
    return np.argsort(_spread_bits(ij[:, 0]) | (_spread_bits(ij[:, 1]) << 1), kind="stable")


def _shade(geom: SceneGeometry, light: Lighting, origins: np.ndarray, dirs: np.ndarray, hits: RayHits,
           max_dist: float) -> np.ndarray:
    """Linear colour (R, 3) float32 in [0, 1]: Lambert + ambient with hard sun shadows, sky, fog, exposure."""
    sun = np.asarray(light.sun_dir, np.float64)
    sun = sun / np.linalg.norm(sun)
    hit = np.isfinite(hits.t)
    t = np.where(hit, hits.t, np.float32(0.0))
    ndl = np.maximum(hits.normal @ sun.astype(np.float32), 0.0)
    lit = np.flatnonzero(ndl > 0)  # misses have a zero normal
    p = origins[lit] + t[lit, None].astype(np.float64) * dirs[lit]
    if sun[2] > 0.05:
        # Nothing lies above the tallest primitive, so a shadow ray can stop once it climbs past it.
        b, e = geom.boxes, geom.ellipsoids
        top = max(0.0, (b.center[:, 2] + b.size[:, 2] / 2).max(initial=0.0),
                  (e.center[:, 2] + e.radii[:, 2]).max(initial=0.0))
        reach = np.clip((top - p[:, 2]) / sun[2], 0.0, max_dist)
    else:
        reach = np.full(len(lit), max_dist)
    start = p + _SHADOW_OFFSET * hits.normal[lit]
    order = _sun_order(start, sun)
    shadowed = occluded(geom, start[order], np.broadcast_to(sun, start.shape), reach[order])
    ndl[lit[order[shadowed]]] = 0.0
    col = hits.albedo * (np.float32(light.ambient) + ndl[:, None] * np.asarray(light.sun_color, np.float32))
    fog = (_FOG / max_dist**2) * t * t  # misses have t = 0 here; their colour is the sky's
    col += (np.asarray(light.sky_horizon, np.float32) - col) * fog[:, None]
    miss = ~hit
    col[miss] = _sky(light, dirs[miss, 2])
    col *= np.float32(light.exposure)
    return np.clip(col, 0.0, 1.0, out=col)


def render_cameras(geom: SceneGeometry, cameras: list[Camera], light: Lighting,
                   max_dist: float = 120.0) -> dict[str, np.ndarray]:
    """Render N same-sized pinhole cameras in one batched cast.

    Returns rgb (N, H, W, 3) uint8; depth (N, H, W) float32 z-depth in the camera frame (0 on sky);
    semantic (N, H, W) uint8 Occ3D class (255 on sky); instance (N, H, W) int64 (-1 for none).
    """
    if not cameras or any((c.height, c.width) != (cameras[0].height, cameras[0].width) for c in cameras):
        raise ValueError("render_cameras needs at least one camera, all of one image size")
    h, w = cameras[0].height, cameras[0].width
    d_cams = [_camera_rays(w, h, tuple(np.asarray(c.intrinsic, np.float64).ravel())) for c in cameras]
    order = d_cams[0][0]  # the tile order depends on the image size only
    z_cam = np.concatenate([d_cam[:, 2] for _, d_cam in d_cams])
    dirs = np.concatenate([d_cam @ np.asarray(c.cam2global)[:3, :3].T
                           for c, (_, d_cam) in zip(cameras, d_cams, strict=True)])
    origins = np.repeat(np.stack([np.asarray(c.cam2global)[:3, 3] for c in cameras]), h * w, axis=0)

    hits = cast_rays(geom, origins, dirs, max_dist)
    rgb = (_shade(geom, light, origins, dirs, hits, max_dist) * 255.0 + 0.5).astype(np.uint8)
    depth = np.where(np.isfinite(hits.t), hits.t * z_cam, 0.0).astype(np.float32)

    def image(x: np.ndarray) -> np.ndarray:
        """Per-ray values (N*H*W, ...) -> (N, H, W, ...): ray i of a camera is raster pixel order[i]."""
        out = np.empty((len(cameras), h * w, *x.shape[1:]), x.dtype)
        out[:, order] = x.reshape(len(cameras), h * w, *x.shape[1:])
        return out.reshape(len(cameras), h, w, *x.shape[1:])

    return {"rgb": image(rgb), "depth": image(depth), "semantic": image(hits.cls), "instance": image(hits.inst)}


@dataclass
class LidarScan:
    """One lidar sweep.

    points: (P, 5) float32 [x, y, z, intensity 0..255, ring] in the lidar frame; cls: (P,) uint8;
    inst: (P,) int64; origins_global, hits_global: (P, 3) float32 ray start and end in the global frame.
    """

    points: np.ndarray
    cls: np.ndarray
    inst: np.ndarray
    origins_global: np.ndarray
    hits_global: np.ndarray


def cast_lidar(geom: SceneGeometry, lidar2global: np.ndarray, n_beams: int = 32, n_azimuth: int = 1084,
               elev_deg: tuple[float, float] = (-30.67, 10.67), max_range: float = 70.0) -> LidarScan:
    """A spinning lidar: n_beams rings evenly spaced over elev_deg, n_azimuth columns over 360 degrees.

    Ring 0 is the lowest beam. Intensity is albedo brightness times |cos(incidence)|, scaled to 0..255.
    Points are ordered by azimuth column, then ring.
    """
    elev = np.deg2rad(np.linspace(elev_deg[0], elev_deg[1], n_beams))
    az = 2.0 * np.pi * np.arange(n_azimuth) / n_azimuth
    ce = np.cos(elev)[None]
    # Azimuth-major order: each 256-ray packet is a few neighbouring columns, a narrow cone.
    d_lidar = np.stack([np.cos(az)[:, None] * ce, np.sin(az)[:, None] * ce,
                        np.broadcast_to(np.sin(elev), (n_azimuth, n_beams))], -1).reshape(-1, 3)
    ring = np.tile(np.arange(n_beams), n_azimuth)
    pose = np.asarray(lidar2global, np.float64)
    d_glob = d_lidar @ pose[:3, :3].T
    origins = np.broadcast_to(pose[:3, 3], d_glob.shape)
    hits = cast_rays(geom, origins, d_glob, max_range)
    m = np.isfinite(hits.t)
    t = hits.t[m].astype(np.float64)
    cos_inc = np.abs((hits.normal[m] * d_glob[m]).sum(1))
    intensity = np.round(255.0 * np.clip(hits.albedo[m].mean(1) * cos_inc, 0.0, 1.0))
    points = np.concatenate([t[:, None] * d_lidar[m], intensity[:, None], ring[m, None]], 1)
    return LidarScan(points.astype(np.float32), hits.cls[m], hits.inst[m], origins[m].astype(np.float32),
                     (origins[m] + t[:, None] * d_glob[m]).astype(np.float32))


# --------------------------------------------------------------------------- benchmark scene and rig
def _bench_ground(half: float = 200.0, res: float = 0.1) -> GroundMap:
    """A 400 m square raster: a crossroads of 14 m roads with 3 m sidewalks and a dashed centre line."""
    c = -half + res * (np.arange(int(2 * half / res)) + 0.5)
    ax, ay = np.abs(c)[None, :], np.abs(c)[:, None]
    # Surface index per pixel (uint8 throughout: the raster has 16 M pixels): terrain, sidewalk, road, paint.
    surface = ((ax < 10) | (ay < 10)).astype(np.uint8)
    surface += (ax < 7) | (ay < 7)
    surface[(ay < 0.1) & (ax > 10) & (c[None, :] % 6.0 < 3.0)] = 3  # dashed line along the east-west road
    classes = np.array([OCC["terrain"], OCC["sidewalk"], OCC["driveable_surface"], OCC["driveable_surface"]],
                       np.uint8)[surface]
    palette = np.array([[90, 118, 62], [150, 150, 145], [72, 72, 76], [225, 225, 215]], np.uint8)
    return GroundMap(-half, -half, res, classes, palette[surface])


def _boxes(center: np.ndarray, size: np.ndarray, yaw: np.ndarray, color: np.ndarray, cls: int,
           inst: np.ndarray, tex: int) -> Boxes:
    n = len(center)
    return Boxes(center, size, yaw, color, np.full(n, cls), inst, np.full(n, tex))


def _bench_scene(seed: int = 0) -> SceneGeometry:
    """~150 buildings, ~150 trees, ~60 two-box cars and ~40 pedestrians around the crossroads."""
    rng = np.random.default_rng(seed)
    none = np.full(150, -1)
    bsize = rng.uniform([8, 8, 6], [25, 20, 30], (150, 3))
    bxy = rng.uniform(16 + 12.5, 195, (150, 2)) * rng.choice([-1, 1], (150, 2))
    buildings = _boxes(np.c_[bxy, bsize[:, 2] / 2], bsize, rng.uniform(-0.1, 0.1, 150),
                       rng.uniform(0.45, 0.8, (150, 3)), OCC["manmade"], none, TEX_WINDOWS)
    txy = np.c_[rng.uniform(-195, 195, 150), rng.choice([-1, 1], 150) * rng.uniform(11, 15, 150)]
    txy[::2] = txy[::2, ::-1]  # half the trees line the north-south road
    trunks = _boxes(np.c_[txy, np.full(150, 1.25)], np.tile([0.35, 0.35, 2.5], (150, 1)), np.zeros(150),
                    np.tile([0.35, 0.25, 0.15], (150, 1)), OCC["vegetation"], none, TEX_NOISE)
    crowns = Ellipsoids(np.c_[txy, np.full(150, 4.5)],
                        rng.uniform([1.6, 1.6, 2.0], [2.6, 2.6, 3.0], (150, 3)),
                        rng.uniform([0.15, 0.35, 0.1], [0.3, 0.55, 0.2], (150, 3)),
                        np.full(150, OCC["vegetation"]), none)
    # Cars in the four lanes, clear of the ego's lane segment (x in [-70, 0], y = -3.5).
    lane = rng.choice([-3.5, 3.5], 60)
    along = rng.uniform(-190, 190, 60)
    along[(lane < 0) & (along > -75) & (along < 5)] += 90.0
    ns = np.arange(60) % 3 == 0
    cxy = np.where(ns[:, None], np.c_[lane, along], np.c_[along, lane])
    cyaw = np.where(ns, np.pi / 2, 0.0) + np.where(lane > 0, np.pi, 0.0)
    paint, ids = rng.uniform(0.1, 0.9, (60, 3)), 1000 + np.arange(60)
    bodies = _boxes(np.c_[cxy, np.full(60, 0.75)], np.tile([4.5, 1.9, 0.9], (60, 1)), cyaw, paint, OCC["car"],
                    ids, TEX_PLAIN)
    cabins = _boxes(np.c_[cxy, np.full(60, 1.5)], np.tile([2.4, 1.7, 0.6], (60, 1)), cyaw, paint, OCC["car"],
                    ids, TEX_VEHICLE)
    pxy = np.c_[rng.uniform(-150, 150, 40), rng.choice([-1, 1], 40) * rng.uniform(7.5, 9.5, 40)]
    pids = 2000 + np.arange(40)
    peds = _boxes(np.c_[pxy, np.full(40, 0.725)], np.tile([0.5, 0.6, 1.45], (40, 1)), rng.uniform(0, 6.3, 40),
                  rng.uniform(0.1, 0.6, (40, 3)), OCC["pedestrian"], pids, TEX_PLAIN)
    heads = Ellipsoids(np.c_[pxy, np.full(40, 1.6)], np.tile([0.12, 0.12, 0.14], (40, 1)),
                       np.tile([0.55, 0.4, 0.3], (40, 1)), np.full(40, OCC["pedestrian"]), pids)
    return SceneGeometry(_bench_ground(), Boxes.concat([buildings, trunks, bodies, cabins, peds]),
                         Ellipsoids.concat([crowns, heads]))


def _bench_rig(width: int, height: int, ego: np.ndarray) -> list[Camera]:
    """nuScenes-like six-camera ring 1.5 m up: 70 degree HFOV, 110 degrees for the back camera."""
    cams = []
    for name, yaw_deg in zip(("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT",
                              "CAM_FRONT_LEFT"), (0, -55, -110, 180, 110, 55), strict=True):
        yaw = np.deg2rad(yaw_deg)
        f = width / 2 / np.tan(np.deg2rad(110 if name == "CAM_BACK" else 70) / 2)
        k = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
        # OpenCV axes in the ego frame: x right, y down, z along the camera's heading.
        axes = np.array([[0, 0, 1.0], [-1, 0, 0], [0, -1, 0]])
        pose = rigid(rot_z(yaw) @ axes, ego + np.array([1.0 + 0.8 * np.cos(yaw), 0.8 * np.sin(yaw), 1.5]))
        cams.append(Camera(name, k, pose, width, height))
    return cams


def bench_render(width: int, height: int, n_frames: int = 5) -> dict[str, float]:
    """Time render_cameras on a synthetic town with a six-camera rig driving down the east-west road.

    One untimed warm-up frame first. Returns seconds_per_frame (per six-camera frame), fps and rays_per_frame.
    """
    geom, light = _bench_scene(), Lighting()
    rigs = [_bench_rig(width, height, np.array([-60.0 + 10.0 * i, -3.5, 0.0])) for i in range(n_frames + 1)]
    render_cameras(geom, rigs[0], light)
    start = time.perf_counter()
    for cams in rigs[1:]:
        render_cameras(geom, cams, light)
    sec = (time.perf_counter() - start) / n_frames
    return {"seconds_per_frame": sec, "fps": 1.0 / sec, "rays_per_frame": float(6 * width * height)}
