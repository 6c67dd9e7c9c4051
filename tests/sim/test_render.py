"""The ray-casting renderer and lidar against analytic geometry, on tiny hand-built scenes."""

from __future__ import annotations

import numpy as np
import pytest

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
from driveworld.sim.render import cast_lidar, cast_rays, render_cameras

W, H, F = 48, 32, 30.0
CAM_Z = 1.5


def ground(road_class: int = OCC["driveable_surface"]) -> GroundMap:
    """A 100 m square raster at 0.5 m: terrain, with a road band at y in [-5, 5)."""
    classes = np.full((200, 200), OCC["terrain"], np.uint8)
    classes[90:110] = road_class
    albedo = np.where(classes[..., None] == road_class, 80, 120).astype(np.uint8).repeat(3, axis=2)
    return GroundMap(-50.0, -50.0, 0.5, classes, albedo)


def boxes(center, size, yaw=0.0, cls=OCC["manmade"], inst=5, tex=TEX_PLAIN) -> Boxes:
    return Boxes(np.array([center], float), np.array([size], float), np.array([yaw]),
                 np.array([[0.6, 0.5, 0.4]]), np.array([cls]), np.array([inst]), np.array([tex]))


def scene(b: Boxes | None = None, e: Ellipsoids | None = None) -> SceneGeometry:
    return SceneGeometry(ground(), Boxes.empty() if b is None else b, Ellipsoids.empty() if e is None else e)


def camera(yaw: float = 0.0, pos=(0.0, 0.0, CAM_Z), width: int = W, height: int = H) -> Camera:
    """OpenCV-axes pinhole looking along ``yaw`` (rad) in the horizontal plane."""
    axes = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # cam x, y, z in a yaw-0 rig
    k = np.array([[F, 0.0, width / 2], [0.0, F, height / 2], [0.0, 0.0, 1.0]])
    return Camera("CAM_FRONT", k, rigid(rot_z(yaw) @ axes, np.array(pos, float)), width, height)


def render(geom: SceneGeometry, cams: list[Camera] | None = None, light: Lighting | None = None) -> dict:
    return render_cameras(geom, cams or [camera()], light or Lighting())


def test_box_straight_ahead_has_analytic_depth_class_and_instance() -> None:
    geom = scene(boxes((10.0, 0.0, 2.0), (2.0, 6.0, 4.0), cls=OCC["car"], inst=42))
    out = render(geom)
    v, u = H // 2, W // 2
    assert out["depth"][0, v, u] == pytest.approx(9.0, abs=1e-3)
    assert out["semantic"][0, v, u] == OCC["car"]
    assert out["instance"][0, v, u] == 42
    # Every pixel on the face has the same z-depth (a fronto-parallel plane).
    face = out["instance"][0] == 42
    assert face.sum() > 50
    np.testing.assert_allclose(out["depth"][0][face], 9.0, atol=1e-3)


def test_box_centre_projects_onto_its_instance() -> None:
    center = np.array([12.0, 3.0, 1.0])
    geom = scene(boxes(center, (1.5, 1.5, 1.5), inst=7))
    cam = camera()
    p_cam = np.linalg.inv(cam.cam2global) @ np.r_[center, 1.0]
    uvw = cam.intrinsic @ p_cam[:3]
    u, v = (uvw[:2] / uvw[2]).astype(int)
    assert render(geom, [cam])["instance"][0, v, u] == 7


