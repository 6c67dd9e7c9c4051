"""Dynamic Memory Bank (paper Sec. 3.1): motion-aware layer norm, the bounded history bank, and the velocity
estimates that feed the MLN.

* ``MotionAwareLayerNorm``: s~_t = gamma * LN(s_t) + beta with gamma = xi_1(v, dt), beta = xi_2(v, dt), two
  linear layers of the flattened velocities of K moving objects and the frame interval (after StreamPETR's
  MLN). Zero weights and gamma bias 1 make it exactly LN(s_t) at initialisation.
* ``DynamicMemoryBank``: a FIFO of the last ``size`` deterministic histories h; the refined history is
  h~_t = h_t + MHA(h_t, bank). The bank is a fixed-size tensor with a validity mask, so batches whose clips
  reset at different steps share one tensor and the length is bounded by construction.
* ``VelocityHead``: the paper does not say where v comes from. We estimate it from the BEV features b_t: an
  objectness map and a velocity map per BEV cell; the K cells with the highest objectness give v, ordered by
  objectness so that the flattened MLN input has a stable layout. The maps are supervised by occupancy
  (objectness) and by occupancy flow or box velocities (``losses.motion_targets``); v enters the MLN detached,
  so the MLN is a consumer of motion estimates and cannot reshape them to suit the latent dynamics.
"""

from __future__ import annotations

import torch
from torch import nn


class MotionAwareLayerNorm(nn.Module):
    """(B, D) state, (B, K, 2) velocities, (B,) dt seconds -> (B, D) motion-aware state."""

    def __init__(self, dim: int, num_objects: int) -> None:
        super().__init__()
        motion_dim = 2 * num_objects + 1
        self.norm = nn.LayerNorm(dim, elementwise_affine=False)
        self.gamma = nn.Linear(motion_dim, dim)
        self.beta = nn.Linear(motion_dim, dim)
        nn.init.zeros_(self.gamma.weight)
        nn.init.ones_(self.gamma.bias)
        nn.init.zeros_(self.beta.weight)
        nn.init.zeros_(self.beta.bias)

    def forward(self, s: torch.Tensor, velocity: torch.Tensor, dt: torch.Tensor) -> torch.Tensor:
        motion = torch.cat([velocity.flatten(1), dt[:, None].to(velocity.dtype)], dim=1)
        return self.gamma(motion) * self.norm(s) + self.beta(motion)


class DynamicMemoryBank(nn.Module):
    """Cross-attention of the history over a bounded bank of past histories.

    forward: h (B, H), bank (B, M, H), mask (B, M) bool (True = valid) -> h~ (B, H).
    """

    def __init__(self, dim: int, size: int, heads: int = 4) -> None:
        super().__init__()
        if size < 1:
            raise ValueError(f"memory bank size must be >= 1, got {size}")
        self.size = size
        self.attention = nn.MultiheadAttention(dim, heads, batch_first=True)

    def empty(self, batch_size: int, dim: int, device: torch.device | None = None,
              dtype: torch.dtype | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        return (torch.zeros(batch_size, self.size, dim, device=device, dtype=dtype),
                torch.zeros(batch_size, self.size, dtype=torch.bool, device=device))

    @staticmethod
    def push(bank: torch.Tensor, mask: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Append h (B, H) as the newest entry and drop the oldest."""
        bank = torch.cat([bank[:, 1:], h[:, None]], dim=1)
        mask = torch.cat([mask[:, 1:], mask.new_ones(mask.shape[0], 1)], dim=1)
        return bank, mask

    def forward(self, h: torch.Tensor, bank: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        attended, _ = self.attention(h[:, None], bank, bank, key_padding_mask=~mask, need_weights=False)
        return h + attended[:, 0]


class VelocityHead(nn.Module):
    """BEV (B, C, Y, X) -> objectness logits (B, Y, X) and velocities (B, 2, Y, X) in m/s (ego axes)."""

    def __init__(self, in_channels: int, num_objects: int, hidden: int = 32) -> None:
        super().__init__()
        self.num_objects = num_objects
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, hidden, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(hidden, 3, 1),
        )

    def forward(self, bev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.net(bev)
        return out[:, 0], out[:, 1:]

    def top_k(self, objectness: torch.Tensor, velocity: torch.Tensor) -> torch.Tensor:
        """Velocities (B, K, 2) of the K most object-like cells, most confident first, detached."""
        b = objectness.shape[0]
        index = objectness.detach().flatten(1).topk(self.num_objects, dim=1).indices  # sorted descending
        flat = velocity.detach().flatten(2)  # (B, 2, Y * X)
        return flat.gather(2, index[:, None].expand(b, 2, -1)).transpose(1, 2)
