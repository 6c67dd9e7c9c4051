import math

import torch

from driveworld.bench.step import nuscenes_rig
from driveworld.models.view_transform import BEVGrid, bev_pool, frustum_points, pool_geometry, scale_intrinsics
from driveworld.tools.compare import autograd_bev_pool, compare_rssm, compare_sca, naive_bev_pool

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
    before = autograd_bev_pool(depth, context, geometry, GRID)
    fast = bev_pool(depth, context, geometry, GRID)
    assert naive.abs().sum() > 0
    torch.testing.assert_close(before, naive)
    torch.testing.assert_close(fast, naive)
    reference = _grads(naive, depth, context)
    for out in (before, fast):
        for got, want in zip(_grads(out, depth, context), reference, strict=True):
            torch.testing.assert_close(got, want)


def test_model_pool_keeps_bf16_inputs_and_outputs():
    depth, context, _, _, _, geometry, _ = _inputs(torch.bfloat16)
    fast = bev_pool(depth, context, geometry, GRID)
    assert fast.dtype == torch.bfloat16
    torch.testing.assert_close(fast, autograd_bev_pool(depth, context, geometry, GRID), rtol=0, atol=0)
    grads = _grads(fast, depth, context)
    assert [g.dtype for g in grads] == [torch.bfloat16, torch.bfloat16]


def test_compare_rssm_runs_at_tiny_sizes():
    result = compare_rssm(torch.device("cpu"), hidden_dim=32, state_dim=8, embed_dim=16, batch_size=2, steps=3,
                          dtypes=("fp32", "bf16"), repeats=1)
    assert result["setting"]["hidden"] == 32
    for name in ("reference_rssm", "mssm", "mssm_no_dmb_mln"):
        for dtype in ("fp32", "bf16"):
            assert math.isfinite(result[name][f"{dtype}_s"]) and result[name][f"{dtype}_s"] > 0
    assert result["mssm"]["params_m"] > result["mssm_no_dmb_mln"]["params_m"]


def test_compare_sca_paths_agree_at_tiny_sizes():
    result = compare_sca(torch.device("cpu"), bev=6, channels=8, frames=2, feature_hw=(4, 11), heights=2, points=2,
                         repeats=1)
    assert result["setting"]["frames"] == 2 and result["max_abs_diff"] < 1e-5
    assert result["sampling_tensor_gb"] == 2 * 6 * 8 * 36 * 2 * 4 / 1e9  # maps x C x queries x points x 4 B
    for path in ("whole", "chunked"):
        assert result[path]["fwd_bwd_s"] > 0 and math.isfinite(result[path]["peak_gb"])
    only = compare_sca(torch.device("cpu"), bev=6, channels=8, feature_hw=(4, 11), heights=2, points=2, repeats=1,
                       paths=("chunked",))
    assert "whole" not in only and "max_abs_diff" not in only
