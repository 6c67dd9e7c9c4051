"""BEV future instance occupancy of vehicles (UniAD's occupancy prediction, paper Tab. 7) with the
"occupancy_prediction" Task Prompt.

Design: a dense head plus instance assignment from the agents' forecasts, instead of FIERY's centerness and
offset heads. The head predicts one binary vehicle-occupancy map per frame of the horizon (the present and
the clip's L future frames, 0.5 s apart), trained with BCE + dice on rasterised future boxes. Instances come
from the agents: each detected vehicle is placed at its centre now and along its most likely forecast mode
later (``heads.motion``), and every occupied cell takes the id of the nearest agent whose footprint circle
(half the box diagonal plus half a cell diagonal) contains it. As in UniAD, where instance masks come from
the agent queries of its motion stage, an instance keeps its id over the whole horizon by construction,
which VPQ rewards; cells no agent explains are left out of the instance map.

Targets: the boxes of frames T-1 ... T-1+L with a vehicle class (UniAD's motion 'car' group: every vehicle,
cycles included), moved into the current (last observed) ego frame with the ego poses and rasterised at the
BEV grid (``common.rasterise_boxes``); instance id = box id + 1, 0 = background.
"""

from __future__ import annotations

import torch
from torch import nn

from driveworld.classes import NUSC_DETECTION_CLASSES
from driveworld.models.heads.common import conv_block, dice_loss, rasterise_boxes, relative_poses, transform_boxes
from driveworld.models.view_transform import BEVGrid

VEHICLE_CLASSES = ("car", "truck", "construction_vehicle", "bus", "trailer", "motorcycle", "bicycle")
VEHICLE_LABELS = tuple(NUSC_DETECTION_CLASSES.index(c) for c in VEHICLE_CLASSES)


def is_vehicle(labels: torch.Tensor) -> torch.Tensor:
    """(...) detection labels -> (...) bool."""
    return torch.isin(labels, labels.new_tensor(VEHICLE_LABELS))


def future_instances(boxes: torch.Tensor, labels: torch.Tensor, ids: torch.Tensor, ego2global: torch.Tensor,
                     current: int, frames: int, grid: BEVGrid) -> torch.Tensor:
    """GT vehicle instance maps of frames current ... current + frames - 1, in frame ``current``'s ego frame.

    boxes (B, T+L, M, 9), labels / ids (B, T+L, M) (-1 padding), ego2global (B, T+L, 4, 4)
    -> (B, frames, Y, X) int64, id + 1 per instance, 0 background.
    """
    window = slice(current, current + frames)
    poses = relative_poses(ego2global, current)[:, window]
    moved = transform_boxes(boxes[:, window].float(), poses)
    keep = is_vehicle(labels[:, window]) & (ids[:, window] >= 0)
    instance = torch.where(keep, ids[:, window] + 1, 0)
    b = boxes.shape[0]
    return rasterise_boxes(moved.flatten(0, 1), instance.flatten(0, 1), grid).view(b, frames, grid.ny, grid.nx)


def assign_instances(occupied: torch.Tensor, centres: torch.Tensor, radii: torch.Tensor,
                     grid: BEVGrid) -> torch.Tensor:
    """Instance ids of occupied cells from agent positions, for one sample.

    occupied (F, Y, X) bool; centres (N, F, 2) each agent's position per frame; radii (N,) metres
    -> (F, Y, X) int64: 1 + index of the nearest agent within its radius, 0 elsewhere.
    """
    f = occupied.shape[0]
    out = torch.zeros(occupied.shape, dtype=torch.long, device=occupied.device)
    if not len(centres):
        return out
    cells = grid.cell_centres(occupied.device)  # (Y, X, 2)
    for t in range(f):
        dist = torch.linalg.norm(cells[None] - centres[:, t, None, None], dim=-1)  # (N, Y, X)
        dist = torch.where(dist <= radii[:, None, None], dist, torch.inf)
        nearest, index = dist.min(0)
        out[t] = torch.where(occupied[t] & torch.isfinite(nearest), index + 1, 0)
    return out


class FutureOccupancyHead(nn.Module):
    """BEV (B, C, Y, X) -> vehicle occupancy logits (B, frames, Y, X) for the present and the future frames.

    Args: in_channels, channels (conv width), frames (1 + L).
    """

    def __init__(self, in_channels: int, channels: int, frames: int) -> None:
        super().__init__()
        self.frames = frames
        self.net = nn.Sequential(conv_block(in_channels, channels), conv_block(channels, channels),
                                 nn.Conv2d(channels, frames, 1))

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        return self.net(bev)

    def loss(self, logits: torch.Tensor, instances: torch.Tensor) -> dict[str, torch.Tensor]:
        """logits (B, F, Y, X), GT instance maps (B, F, Y, X) -> {"bce", "dice"} on the occupied cells."""
        target = (instances > 0).float()
        return {"bce": nn.functional.binary_cross_entropy_with_logits(logits, target),
                "dice": dice_loss(logits, target)}
