"""FPN-style neck: multi-scale backbone features -> one feature map at a chosen stride (paper Fig. 2).

The view transforms read a single level, so the neck runs the FPN top-down pathway (Lin et al. 2017) from
the coarsest level to ``out_stride`` and returns that level only.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn


class FPNNeck(nn.Module):
    """Top-down feature pyramid fused to one level.

    Args:
        in_channels: channels of the backbone levels, finest first.
        in_strides: strides of those levels; ``out_stride`` must be one of them. Finer levels are ignored.
        out_channels: C of the output map.
        out_stride: stride of the output map.

    Input: list of (B, C_i, H / s_i, W / s_i); output (B, out_channels, H / out_stride, W / out_stride).
    """

    def __init__(
        self, in_channels: Sequence[int], in_strides: Sequence[int], out_channels: int, out_stride: int = 16
    ) -> None:
        super().__init__()
        if out_stride not in in_strides:
            raise ValueError(f"out_stride {out_stride} must be one of the backbone strides "
                             f"{list(in_strides)}")
        self.first = list(in_strides).index(out_stride)
        used = list(in_channels)[self.first:]
        self.lateral = nn.ModuleList(nn.Conv2d(c, out_channels, 1) for c in used)
        self.output = nn.Sequential(
            nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
        )

    def forward(self, feats: Sequence[torch.Tensor]) -> torch.Tensor:
        feats = list(feats)[self.first:]
        x = self.lateral[-1](feats[-1])
        for lateral, f in zip(reversed(self.lateral[:-1]), reversed(feats[:-1]), strict=True):
            x = lateral(f) + F.interpolate(x, size=f.shape[-2:], mode="nearest")
        return self.output(x)
