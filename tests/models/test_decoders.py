import pytest
import torch

from driveworld.models.decoders import AdaINBEVGenerator, OccupancyHead, PolicyHead


def test_generator_expands_a_vector_to_the_bev():
    gen = AdaINBEVGenerator(style_dim=10, channels=8, out_channels=5, out_hw=(25, 30), num_upsamples=2)
    assert gen.seed.shape == (1, 8, 7, 8)
    out = gen(torch.randn(3, 10))
    assert out.shape == (3, 5, 25, 30)
    with pytest.raises(ValueError):
        AdaINBEVGenerator(10, 8, 5, (4, 4), num_upsamples=2)


@pytest.mark.parametrize("bev_hw", [(10, 12), (5, 6)])
def test_occupancy_head_follows_the_occupancy_grid(bev_hw):
    head = OccupancyHead(in_channels=6, occ_size=(12, 10, 4), num_classes=18, channels=4, flow=True)
    logits, flow = head(torch.randn(2, 6, *bev_hw))
    assert logits.shape == (2, 18, 12, 10, 4) and flow.shape == (2, 2, 12, 10, 4)
    assert OccupancyHead(6, (12, 10, 4), 18, 4)(torch.randn(1, 6, 10, 12))[1] is None


def test_occupancy_axes_follow_the_bev_axes():
    """BEV cell (iy, ix) decodes into voxel column (ix, iy, :)."""
    head = OccupancyHead(in_channels=1, occ_size=(4, 3, 2), num_classes=2, channels=1)
    with torch.no_grad():
        head.lift.weight.fill_(1.0)
        head.lift.bias.zero_()
        head.conv[0].weight.zero_()
        head.conv[0].weight[0, 0, 1, 1, 1] = 1.0
        head.conv[0].bias.zero_()
        head.classifier.weight.fill_(1.0)
        head.classifier.bias.zero_()
    bev = torch.zeros(1, 1, 3, 4)
    bev[0, 0, 2, 1] = 1.0  # iy = 2, ix = 1
    logits, _ = head(bev)
    assert logits[0, 0, 1, 2].tolist() == [1.0, 1.0] and logits.sum().item() == 4.0


def test_policy_predicts_speed_and_steering():
    assert PolicyHead(12, hidden=16)(torch.randn(5, 12)).shape == (5, 2)
