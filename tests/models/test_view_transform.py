import math

import torch

from driveworld.models.view_transform import (
    BEVGrid,
    LiftSplatShoot,
    SpatialCrossAttention,
    bev_pool,
    frustum_points,
    pool_geometry,
    project_references,
    scale_intrinsics,
)
from tests.models.conftest import camera_rig

GRID = BEVGrid(nx=20, ny=16)  # 4 m x 5 m cells over [-40, 40]^2


def test_scale_intrinsics_maps_image_points_to_feature_pixel_centres():
    k = torch.tensor([[100.0, 0.0, 88.0], [0.0, 100.0, 32.0], [0.0, 0.0, 1.0]])
    stride = 8
    point = torch.tensor([1.0, -0.5, 4.0])
    u_img = (k @ point)[:2] / point[2]
    u_feat = (scale_intrinsics(k, stride) @ point)[:2] / point[2]
    torch.testing.assert_close(u_feat, (u_img - (stride - 1) / 2) / stride)


def test_a_projected_point_lands_in_the_right_bev_cell():
    intrinsics, cam2ego = camera_rig(1, 32, 88)
    k = scale_intrinsics(intrinsics, 8)[None]
    e = cam2ego[None]
    h, w, u, v = 4, 11, 7, 2
    depths = torch.tensor([5.0, 13.0, 21.0])
    # the ego point seen at feature pixel (u, v), 13 m along the optical axis, by hand
    ray = torch.tensor([(u - k[0, 0, 0, 2]) / k[0, 0, 0, 0], (v - k[0, 0, 1, 2]) / k[0, 0, 1, 1], 1.0])
    point = e[0, 0, :3, :3] @ (13.0 * ray) + e[0, 0, :3, 3]
    cam = torch.linalg.inv(e[0, 0])[:3] @ torch.cat([point, torch.ones(1)])
    torch.testing.assert_close((k[0, 0] @ cam)[:2] / cam[2], torch.tensor([float(u), float(v)]))
    depth = torch.zeros(1, 1, 3, h, w)
    depth[0, 0, 1, v, u] = 1.0
    context = torch.zeros(1, 1, 1, h, w)
    context[0, 0, 0, v, u] = 2.0
    geometry = pool_geometry(frustum_points(k, e, (h, w), depths), GRID)
    bev = bev_pool(depth, context, geometry, GRID)
    ix = math.floor((point[0].item() + 40.0) / GRID.dx)
    iy = math.floor((point[1].item() + 40.0) / GRID.dy)
    assert bev.shape == (1, 1, GRID.ny, GRID.nx)
    assert bev[0, 0, iy, ix].item() == 2.0 and bev.sum().item() == 2.0


def test_bev_pool_equals_a_naive_scatter():
    g = torch.Generator().manual_seed(0)
    b, n, d, h, w, c = 2, 2, 4, 3, 5, 3
    intrinsics, cam2ego = camera_rig(n, 24, 40)
    k = scale_intrinsics(intrinsics, 8).expand(b, n, 3, 3)
    e = cam2ego.expand(b, n, 4, 4)
    depths = torch.tensor([2.0, 9.0, 20.0, 35.0])
    depth = torch.rand(b, n, d, h, w, generator=g)
    context = torch.randn(b, n, c, h, w, generator=g)
    points = frustum_points(k, e, (h, w), depths)
    pooled = bev_pool(depth, context, pool_geometry(points, GRID), GRID)
    naive = torch.zeros(b, c, GRID.ny, GRID.nx)
    for bi in range(b):
        for ni in range(n):
            for di in range(d):
                for vi in range(h):
                    for ui in range(w):
                        x, y, z = points[bi, ni, di, vi, ui].tolist()
                        ix, iy = math.floor((x + 40) / GRID.dx), math.floor((y + 40) / GRID.dy)
                        if 0 <= ix < GRID.nx and 0 <= iy < GRID.ny and -1.0 <= z < 5.4:
                            naive[bi, :, iy, ix] += depth[bi, ni, di, vi, ui] * context[bi, ni, :, vi, ui]
    assert naive.abs().sum() > 0
    torch.testing.assert_close(pooled, naive)


def test_lss_caches_geometry_while_the_rig_repeats():
    lss = LiftSplatShoot(8, 8, GRID, depth_bins=(1.0, 41.0, 5.0))
    intrinsics, cam2ego = camera_rig(2, 32, 88)
    k, e = scale_intrinsics(intrinsics, 8)[None], cam2ego[None]
    first = lss.geometry(k, e, (4, 11))
    assert lss.geometry(k.clone(), e.clone(), (4, 11)) is first
    k2 = k.clone()
    k2[..., 0, 0] *= 1.1
    assert lss.geometry(k2, e, (4, 11)) is not first


def test_view_transforms_output_bev_and_pass_gradients():
    intrinsics, cam2ego = camera_rig(2, 32, 88)
    k = scale_intrinsics(intrinsics, 8).expand(3, 2, 3, 3)
    e = cam2ego.expand(3, 2, 4, 4)
    feats = torch.randn(3, 2, 16, 4, 11, requires_grad=True)
    for view in (LiftSplatShoot(16, 16, GRID, (1.0, 41.0, 5.0)), SpatialCrossAttention(16, GRID, 4, 2)):
        bev = view(feats, k, e)
        assert bev.shape == (3, 16, GRID.ny, GRID.nx)
        bev.square().mean().backward()
        assert all(p.grad is not None for p in view.parameters())
    assert feats.grad.abs().sum() > 0


def test_reference_points_project_into_the_cameras_that_see_them():
    intrinsics, cam2ego = camera_rig(2, 32, 88)  # cameras facing +x and -x
    k = scale_intrinsics(intrinsics, 8)[None]
    refs = torch.tensor([[[20.0, 0.0, 1.6]], [[-20.0, 0.0, 1.6]]])  # (Q=2, Z=1, 3)
    uv, visible = project_references(refs, k, cam2ego[None], (4, 11))
    assert visible[0, :, :, 0].tolist() == [[True, False], [False, True]]
    centre = k[0, 0, :2, 2]
    torch.testing.assert_close(uv[0, 0, 0, 0], centre)