def test_ellipsoid_hit_at_analytic_distance() -> None:
    ell = Ellipsoids(np.array([[8.0, 0.0, CAM_Z]]), np.array([[1.0, 2.0, 3.0]]), np.array([[0.2, 0.5, 0.2]]),
                     np.array([OCC["vegetation"]]), np.array([-1]))
    hits = cast_rays(scene(e=ell), np.array([[0.0, 0.0, CAM_Z]]), np.array([[1.0, 0.0, 0.0]]), 100.0)
    assert hits.t[0] == pytest.approx(7.0, abs=1e-4)
    assert hits.cls[0] == OCC["vegetation"] and hits.inst[0] == -1
    np.testing.assert_allclose(hits.normal[0], [-1.0, 0.0, 0.0], atol=1e-5)
    # An oblique ray: the hit point lies on the ellipsoid's surface.
    d = np.array([8.0, 1.2, 1.0])
    d /= np.linalg.norm(d)
    hits = cast_rays(scene(e=ell), np.array([[0.0, 0.0, CAM_Z]]), d[None], 100.0)
    p = np.array([0.0, 0.0, CAM_Z]) + hits.t[0] * d
    assert (((p - ell.center[0]) / ell.radii[0]) ** 2).sum() == pytest.approx(1.0, abs=1e-4)


