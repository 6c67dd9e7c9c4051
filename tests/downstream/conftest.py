"""Synthetic clips with every downstream label, on top of ``tests.models.conftest.make_batch``.

Agents move at constant velocity with stable ids over the T + L frames (the ego stands still, so every frame's
ego frame is the same), which makes the tracking, motion and occupancy targets consistent with each other.
"""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch

from driveworld import keys
from driveworld.keys import MAP_LAYERS
from driveworld.models.build import WorldModelConfig, preset
from tests.models.conftest import make_batch

FUTURE_STEPS = 6


def make_downstream_batch(cfg: WorldModelConfig, batch_size: int = 1, seed: int = 0, num_agents: int = 8) -> dict:
    """``make_batch`` plus coherent boxes, BOX_IDS, MAP, EGO_FUTURE, AGENT_FUTURE (+ masks), COMMAND and SCENE."""
    batch = make_batch(cfg, batch_size, seed)
    g = torch.Generator().manual_seed(seed + 1000)
    b, t, m = batch_size, cfg.observe_steps, num_agents
    total = t + cfg.imagine_steps
    labels = torch.randint(0, 10, (b, m), generator=g)
    labels[:, -2:] = -1  # padding rows
    start = torch.rand(b, m, 2, generator=g) * 50 - 25
    velocity = torch.randn(b, m, 2, generator=g) * 2
    times = 0.5 * torch.arange(total + FUTURE_STEPS)
    position = start[:, None] + velocity[:, None] * times[None, :, None, None]  # (B, T+L+6, M, 2)
    boxes = torch.zeros(b, total, m, 9)
    boxes[..., :2] = position[:, :total]
    boxes[..., 2] = 0.8
    boxes[..., 3:6] = torch.tensor([1.9, 4.5, 1.6]) * (0.8 + 0.4 * torch.rand(b, 1, m, 1, generator=g))
    boxes[..., 6] = torch.atan2(velocity[..., 1], velocity[..., 0])[:, None]
    boxes[..., 7:9] = velocity[:, None]
    h, w = cfg.grid.ny, cfg.grid.nx
    drivable = (torch.rand(b, t, 1, h, w, generator=g) < 0.5).expand(-1, -1, len(MAP_LAYERS), -1, -1)
    speed = 2 + 3 * torch.rand(b, 1, generator=g)
    ego_future = torch.zeros(b, FUTURE_STEPS, 2)
    ego_future[..., 0] = speed * 0.5 * torch.arange(1, FUTURE_STEPS + 1)
    ego_future[..., 1] = torch.randn(b, 1, generator=g) * 0.1 * torch.arange(1, FUTURE_STEPS + 1) ** 2
    batch.update({
        keys.BOXES: boxes,
        keys.BOX_LABELS: labels[:, None].expand(b, total, m).clone(),
        keys.BOX_IDS: torch.where(labels >= 0, torch.arange(m), -1)[:, None].expand(b, total, m).clone(),
        keys.BOX_COUNT: (labels >= 0).sum(-1)[:, None].expand(b, total).clone(),
        keys.MAP: drivable.to(torch.uint8).clone(),
        keys.EGO_FUTURE: ego_future,
        keys.EGO_FUTURE_MASK: torch.ones(b, FUTURE_STEPS, dtype=torch.bool),
        keys.AGENT_FUTURE: position[:, t : t + FUTURE_STEPS].transpose(1, 2).contiguous(),
        keys.AGENT_FUTURE_MASK: (labels >= 0)[..., None].expand(b, m, FUTURE_STEPS).clone(),
        keys.COMMAND: torch.randint(0, 3, (b, total), generator=g),
        keys.SCENE: [f"scene-{seed:04d}-{i}" for i in range(b)],
    })
    return batch


@pytest.fixture
def downstream_batch() -> Callable[..., dict]:
    """``downstream_batch(cfg, batch_size=1, seed=0)`` -> a clip with every downstream label."""
    return make_downstream_batch


@pytest.fixture
def debug_cfg() -> WorldModelConfig:
    return preset("debug")
