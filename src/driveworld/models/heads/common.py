"""Pieces shared by the downstream heads: conv blocks, BEV sampling, frame changes and box rasters.

Geometry follows ``models.view_transform.BEVGrid``: BEV tensors are (..., Y, X) and cell (iy, ix) has its
centre at x = x0 + (ix + 0.5) dx, y = y0 + (iy + 0.5) dy in the ego frame (x forward, y left).
Boxes use the ``keys.BOXES`` layout x, y, z, w, l, h, yaw, vx, vy (l along the heading).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from driveworld.models.view_transform import BEVGrid


def conv_block(in_channels: int, out_channels: int, stride: int = 1) -> nn.Sequential:
    """3x3 conv + GroupNorm + ReLU. GroupNorm, not BatchNorm: fine-tuning runs 1-2 clips per device."""
    groups = 8 if out_channels % 8 == 0 else 1
    return nn.Sequential(nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False),
                         nn.GroupNorm(groups, out_channels), nn.ReLU(inplace=True))


def normalised_coords(xy: torch.Tensor, grid: BEVGrid) -> torch.Tensor:
    """(..., 2) metric (x, y) -> (..., 2) ``grid_sample`` coordinates in [-1, 1] (align_corners=False)."""
    lo = xy.new_tensor([grid.x_range[0], grid.y_range[0]])
    hi = xy.new_tensor([grid.x_range[1], grid.y_range[1]])
    return (xy - lo) / (hi - lo) * 2.0 - 1.0


def sample_bev(features: torch.Tensor, xy: torch.Tensor, grid: BEVGrid) -> torch.Tensor:
    """Bilinear samples of features (B, C, Y, X) at metric points xy (B, N, 2) -> (B, N, C); 0 off the grid."""
    coords = normalised_coords(xy, grid)[:, :, None]
    return F.grid_sample(features, coords, mode="bilinear", align_corners=False)[..., 0].transpose(1, 2)


def warp_bev(features: torch.Tensor, dst2src: torch.Tensor, grid: BEVGrid) -> torch.Tensor:
    """Resample BEV features (B, C, Y, X) given in a source ego frame onto a destination frame's grid: the
    ego-motion alignment of a previous frame's BEV to the current one (BEVDet4D's ``shift_feature``, BEVFormer's
    ``prev_bev`` alignment before temporal self-attention).

    dst2src (B, 4, 4) maps destination ego coordinates to source ones; each destination cell centre is moved
    into the source frame and sampled bilinearly (0 where it falls off the source grid). Only the planar part
    (x, y, yaw) of the pose is used: BEV features have no height axis. The identity pose returns the input.
    """
    b = features.shape[0]
    centres = grid.cell_centres(features.device).to(dst2src.dtype).view(1, -1, 2).expand(b, -1, -1)
    xy = (dst2src[:, None, :2, :2] @ centres[..., None])[..., 0] + dst2src[:, None, :2, 3]
    coords = normalised_coords(xy, grid).view(b, grid.ny, grid.nx, 2).to(features.dtype)
    return F.grid_sample(features, coords, mode="bilinear", align_corners=False)


def cell_index(xy: torch.Tensor, grid: BEVGrid) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(..., 2) metric points -> integer (iy, ix) cells (...) and a (...) bool mask of points on the grid."""
    ix = torch.floor((xy[..., 0] - grid.x_range[0]) / grid.dx).long()
    iy = torch.floor((xy[..., 1] - grid.y_range[0]) / grid.dy).long()
    return iy, ix, (ix >= 0) & (ix < grid.nx) & (iy >= 0) & (iy < grid.ny)


def relative_poses(ego2global: torch.Tensor, reference: int) -> torch.Tensor:
    """Transforms from every frame's ego frame to frame ``reference``'s: (B, F, 4, 4) -> (B, F, 4, 4) float32.

    Composed in float64 (global coordinates are kilometres), returned in float32.
    """
    poses = ego2global.double()
    return (torch.linalg.inv(poses[:, reference : reference + 1]) @ poses).float()


def transform_boxes(boxes: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """Boxes (..., M, 9) in a source ego frame -> the target frame, by pose (..., 4, 4) (source -> target).

    Centres are moved, yaws turned by the pose's yaw and velocities (over ground, in ego axes) rotated.
    """
    rot, trans = pose[..., None, :3, :3], pose[..., None, :3, 3]
    out = boxes.clone()
    out[..., :3] = (rot @ boxes[..., :3, None])[..., 0] + trans
    out[..., 6] = boxes[..., 6] + torch.atan2(pose[..., 1, 0], pose[..., 0, 0])[..., None]
    out[..., 7:9] = (rot[..., :2, :2] @ boxes[..., 7:9, None])[..., 0]
    return out


def rasterise_boxes(boxes: torch.Tensor, ids: torch.Tensor, grid: BEVGrid) -> torch.Tensor:
    """Instance-id rasters of oriented boxes: boxes (N, M, 9), ids (N, M) int (<= 0: skip) -> (N, Y, X) int64.

    A cell belongs to a box when its centre lies inside the box, and the box's centre cell always does, so
    objects smaller than a cell of a coarse grid do not vanish. Where boxes overlap, the larger id wins.
    """
    centres = grid.cell_centres(boxes.device)  # (Y, X, 2)
    iy, ix, _ = cell_index(boxes[..., :2], grid)
    out = torch.zeros(boxes.shape[0], grid.ny, grid.nx, dtype=torch.long, device=boxes.device)
    rows = torch.arange(grid.ny, device=boxes.device)[:, None]
    cols = torch.arange(grid.nx, device=boxes.device)[None, :]
    for n in range(boxes.shape[0]):  # one frame at a time bounds memory to M x Y x X
        keep = ids[n] > 0
        if not keep.any():
            continue
        b = boxes[n, keep]
        d = centres[None] - b[:, None, None, :2]
        cos, sin = torch.cos(b[:, 6])[:, None, None], torch.sin(b[:, 6])[:, None, None]
        u = d[..., 0] * cos + d[..., 1] * sin
        v = -d[..., 0] * sin + d[..., 1] * cos
        inside = (u.abs() <= b[:, 4, None, None] / 2) & (v.abs() <= b[:, 3, None, None] / 2)
        inside |= (rows[None] == iy[n, keep][:, None, None]) & (cols[None] == ix[n, keep][:, None, None])
        out[n] = (inside.long() * ids[n, keep][:, None, None]).amax(0)
    return out


def dice_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Soft dice loss of binary maps (B, C, Y, X), averaged over samples and channels (V-Net, +1 smoothing)."""
    prob = logits.sigmoid().flatten(2)
    target = target.flatten(2).float()
    inter = (prob * target).sum(-1)
    return (1.0 - (2.0 * inter + 1.0) / (prob.sum(-1) + target.sum(-1) + 1.0)).mean()
