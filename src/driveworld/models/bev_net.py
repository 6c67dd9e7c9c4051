"""BEV encoder: a 2D residual network over the view transform's output (LSS's "BevEncode", BEVDet's "BEV
encoder"; Philion & Fidler 2020, Huang et al. 2021).

Why it is needed: LSS sum-pools frustum points into pillars, so b_t is sparse and its magnitude follows the
point density -- near pillars collect hundreds of points, far ones a handful, and pillars between the rays of
a coarse feature map none. A 1x1 lift and one 3x3x3 conv (the occupancy decoder l) cannot fill those holes
or reason over a building's extent: in our diagnosis an LSS encoder without this
network fitted 8 clips no better than the per-voxel label prior. LSS and BEVDet both run a ResNet over the
splatted BEV before any head; BEVFormer's encoder layers play that role for the attention view transform.

Layout: ``blocks`` torchvision ``BasicBlock``s at full resolution, the same at 1/2 and at 1/4 (channels x2,
x4), then an FPN-style top-down fusion back to full resolution (bilinear upsampling, concatenation, 3x3
conv). The receptive field reaches about 30 cells in each direction, most of the cpu preset's 50 x 50 grid.
"""

from __future__ import annotations

import torch
from torch import nn
from torchvision.models.resnet import BasicBlock

from driveworld.models.resize import bilinear_resize


def _stage(in_channels: int, out_channels: int, blocks: int, stride: int) -> nn.Sequential:
    downsample = None
    if stride != 1 or in_channels != out_channels:
        downsample = nn.Sequential(nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False),
                                   nn.BatchNorm2d(out_channels))
    layers = [BasicBlock(in_channels, out_channels, stride=stride, downsample=downsample)]
    layers += [BasicBlock(out_channels, out_channels) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


class BEVResNet(nn.Module):
    """(B, C, Y, X) -> (B, C, Y, X).

    Args:
        channels: C, in and out.
        blocks: residual blocks per level (>= 1).
        levels: resolution levels, each one halving Y and X (1: no downsampling).
    """

    def __init__(self, channels: int, blocks: int = 2, levels: int = 3) -> None:
        super().__init__()
        if blocks < 1 or levels < 1:
            raise ValueError(f"BEVResNet needs blocks >= 1 and levels >= 1, got blocks={blocks}, levels={levels}")
        widths = [channels * 2**i for i in range(levels)]
        self.stages = nn.ModuleList(
            _stage(widths[i - 1] if i else channels, widths[i], blocks, 1 if i == 0 else 2) for i in range(levels))
        # top-down: level i+1 (upsampled) concatenated with level i -> widths[i] channels
        self.fuse = nn.ModuleList(
            nn.Sequential(nn.Conv2d(widths[i] + widths[i + 1], widths[i], 3, padding=1, bias=False),
                          nn.BatchNorm2d(widths[i]), nn.ReLU(inplace=True))
            for i in range(levels - 1))

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        feats = []
        x = bev
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        x = feats[-1]
        for i in reversed(range(len(self.fuse))):
            up = bilinear_resize(x, feats[i].shape[-2:])
            x = self.fuse[i](torch.cat([feats[i], up], dim=1))
        return x
