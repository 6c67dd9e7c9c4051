"""FPN-style neck: multi-scale backbone features -> feature maps from a chosen stride on (paper Fig. 2).

The neck runs the FPN top-down pathway (Lin et al. 2017) from the coarsest level to ``out_stride``. LSS reads
that level only; the BEVFormer encoder reads ``num_outs`` levels at strides ``out_stride * 2^l``, as BEVFormer's
FPN (``num_outs=4``, strides 8-64): levels past the backbone's coarsest come from stride-2 3x3 convs on the
previous output (mmdet's ``add_extra_convs='on_output'`` with ReLU before them, which our outputs end in).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn


def _output_conv(channels: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(channels, channels, 3, padding=1, bias=False), nn.BatchNorm2d(channels),
                         nn.ReLU(inplace=True))


class FPNNeck(nn.Module):
    """Top-down feature pyramid.

    Args:
        in_channels: channels of the backbone levels, finest first.
        in_strides: strides of those levels; ``out_stride`` must be one of them. Finer levels are ignored.
        out_channels: C of the output maps.
        out_stride: stride of the (first) output map.
        num_outs: output levels; 1 returns one tensor, more a list (the modules of the first level, and so a
            one-level neck's weights and outputs, do not depend on it).

    Input: list of (B, C_i, H / s_i, W / s_i); output (B, out_channels, H / out_stride, W / out_stride), or for
    ``num_outs`` > 1 a list of (B, out_channels, H / s, W / s) at s = out_stride * 2^l, finest first.
    """

    def __init__(self, in_channels: Sequence[int], in_strides: Sequence[int], out_channels: int,
                 out_stride: int = 16, num_outs: int = 1) -> None:
        super().__init__()
        if out_stride not in in_strides:
            raise ValueError(f"out_stride {out_stride} must be one of the backbone strides "
                             f"{list(in_strides)}")
        if num_outs < 1:
            raise ValueError(f"num_outs must be >= 1, got {num_outs}")
        self.first = list(in_strides).index(out_stride)
        self.num_outs = num_outs
        used = list(in_channels)[self.first:]
        self.lateral = nn.ModuleList(nn.Conv2d(c, out_channels, 1) for c in used)
        self.output = _output_conv(out_channels)
        if num_outs > 1:  # built after the first level's modules, so those draw the same initial weights
            inner = min(num_outs, len(used)) - 1
            self.level_outputs = nn.ModuleList(_output_conv(out_channels) for _ in range(inner))
            self.extra = nn.ModuleList(nn.Conv2d(out_channels, out_channels, 3, stride=2, padding=1)
                                       for _ in range(num_outs - 1 - inner))

    def forward(self, feats: Sequence[torch.Tensor]) -> torch.Tensor | list[torch.Tensor]:
        feats = list(feats)[self.first:]
        x = self.lateral[-1](feats[-1])
        tops = [x]
        for lateral, f in zip(reversed(self.lateral[:-1]), reversed(feats[:-1]), strict=True):
            x = lateral(f) + F.interpolate(x, size=f.shape[-2:], mode="nearest")
            tops.append(x)
        if self.num_outs == 1:
            return self.output(x)
        tops = tops[::-1]  # finest first
        outs = [self.output(tops[0])] + [conv(t) for conv, t in zip(self.level_outputs, tops[1:], strict=False)]
        for conv in self.extra:
            outs.append(conv(outs[-1]))
        return outs
