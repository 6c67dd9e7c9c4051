import math

import pytest
import torch

from driveworld.models.view_transform import (
    BEVGrid,
    LiftSplatShoot,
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
    view = LiftSplatShoot(16, 16, GRID, (1.0, 41.0, 5.0))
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


# ------------------------------------------------------------------------------ BEV pooling fast path (issue #9)
def _autograd_bev_pool(depth, context, geometry, grid, acc=torch.float32):
    """The pooling before the explicit backward: gathers and ``index_add_`` differentiated by autograd."""
    b, n, d, h, w = depth.shape
    c = context.shape[2]
    p = geometry.point_index
    pixel = torch.div(p, d * h * w, rounding_mode="floor") * (h * w) + p % (h * w)
    ctx = context.permute(0, 1, 3, 4, 2).reshape(-1, c)
    src = depth.reshape(-1)[p, None].to(acc) * ctx[pixel].to(acc)
    bev = src.new_zeros(b * grid.ny * grid.nx, c).index_add_(0, geometry.ranks, src)
    return bev.view(b, grid.ny, grid.nx, c).permute(0, 3, 1, 2).contiguous().to(context.dtype)


def _pool_inputs(dtype=torch.float32, grid=GRID, seed=0):
    g = torch.Generator().manual_seed(seed)
    b, n, d, h, w, c = 2, 3, 5, 3, 6, 4
    intrinsics, cam2ego = camera_rig(n, 24, 48)
    k = scale_intrinsics(intrinsics, 8).expand(b, n, 3, 3)
    e = cam2ego.expand(b, n, 4, 4)
    depths = torch.tensor([2.0, 9.0, 20.0, 35.0, 60.0])  # the 60 m bin lies outside the 40 m grid
    depth = torch.rand(b, n, d, h, w, generator=g).softmax(2).to(dtype).requires_grad_()
    context = torch.randn(b, n, c, h, w, generator=g).to(dtype).requires_grad_()
    return depth, context, pool_geometry(frustum_points(k, e, (h, w), depths), grid)


def _weighted_grads(out, *inputs, weight_dtype=torch.float32):
    weight = torch.randn(out.shape, generator=torch.Generator().manual_seed(1)).to(weight_dtype)
    return torch.autograd.grad((out.to(weight.dtype) * weight).sum(), inputs)


def test_pool_geometry_lists_each_in_grid_point_once_sorted_by_pillar():
    depth, _, geometry = _pool_inputs()
    ranks, points = geometry.ranks, geometry.point_index
    assert 0 < ranks.numel() < depth.numel()  # points outside the grid are dropped
    assert (ranks[1:] >= ranks[:-1]).all() and points.unique().numel() == points.numel()
    b, n, d, h, w = depth.shape
    bi, rest = points // (n * d * h * w), points % (n * d * h * w)
    ni, pix = rest // (d * h * w), rest % (h * w)
    torch.testing.assert_close(geometry.pixel_index, (bi * n + ni) * h * w + pix)
    occupied = torch.zeros(b * GRID.ny * GRID.nx, dtype=torch.bool)
    occupied[ranks] = True
    assert not occupied.all()  # some pillars stay empty


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_bev_pool_equals_the_autograd_path_with_gradients(dtype):
    depth, context, geometry = _pool_inputs(dtype)
    fast = bev_pool(depth, context, geometry, GRID)
    reference = _autograd_bev_pool(depth, context, geometry, GRID)
    assert fast.dtype == dtype and fast.shape == (2, 4, GRID.ny, GRID.nx)
    torch.testing.assert_close(fast, reference, rtol=0, atol=0)  # same gathers and sums: bit for bit
    empty = fast.abs().sum(1) == 0
    assert empty.any() and not empty.all()
    got, want = _weighted_grads(fast, depth, context), _weighted_grads(reference, depth, context)
    if dtype == torch.float32:
        for g, r in zip(got, want, strict=True):
            torch.testing.assert_close(g, r)
    else:
        # bf16: autograd's path rounds every point's context gradient to bf16 and sums them in bf16; ours sums
        # in float32 and rounds once, so it is compared with float64 gradients of the same bf16 inputs and
        # bf16 output gradient (and is the closer one).
        d64 = depth.detach().double().requires_grad_()
        c64 = context.detach().double().requires_grad_()
        out64 = _autograd_bev_pool(d64, c64, geometry, GRID, acc=torch.float64)
        exact = _weighted_grads(out64, d64, c64, weight_dtype=torch.bfloat16)
        for g, r, x in zip(got, want, exact, strict=True):
            assert g.dtype == dtype
            torch.testing.assert_close(g, x.to(dtype))
            assert (g.double() - x).abs().sum() <= (r.double() - x).abs().sum()
    # frustum points outside the grid get no depth gradient; so do pixels all of whose points are outside
    mask = torch.zeros(depth.numel(), dtype=torch.bool)
    mask[geometry.point_index] = True
    assert (got[0].reshape(-1)[~mask] == 0).all()


def test_bev_pool_under_autocast_matches_bf16_inputs():
    depth, context, geometry = _pool_inputs(torch.bfloat16)
    want = _weighted_grads(bev_pool(depth, context, geometry, GRID), depth, context)
    with torch.autocast("cpu", dtype=torch.bfloat16):  # backward inside autocast too, as FLOP counting does
        got = _weighted_grads(bev_pool(depth, context, geometry, GRID), depth, context)
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w, rtol=0, atol=0)


