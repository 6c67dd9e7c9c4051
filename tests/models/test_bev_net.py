"""The BEV encoder after the view transform (models.bev_net)."""

import pytest
import torch

from driveworld.models.bev_net import BEVResNet
from driveworld.models.build import build_encoder, debug


@pytest.mark.parametrize("hw", [(25, 25), (50, 50), (7, 12)])
def test_bev_resnet_keeps_the_shape(hw):
    net = BEVResNet(16, blocks=1, levels=3)
    assert net(torch.randn(2, 16, *hw)).shape == (2, 16, *hw)


def test_bev_resnet_fills_empty_cells_from_far_ones():
    """A splatted BEV is sparse: one non-zero pillar must reach cells 20 cells away, which l's 3x3x3 conv
    alone (one cell) cannot."""
    torch.manual_seed(0)
    net = BEVResNet(8, blocks=2, levels=3).eval()
    bev = torch.zeros(1, 8, 50, 50)
    bev[0, :, 25, 25] = torch.rand(8) + 1.0
    with torch.no_grad():
        changed = (net(bev) - net(torch.zeros_like(bev))).abs().sum(1)[0]
    assert changed[45, 45] > 0 and changed[5, 5] > 0


def test_bev_blocks_zero_builds_no_bev_net_and_the_default_does():
    cfg = debug()
    assert build_encoder(cfg.encoder, cfg.grid).bev_net is not None
    cfg.encoder.bev_blocks = 0
    encoder = build_encoder(cfg.encoder, cfg.grid)
    assert encoder.bev_net is None
    assert not any(k.startswith("bev_net.") for k in encoder.state_dict())


def test_bev_resnet_rejects_empty_configurations():
    with pytest.raises(ValueError, match="blocks >= 1"):
        BEVResNet(8, blocks=0)
