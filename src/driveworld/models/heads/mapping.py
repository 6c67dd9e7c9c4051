"""Online mapping as BEV segmentation (paper Tab. 4; UniAD / BEVFormer map segmentation) with the "mapping"
Task Prompt: one binary mask per ``keys.MAP_LAYERS`` layer (drivable, lane, divider, crossing).

The head predicts at the BEV resolution and upsamples its logits bilinearly to the map raster, which must
cover the same metric extent as the BEV grid. Loss: per-pixel BCE plus soft dice per layer (dice keeps the
thin divider and crossing layers, a few percent of the pixels, from collapsing to empty).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from driveworld.keys import MAP_LAYERS
from driveworld.models.heads.common import conv_block, dice_loss
from driveworld.models.resize import bilinear_resize


class MappingHead(nn.Module):
    """BEV (B, C, Y, X) -> map logits (B, len(MAP_LAYERS), *out_hw).

    Args: in_channels (BEV channels), channels (conv width), out_hw ((Y, X) of ``keys.MAP``).
    """

    def __init__(self, in_channels: int, channels: int, out_hw: tuple[int, int]) -> None:
        super().__init__()
        self.out_hw = tuple(out_hw)
        self.net = nn.Sequential(conv_block(in_channels, channels), conv_block(channels, channels),
                                 nn.Conv2d(channels, len(MAP_LAYERS), 1))

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        return bilinear_resize(self.net(bev), self.out_hw)

    def loss(self, logits: torch.Tensor, target: torch.Tensor) -> dict[str, torch.Tensor]:
        """logits (B, 4, Y, X), target (B, 4, Y, X) uint8 / bool masks -> {"bce", "dice"}."""
        if target.shape != logits.shape:
            raise ValueError(f"map target {tuple(target.shape)} does not match the head's {tuple(logits.shape)}: "
                             "set DownstreamConfig.map_size to the (Y, X) of keys.MAP")
        target = (target != 0).float()
        return {"bce": F.binary_cross_entropy_with_logits(logits, target), "dice": dice_loss(logits, target)}