def test_bev_pool_gradcheck():
    depth, context, geometry = _pool_inputs()
    depth = depth.detach().double().requires_grad_()
    context = context.detach().double().requires_grad_()
    assert torch.autograd.gradcheck(lambda dp, cx: bev_pool(dp, cx, geometry, GRID), (depth, context))


def test_bev_pool_with_no_point_in_the_grid_is_zero():
    far = BEVGrid(x_range=(500.0, 540.0), y_range=(500.0, 540.0), nx=4, ny=4)
    depth, context, geometry = _pool_inputs(grid=far)
    assert geometry.ranks.numel() == 0
    bev = bev_pool(depth, context, geometry, far)
    assert bev.shape == (2, 4, 4, 4) and (bev == 0).all()
    for g in _weighted_grads(bev, depth, context):
        assert (g == 0).all()


def test_lss_checkpointing_gives_the_same_outputs_and_gradients():
    intrinsics, cam2ego = camera_rig(2, 32, 88)
    k = scale_intrinsics(intrinsics, 8).expand(2, 2, 3, 3)
    e = cam2ego.expand(2, 2, 4, 4)
    feats = torch.randn(2, 2, 8, 4, 11, generator=torch.Generator().manual_seed(0), requires_grad=True)
    lss = LiftSplatShoot(8, 8, GRID, (1.0, 41.0, 5.0)).train()
    results = []
    for checkpointing in (False, True):
        bev = lss(feats, k, e, checkpointing=checkpointing)
        results.append((bev, *_weighted_grads(bev, feats, *lss.parameters())))
    for got, want in zip(*results, strict=True):
        torch.testing.assert_close(got, want)


def test_encoder_checkpoints_its_view_transform_with_the_backbone_blocks():
    from driveworld.models.build import build_encoder, preset
    from driveworld.train.loop import checkpoint_backbone_blocks

    cfg = preset("debug")
    encoder = build_encoder(cfg.encoder, cfg.grid).train()
    assert not encoder.checkpointing()
    encoder.activation_checkpointing = True  # the explicit switch
    assert encoder.checkpointing()
    encoder.activation_checkpointing = False
    wrapper = torch.nn.ModuleDict({"encoder": encoder})  # as inside the world model
    assert checkpoint_backbone_blocks(wrapper) > 0  # what train.activation_checkpointing does
    assert encoder.checkpointing()
    assert not encoder.eval().checkpointing()  # only while training
