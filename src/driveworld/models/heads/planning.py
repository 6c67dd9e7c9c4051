"""Planning (paper Tab. 8) with the "planning" Task Prompt: 6 ego waypoints, 0.5 s apart, in the current ego
frame, conditioned on the high-level driving command (0 right, 1 left, 2 straight, ``keys.COMMAND``).

The prompted BEV is reduced by two strided conv blocks and an adaptive 4 x 4 pooling, which keeps where
things are (the road ahead, an agent on the left) unlike a global pooling; an MLP adds a command embedding
and, with ``use_ego_status``, an embedding of the ego status (speed, steering and acceleration from
``keys.ACTIONS`` of the observed frames), and predicts per-step displacements whose cumulative sum is the
plan. "Is Ego Status All You Need?" (Li et al., CVPR 2024) shows that ego status alone gets most of the
open-loop L2 on nuScenes, so the switch exists to report both; without it the planner has no ego-status
parameters at all. Loss: L1 to the GT waypoints over their valid steps, plus an optional collision penalty:
the predicted future vehicle occupancy (detached: it only moves the plan) sampled at the ego box's centre
and corners at each waypoint that has an occupancy frame.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from driveworld.models.heads.common import conv_block, normalised_coords
from driveworld.models.view_transform import BEVGrid

EGO_LENGTH, EGO_WIDTH = 4.084, 1.85  # nuScenes ego box (m), as the planning metrics use it
EGO_CENTER_OFFSET = 0.5  # m: the box centre lies ahead of the waypoint (rear-axle reference), as the metrics
NUM_COMMANDS = 3
EGO_STATUS_DIM = 3  # speed (m/s), steering (rad), acceleration (m/s^2)


class PlanningHead(nn.Module):
    """BEV (B, C, Y, X), command (B,) int64, ego status (B, 3) or None -> waypoints (B, steps, 2).

    Args: in_channels, channels (conv width), hidden (MLP width), steps, use_ego_status.
    """

    def __init__(self, in_channels: int, channels: int = 64, hidden: int = 128, steps: int = 6,
                 use_ego_status: bool = False) -> None:
        super().__init__()
        self.steps = steps
        self.reduce = nn.Sequential(conv_block(in_channels, channels, stride=2), conv_block(channels, channels, 2),
                                    nn.AdaptiveAvgPool2d(4), nn.Flatten(), nn.Linear(channels * 16, hidden))
        self.command = nn.Embedding(NUM_COMMANDS, hidden)
        self.ego_status = nn.Linear(EGO_STATUS_DIM, hidden) if use_ego_status else None
        self.mlp = nn.Sequential(nn.ReLU(inplace=True), nn.Linear(hidden, hidden), nn.ReLU(inplace=True),
                                 nn.Linear(hidden, steps * 2))

    def forward(self, bev: torch.Tensor, command: torch.Tensor, ego_status: torch.Tensor | None = None) -> torch.Tensor:
        x = self.reduce(bev) + self.command(command)
        if self.ego_status is not None:
            if ego_status is None:
                raise ValueError("this planner was built with use_ego_status=True: pass the ego status")
            x = x + self.ego_status(ego_status)
        return self.mlp(x).view(-1, self.steps, 2).cumsum(1)

    @staticmethod
    def loss(waypoints: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """L1 over valid steps: waypoints / target (B, steps, 2), mask (B, steps) bool."""
        m = mask.float()
        return ((waypoints - target).abs().sum(-1) * m).sum() / m.sum().clamp(min=1)

    @staticmethod
    def collision_penalty(waypoints: torch.Tensor, occupancy: torch.Tensor, grid: BEVGrid) -> torch.Tensor:
        """Mean occupancy probability under the ego box along the plan.

        waypoints (B, steps, 2); occupancy (B, F, Y, X) probabilities of frames 0.5 s, 1.0 s, ... (waypoint k
        meets frame k); only the first min(steps, F) waypoints are checked. The box is oriented along the
        direction from the previous waypoint (the first from the ego origin).
        """
        n = min(waypoints.shape[1], occupancy.shape[1])
        if n == 0:
            return waypoints.sum() * 0.0
        wp = waypoints[:, :n]
        step = torch.diff(wp, dim=1, prepend=torch.zeros_like(wp[:, :1]))
        yaw = torch.atan2(step[..., 1], step[..., 0] + 1e-6)
        corners = wp.new_tensor([[0.0, 0.0], [0.5, 0.5], [0.5, -0.5], [-0.5, 0.5], [-0.5, -0.5]])
        corners = corners * wp.new_tensor([EGO_LENGTH, EGO_WIDTH]) + wp.new_tensor([EGO_CENTER_OFFSET, 0.0])
        cos, sin = torch.cos(yaw)[..., None], torch.sin(yaw)[..., None]
        points = torch.stack([corners[:, 0] * cos - corners[:, 1] * sin,
                              corners[:, 0] * sin + corners[:, 1] * cos], -1) + wp[:, :, None]  # (B, n, 5, 2)
        b, y, x = occupancy.shape[0], *occupancy.shape[-2:]
        maps = occupancy[:, :n].reshape(b * n, 1, y, x)
        coords = normalised_coords(points.reshape(b * n, -1, 1, 2), grid)
        return F.grid_sample(maps, coords, mode="bilinear", align_corners=False).mean()
