"""``heads.common.warp_bev``: the ego-motion alignment of a previous BEV onto the current ego frame."""

import math

import torch

from driveworld.models.heads.common import warp_bev
from driveworld.models.view_transform import BEVGrid


def _pose(x: float = 0.0, y: float = 0.0, yaw: float = 0.0) -> torch.Tensor:
    c, s = math.cos(yaw), math.sin(yaw)
    p = torch.eye(4)
    p[:2, :2] = torch.tensor([[c, -s], [s, c]])
    p[:2, 3] = torch.tensor([x, y])
    return p


def test_warp_bev_identity_shift_and_rotation():
    grid = BEVGrid(x_range=(-4.0, 4.0), y_range=(-4.0, 4.0), nx=8, ny=8)
    features = torch.randn(2, 3, 8, 8)
    torch.testing.assert_close(warp_bev(features, torch.eye(4).expand(2, 4, 4), grid), features)
    # the destination ego sits one cell (1 m) ahead of the source: destination cell ix is source cell ix + 1
    shifted = warp_bev(features, _pose(x=1.0)[None].expand(2, 4, 4), grid)
    torch.testing.assert_close(shifted[..., :-1], features[..., 1:])
    assert shifted[..., -1].abs().max() == 0  # off the source grid: zeros
    # a quarter turn of the destination frame: destination (x, y) is source (-y, x)
    turned = warp_bev(features, _pose(yaw=math.pi / 2)[None].expand(2, 4, 4), grid)
    # destination cell (iy, ix) reads source x = -y -> ix_src = 7 - iy, source y = x -> iy_src = ix
    expected = features.flip(-1).transpose(-1, -2)
    torch.testing.assert_close(turned, expected, atol=1e-5, rtol=0)
