import math

import torch

from driveworld.bench.compare import (
    compare_rssm,
    naive_bev_pool,
    pixel_index,
    prototype_bev_pool,
)
from driveworld.bench.step import chunked_sca_layer, nuscenes_rig
from driveworld.models.view_transform import (
    BEVGrid,
    SpatialCrossAttention,
    bev_pool,
    frustum_points,
    pool_geometry,
    project_references,
    scale_intrinsics,
)

GRID = BEVGrid(nx=40, ny=32)


def _inputs(dtype: torch.dtype = torch.float32):
    g = torch.Generator().manual_seed(0)
    b, n, d, h, w, c = 2, 6, 10, 4, 11, 5
    intrinsics, cam2ego = nuscenes_rig(n, (64, 176))
    k = scale_intrinsics(intrinsics, 16).expand(b, n, 3, 3)
    e = cam2ego.expand(b, n, 4, 4)
    depths = torch.linspace(2.0, 44.0, d)
    depth = torch.rand(b, n, d, h, w, generator=g).softmax(2).to(dtype).requires_grad_()
    context = torch.randn(b, n, c, h, w, generator=g).to(dtype).requires_grad_()
    geometry = pool_geometry(frustum_points(k, e, (h, w), depths), GRID)
    return depth, context, k, e, depths, geometry, (b, n, d, c, h, w)


def _grads(out: torch.Tensor, *inputs: torch.Tensor) -> list[torch.Tensor]:
    weight = torch.randn(out.shape, generator=torch.Generator().manual_seed(1))
    return list(torch.autograd.grad((out.float() * weight).sum(), inputs))


def test_naive_reference_equals_the_fast_paths_with_gradients():
    depth, context, k, e, depths, geometry, shape = _inputs()
    assert 0 < geometry.ranks.numel() < depth.numel()  # some points fall outside the grid
    naive = naive_bev_pool(depth, context, k, e, depths, GRID)
    fast = bev_pool(depth, context, geometry, GRID)
    proto = prototype_bev_pool(depth, context, geometry, pixel_index(geometry, shape), GRID)
    assert naive.abs().sum() > 0
    torch.testing.assert_close(fast, naive)
    torch.testing.assert_close(proto, naive)
    reference = _grads(naive, depth, context)
    for out in (fast, proto):
        for got, want in zip(_grads(out, depth, context), reference, strict=True):
            torch.testing.assert_close(got, want)


def test_prototype_keeps_bf16_inputs_and_outputs():
    depth, context, _, _, _, geometry, shape = _inputs(torch.bfloat16)
    proto = prototype_bev_pool(depth, context, geometry, pixel_index(geometry, shape), GRID)
    assert proto.dtype == torch.bfloat16
    torch.testing.assert_close(proto, bev_pool(depth, context, geometry, GRID))
    grads = _grads(proto, depth, context)
    assert [g.dtype for g in grads] == [torch.bfloat16, torch.bfloat16]


def test_compare_rssm_runs_at_tiny_sizes():
    result = compare_rssm(torch.device("cpu"), hidden_dim=32, state_dim=8, embed_dim=16, batch_size=2, steps=3,
                          dtypes=("fp32", "bf16"), repeats=1)
    assert result["setting"]["hidden"] == 32
    for name in ("reference_rssm", "mssm", "mssm_no_dmb_mln"):
        for dtype in ("fp32", "bf16"):
            assert math.isfinite(result[name][f"{dtype}_s"]) and result[name][f"{dtype}_s"] > 0
    assert result["mssm"]["params_m"] > result["mssm_no_dmb_mln"]["params_m"]


def test_chunked_sca_layer_equals_the_model_layer():
    grid = BEVGrid(nx=6, ny=5)
    sca = SpatialCrossAttention(8, grid, num_heights=2, num_points=3)
    layer = sca.layers[0]
    torch.nn.init.normal_(layer.offsets.weight, std=0.1)
    torch.nn.init.normal_(layer.weights.weight, std=0.1)
    intrinsics, cam2ego = nuscenes_rig(3, (64, 176))
    ref, visible = project_references(sca.references, scale_intrinsics(intrinsics, 16)[None], cam2ego[None],
                                      (4, 11))
    value = torch.randn(1, 3, 8, 4, 11, requires_grad=True)
    query = sca.queries.weight[None]
    whole = layer(query, value, ref, visible)
    chunked = chunked_sca_layer(layer, query, value, ref, visible, chunk=2)
    torch.testing.assert_close(chunked, whole)
    for got, want in zip(_grads(chunked, value, layer.offsets.weight), _grads(whole, value, layer.offsets.weight),
                         strict=True):
        torch.testing.assert_close(got, want)