def test_ground_hit_at_analytic_point_with_raster_class() -> None:
    d = np.array([[3.0, 1.0, -CAM_Z], [3.0, 20.0, -CAM_Z]])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    hits = cast_rays(scene(), np.array([[0.0, 0.0, CAM_Z]] * 2), d, 100.0)
    np.testing.assert_allclose(hits.t, [np.sqrt(9 + 1 + CAM_Z**2), np.sqrt(9 + 400 + CAM_Z**2)], rtol=1e-5)
    assert list(hits.cls) == [OCC["driveable_surface"], OCC["terrain"]]
    assert list(hits.inst) == [-1, -1]
    np.testing.assert_allclose(hits.albedo, [[80 / 255] * 3, [120 / 255] * 3], atol=1e-6)
    np.testing.assert_allclose(hits.normal, [[0, 0, 1]] * 2)
    # In the rendered image: the bottom row sees the road at the analytic z-depth.
    cam = camera()
    out = render(scene(), [cam])
    v = H - 1
    ray = np.linalg.inv(cam.intrinsic) @ np.array([W / 2 + 0.5, v + 0.5, 1.0])  # camera frame, z = 1
    assert out["depth"][0, v, W // 2] == pytest.approx(CAM_Z / ray[1], rel=1e-4)  # camera y points down
    assert out["semantic"][0, v, W // 2] == OCC["driveable_surface"]


def test_sky_pixels_have_zero_depth_and_class_255() -> None:
    out = render(scene())
    top = slice(0, H // 2)  # above the horizon: nothing but sky
    assert (out["depth"][0, top] == 0).all()
    assert (out["semantic"][0, top] == 255).all()
    assert (out["instance"][0, top] == -1).all()
    assert out["rgb"][0, 0].std(axis=0).max() < 3  # a smooth gradient along a row


def test_nearest_of_two_overlapping_primitives_wins() -> None:
    # Faces at x = 9 (big box) and x = 8 (small box inside it); the ellipsoid's front is at x = 7.2.
    b = Boxes.concat([boxes((10.0, 0.0, 1.5), (2.0, 2.0, 3.0), inst=1),
                      boxes((9.0, 0.0, 1.5), (2.0, 1.0, 1.0), inst=2)])
    ell = Ellipsoids(np.array([[7.5, 0.0, CAM_Z]]), np.array([[0.3, 0.3, 0.3]]), np.array([[0.2, 0.5, 0.2]]),
                     np.array([OCC["vegetation"]]), np.array([3]))
    origin, ahead = np.array([[0.0, 0.0, CAM_Z]]), np.array([[1.0, 0.0, 0.0]])
    assert cast_rays(scene(b), origin, ahead, 100.0).inst[0] == 2
    hits = cast_rays(scene(b, ell), origin, ahead, 100.0)
    assert hits.inst[0] == 3 and hits.t[0] == pytest.approx(7.2, abs=1e-4)
    # Slightly higher, the small box is missed and the big one behind it is hit.
    hits = cast_rays(scene(b, ell), np.array([[0.0, 0.0, 2.5]]), ahead, 100.0)
    assert hits.inst[0] == 1 and hits.t[0] == pytest.approx(9.0, abs=1e-4)


def test_yawed_box_face_distance() -> None:
    yaw = np.deg2rad(30.0)
    center = np.array([10.0, 0.0, 2.0])
    b = boxes(center, (2.0, 6.0, 4.0), yaw=yaw)
    # The ray along the box's own local -x axis, through its centre, meets the face at half the length.
    axis = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    origin = center - 8.0 * axis
    hits = cast_rays(scene(b), origin[None], axis[None], 100.0)
    assert hits.t[0] == pytest.approx(7.0, abs=1e-4)
    np.testing.assert_allclose(hits.normal[0], -axis, atol=1e-5)
    # Along global x from the origin: the face plane x_local = -1 is crossed at t = (10 cos - 1) / cos.
    hits = cast_rays(scene(b), np.array([[0.0, 0.0, 2.0]]), np.array([[1.0, 0.0, 0.0]]), 100.0)
    assert hits.t[0] == pytest.approx((10.0 * np.cos(yaw) - 1.0) / np.cos(yaw), abs=1e-4)


def test_miss_beyond_max_dist() -> None:
    hits = cast_rays(scene(boxes((50.0, 0.0, 2.0), (2.0, 2.0, 4.0))), np.array([[0.0, 0.0, 2.0]]),
                     np.array([[1.0, 0.0, 0.0]]), 40.0)
    assert np.isinf(hits.t[0]) and hits.cls[0] == 255 and hits.inst[0] == -1


def test_lidar_sees_a_wall_at_known_range_and_nothing_beyond_max_range() -> None:
    # A wall 20 m ahead of a lidar that is yawed 90 degrees: the wall lies along the lidar's +x axis.
    wall = boxes((0.0, 20.5, 5.0), (60.0, 1.0, 10.0), inst=-1, tex=TEX_WINDOWS)
    pose = rigid(rot_z(np.pi / 2), np.array([0.0, 0.0, 1.8]))
    scan = cast_lidar(scene(wall), pose, n_beams=8, n_azimuth=360, max_range=40.0)
    on_wall = scan.cls == OCC["manmade"]
    assert on_wall.sum() > 50
    pts = scan.points[on_wall]
    np.testing.assert_allclose(pts[:, 0], 20.0, atol=1e-3)  # lidar-frame x is the wall's distance
    assert (np.linalg.norm(scan.points[:, :3], axis=1) <= 40.0 + 1e-3).all()
    assert ((pts[:, 3] >= 0) & (pts[:, 3] <= 255)).all() and (pts[:, 4] < 8).all()
    np.testing.assert_allclose(scan.hits_global - scan.origins_global, (
        scan.points[:, :3] @ pose[:3, :3].T), atol=1e-3)
    # Short range: the wall is out of reach, only the ground within range remains.
    near = cast_lidar(scene(wall), pose, n_beams=8, n_azimuth=360, max_range=15.0)
    assert not (near.cls == OCC["manmade"]).any()
    assert (np.linalg.norm(near.points[:, :3], axis=1) <= 15.0 + 1e-3).all()


def test_rendering_is_deterministic() -> None:
    b = boxes((10.0, 2.0, 3.0), (4.0, 4.0, 6.0), tex=TEX_WINDOWS)
    ell = Ellipsoids(np.array([[9.0, -3.0, 3.0]]), np.array([[1.5, 1.5, 2.0]]), np.array([[0.2, 0.5, 0.2]]),
                     np.array([OCC["vegetation"]]), np.array([-1]))
    geom = scene(b, ell)
    cams = [camera(0.0), camera(0.4)]
    a, b2 = render(geom, cams), render(geom, cams)
    for key in ("rgb", "depth", "semantic", "instance"):
        assert a[key].tobytes() == b2[key].tobytes()
    assert a["rgb"].shape == (2, H, W, 3) and a["rgb"].dtype == np.uint8
    assert a["depth"].dtype == np.float32 and a["semantic"].dtype == np.uint8
    assert a["instance"].dtype == np.int64


def test_shadow_darkens_the_ground_in_front_of_a_wall() -> None:
    # Sun high behind a 6 m wall at x = 10: its shadow covers the road for x in [5.5, 9.5].
    light = Lighting(sun_dir=np.array([0.6, 0.0, 0.8]))
    out = render(scene(boxes((10.0, 0.0, 3.0), (1.0, 40.0, 6.0), inst=1)), light=light)
    u = W // 2
    row_at = {x: int(np.floor(CAM_Z * F / x + H / 2)) for x in (7.0, 3.5)}  # image row seeing the road at x
    shadowed, lit = (out["rgb"][0, row_at[x], u].astype(int) for x in (7.0, 3.5))
    assert (out["semantic"][0, [row_at[7.0], row_at[3.5]], u] == OCC["driveable_surface"]).all()
    assert (lit > 2 * shadowed).all()
    # Without the wall the same patch is lit.
    bare = render(scene(), light=light)["rgb"][0, row_at[7.0], u].astype(int)
    assert (bare > 2 * shadowed).all()


def test_textures_modulate_the_base_colour() -> None:
    color = np.array([0.6, 0.5, 0.4], np.float32)
    ys, zs = np.meshgrid(np.linspace(-4.9, 4.9, 40), np.linspace(0.1, 5.9, 30))
    origins = np.stack([np.zeros(ys.size), ys.ravel(), zs.ravel()], 1)
    ahead = np.tile([1.0, 0.0, 0.0], (len(origins), 1))

    def face_albedo(tex: int, height: float) -> np.ndarray:
        geom = scene(boxes((10.0, 0.0, height / 2), (2.0, 10.0, height), tex=tex))
        hits = cast_rays(geom, origins, ahead, 100.0)
        return hits.albedo[np.isfinite(hits.t)]

    windows = face_albedo(TEX_WINDOWS, 6.0)
    assert np.isclose(windows, color, atol=1e-6).all(1).any()  # wall between windows
    assert np.isclose(windows, 0.4 * color, atol=1e-6).all(1).any()  # window panes
    glass = face_albedo(TEX_VEHICLE, 6.0)
    dark = glass.sum(1) < color.sum() - 1e-3
    assert 0.25 < dark.mean() < 0.45  # the upper ~35 % of the face
    noise = face_albedo(TEX_NOISE, 6.0) / color
    assert noise.min() >= 0.85 - 1e-6 and noise.max() <= 1.15 + 1e-6 and noise.std() > 0.01


def test_culling_never_changes_the_result() -> None:
    # Many primitives around the origin, rays in a coherent order (tight packets) and shuffled (loose ones).
    rng = np.random.default_rng(3)
    n = 40
    b = Boxes(np.c_[rng.uniform(-30, 30, (n, 2)), rng.uniform(0.5, 3, n)], rng.uniform(0.5, 6, (n, 3)),
              rng.uniform(-3, 3, n), rng.uniform(0, 1, (n, 3)), np.full(n, OCC["manmade"]), np.arange(n),
              np.full(n, TEX_PLAIN))
    e = Ellipsoids(np.c_[rng.uniform(-30, 30, (n, 2)), rng.uniform(1, 5, n)], rng.uniform(0.3, 3, (n, 3)),
                   rng.uniform(0, 1, (n, 3)), np.full(n, OCC["vegetation"]), 100 + np.arange(n))
    az, el = np.meshgrid(np.linspace(-np.pi, np.pi, 200), np.linspace(-0.5, 0.3, 40))
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)
    origins = np.tile([0.5, -0.5, 1.7], (len(dirs), 1))
    origins[::2] += rng.uniform(-0.5, 0.5, (len(dirs[::2]), 3))  # half the rays from scattered origins
    perm = rng.permutation(len(dirs))
    coherent = cast_rays(scene(b, e), origins, dirs, 60.0)
    shuffled = cast_rays(scene(b, e), origins[perm], dirs[perm], 60.0)
    assert (coherent.inst[perm] == shuffled.inst).all()
    # float32 intersections run relative to each packet's first origin: rounding differs with the packing.
    np.testing.assert_allclose(coherent.t[perm], shuffled.t, rtol=1e-4)
    assert (coherent.inst >= 0).mean() > 0.2
