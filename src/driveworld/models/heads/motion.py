"""Motion forecasting (paper Tab. 6) with the "motion_forecasting" Task Prompt: K future modes of every agent.

Agents are queried where they are: GT boxes of the last observed frame in training, the detection head's
boxes at evaluation (UniAD's protocol: forecasts are scored on detected agents, EPA penalises false ones).
Each query reads the prompted BEV features by bilinear sampling at its centre, joined with its normalised
position and a class embedding, and an MLP predicts K trajectories of ``steps`` waypoints (0.5 s apart) in the
agent's own frame (x along its heading) plus K mode logits. Trajectories are rotated by the agent's yaw and
shifted to its centre, so the output is in the current ego frame like ``keys.AGENT_FUTURE``.
Loss (winner takes all, as MultiPath / UniAD): the mode with the lowest ADE to the GT over its valid steps
gets an L1 regression loss, and the mode logits a cross-entropy towards that mode.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from driveworld.classes import NUSC_DETECTION_CLASSES
from driveworld.models.heads.common import conv_block, sample_bev
from driveworld.models.view_transform import BEVGrid


class MotionHead(nn.Module):
    """Agent futures: BEV (B, C, Y, X) and agents (centres (B, N, 2), yaws (B, N), labels (B, N)) ->
    {"trajectories": (B, N, K, steps, 2) ego-frame positions, "mode_logits": (B, N, K)}.

    Args: in_channels, grid, channels (BEV conv width), hidden (MLP width), num_modes (K), steps.
    """

    def __init__(self, in_channels: int, grid: BEVGrid, channels: int = 64, hidden: int = 128,
                 num_modes: int = 6, steps: int = 6) -> None:
        super().__init__()
        self.grid = grid
        self.num_modes, self.steps = num_modes, steps
        self.context = nn.Sequential(conv_block(in_channels, channels), conv_block(channels, channels))
        self.label_embedding = nn.Embedding(len(NUSC_DETECTION_CLASSES), 16)
        self.mlp = nn.Sequential(nn.Linear(channels + 2 + 16, hidden), nn.ReLU(inplace=True),
                                 nn.Linear(hidden, hidden), nn.ReLU(inplace=True),
                                 nn.Linear(hidden, num_modes * (steps * 2 + 1)))

    def forward(self, bev: torch.Tensor, centres: torch.Tensor, yaws: torch.Tensor,
                labels: torch.Tensor) -> dict[str, torch.Tensor]:
        b, n = centres.shape[:2]
        feats = sample_bev(self.context(bev), centres, self.grid)
        half = centres.new_tensor([(self.grid.x_range[1] - self.grid.x_range[0]) / 2,
                                   (self.grid.y_range[1] - self.grid.y_range[0]) / 2])
        query = torch.cat([feats, centres / half, self.label_embedding(labels.clamp(min=0))], -1)
        out = self.mlp(query).view(b, n, self.num_modes, self.steps * 2 + 1)
        local = out[..., :-1].reshape(b, n, self.num_modes, self.steps, 2)
        cos, sin = torch.cos(yaws)[..., None, None], torch.sin(yaws)[..., None, None]
        ego = torch.stack([local[..., 0] * cos - local[..., 1] * sin, local[..., 0] * sin + local[..., 1] * cos], -1)
        return {"trajectories": ego + centres[:, :, None, None], "mode_logits": out[..., -1]}

    def loss(self, outputs: dict[str, torch.Tensor], future: torch.Tensor,
             mask: torch.Tensor) -> dict[str, torch.Tensor]:
        """future (B, N, steps, 2) GT positions (``keys.AGENT_FUTURE``), mask (B, N, steps) bool valid steps
        (padding agents all False) -> {"regression": L1 of the best mode, "classification": CE to it}."""
        valid = mask.any(-1)
        if not valid.any():
            zero = outputs["trajectories"].sum() * 0.0  # keeps the graph: every head gets a (zero) gradient
            return {"regression": zero, "classification": zero}
        traj = outputs["trajectories"][valid]  # (A, K, steps, 2)
        gt, m = future[valid][:, None], mask[valid][:, None].float()  # (A, 1, steps, 2), (A, 1, steps)
        ade = (torch.linalg.norm(traj - gt, dim=-1) * m).sum(-1) / m.sum(-1)
        best = ade.argmin(-1)
        chosen = traj[torch.arange(len(best), device=best.device), best]  # (A, steps, 2)
        l1 = ((chosen - gt[:, 0]).abs().sum(-1) * m[:, 0]).sum() / m.sum()
        return {"regression": l1, "classification": F.cross_entropy(outputs["mode_logits"][valid], best)}
