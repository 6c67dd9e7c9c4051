"""Decoders (paper Sec. 3.2 and Eq. 4): y^_t = l(m(h~_t, s_t), b^), a^_t = pi(h_t, s_t).

* ``AdaINBEVGenerator`` is m: a 1D vector -> BEV map, by adaptive instance norm modulation of a learned
  constant BEV seed that is upsampled to the BEV size (as MILE's BEV decoder). The task prompt reuses it.
* ``OccupancyHead`` is l: BEV channels are lifted into Z x C' and a 3D conv net predicts per-voxel class
  logits, plus occupancy flow where the data has flow labels (OpenScene). Its output follows the configured
  occupancy grid, whatever the BEV resolution.
* ``PolicyHead`` is pi: an MLP predicting (speed, steering), as MILE.
"""

from __future__ import annotations

import contextlib
import math

import torch
import torch.nn.functional as F
from torch import nn

from driveworld.models.resize import bilinear_resize


class AdaIN(nn.Module):
    """x (B, C, Y, X), style (B, D) -> instance-normalised x scaled by (1 + gamma) and shifted by beta."""

    def __init__(self, style_dim: int, channels: int) -> None:
        super().__init__()
        self.affine = nn.Linear(style_dim, 2 * channels)

    def forward(self, x: torch.Tensor, style: torch.Tensor) -> torch.Tensor:
        gamma, beta = self.affine(style)[..., None, None].chunk(2, dim=1)
        return F.instance_norm(x) * (1 + gamma) + beta


class AdaINBEVGenerator(nn.Module):
    """(B, style_dim) -> (B, out_channels, Y, X).

    Args:
        style_dim: size of the conditioning vector.
        channels: width of the seed and of every block.
        out_channels: channels of the BEV map.
        out_hw: (Y, X) of the BEV map.
        num_upsamples: x2 bilinear upsampling blocks; the seed is ceil(out / 2**num_upsamples), at least 2.
    """

    def __init__(self, style_dim: int, channels: int, out_channels: int, out_hw: tuple[int, int],
                 num_upsamples: int = 3) -> None:
        super().__init__()
        seed_hw = tuple(math.ceil(s / 2**num_upsamples) for s in out_hw)
        if min(seed_hw) < 2:
            raise ValueError(f"{num_upsamples} upsamplings leave a {seed_hw} seed for a {out_hw} BEV; "
                             "instance norm needs at least 2 x 2, use fewer upsamplings")
        self.out_hw = tuple(out_hw)
        self.seed = nn.Parameter(torch.randn(1, channels, *seed_hw))
        blocks = range(num_upsamples + 1)
        self.convs = nn.ModuleList(nn.Conv2d(channels, channels, 3, padding=1) for _ in blocks)
        self.norms = nn.ModuleList(AdaIN(style_dim, channels) for _ in blocks)
        self.out = nn.Conv2d(channels, out_channels, 1)

    def forward(self, style: torch.Tensor) -> torch.Tensor:
        x = self.seed.expand(style.shape[0], -1, -1, -1)
        for i, (conv, norm) in enumerate(zip(self.convs, self.norms, strict=True)):
            if i:
                x = bilinear_resize(x, (2 * x.shape[-2], 2 * x.shape[-1]))
            x = F.leaky_relu(norm(conv(x), style), 0.2)
        return self.out(bilinear_resize(x, self.out_hw))


class OccupancyHead(nn.Module):
    """l: BEV (B, C, Y_bev, X_bev) -> logits (B, num_classes, X, Y, Z) and flow (B, 2, X, Y, Z) or None.

    The 3D convolutions run at the BEV resolution; when the occupancy grid is finer in x and y, the outputs
    are upsampled bilinearly, which keeps the cost of a 100 x 100 x 8 grid decoded from a 50 x 50 BEV close
    to that of the BEV.

    Args:
        in_channels: BEV channels.
        occ_size: (X, Y, Z) voxels of the occupancy grid (Occ3D order), same metric extent as the BEV.
        num_classes: 18 for Occ3D.
        channels: C', features per height after lifting.
        flow: add the occupancy-flow output (vx, vy in m/s).
    """

    def __init__(self, in_channels: int, occ_size: tuple[int, int, int], num_classes: int, channels: int = 16,
                 flow: bool = False) -> None:
        super().__init__()
        self.occ_size = tuple(occ_size)
        self.channels = channels
        self.lift = nn.Conv2d(in_channels, channels * self.occ_size[2], 1)
        self.conv = nn.Sequential(nn.Conv3d(channels, channels, 3, padding=1), nn.ReLU(inplace=True))
        self.classifier = nn.Conv3d(channels, num_classes, 1)
        self.flow = nn.Conv3d(channels, 2, 1) if flow else None

    def forward(self, bev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        b, _, h, w = bev.shape
        voxels = self.lift(bev).view(b, self.channels, self.occ_size[2], h, w)
        # oneDNN's bfloat16 Conv3d backward crashes (double free) on some shapes in torch 2.14 on CPU.
        with torch.autocast("cpu", enabled=False) if bev.device.type == "cpu" else contextlib.nullcontext():
            voxels = self.conv(voxels.float())
        logits = self._to_grid(self.classifier(voxels))
        return logits, None if self.flow is None else self._to_grid(self.flow(voxels))

    def _to_grid(self, x: torch.Tensor) -> torch.Tensor:
        """(B, K, Z, h, w) at BEV resolution -> (B, K, X, Y, Z). The 1x1x1 outputs are linear in the voxel
        features, so upsampling them equals classifying upsampled features, at a fraction of the cost."""
        x_size, y_size, _ = self.occ_size
        return bilinear_resize(x, (y_size, x_size)).permute(0, 1, 4, 3, 2)


class PolicyHead(nn.Module):
    """pi: (B, H + S) latent features -> (B, action_dim) actions (speed m/s, steering rad)."""

    def __init__(self, in_dim: int, hidden: int = 256, action_dim: int = 2) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(),
                                 nn.Linear(hidden, action_dim))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features)
