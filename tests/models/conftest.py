"""Synthetic clips in the ``driveworld.keys`` layout, sized by a ``WorldModelConfig``."""

from __future__ import annotations

import math
from collections.abc import Callable

import pytest
import torch

from driveworld import keys
from driveworld.classes import FREE
from driveworld.models.build import WorldModelConfig, preset


def camera_rig(num_cameras: int, height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Intrinsics (N, 3, 3) and cam2ego (N, 4, 4) of cameras evenly spread in yaw, 1.6 m up, OpenCV axes."""
    f = 0.5 * width
    intrinsics = torch.tensor([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])
    cam2ego = torch.eye(4).repeat(num_cameras, 1, 1)
    for i in range(num_cameras):
        yaw = 2 * math.pi * i / num_cameras
        c, s = math.cos(yaw), math.sin(yaw)
        # columns: camera x (right), y (down), z (forward) in ego axes
        cam2ego[i, :3, :3] = torch.tensor([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])
        cam2ego[i, :3, 3] = torch.tensor([c, s, 1.6])
    return intrinsics.repeat(num_cameras, 1, 1), cam2ego


def make_batch(cfg: WorldModelConfig, batch_size: int = 1, seed: int = 0) -> dict:
    """A clip of T observed + L future frames with every label the world model reads."""
    g = torch.Generator().manual_seed(seed)
    b, t, n = batch_size, cfg.observe_steps, cfg.num_cameras
    total = t + cfg.imagine_steps
    h, w = cfg.image_size
    x, y, z = cfg.occ_size
    intrinsics, cam2ego = camera_rig(n, h, w)
    occ = torch.full((b, total, x, y, z), FREE)
    occ[..., 0] = torch.randint(0, FREE, (b, total, x, y), generator=g)
    occ[..., 1] = torch.where(torch.rand(b, total, x, y, generator=g) < 0.2, 4, FREE)  # cars
    m = 8
    boxes = torch.zeros(b, total, m, 9)
    boxes[..., :2] = torch.rand(b, total, m, 2, generator=g) * 60 - 30
    boxes[..., 7:9] = torch.randn(b, total, m, 2, generator=g)
    labels = torch.randint(-1, 10, (b, total, m), generator=g)
    return {
        keys.IMAGES: torch.randn(b, t, n, 3, h, w, generator=g),
        keys.INTRINSICS: intrinsics.expand(b, t, n, 3, 3).clone(),
        keys.CAM2EGO: cam2ego.expand(b, t, n, 4, 4).clone(),
        keys.EGO2GLOBAL: torch.eye(4, dtype=torch.float64).expand(b, total, 4, 4).clone(),
        keys.TIMESTAMPS: torch.arange(total).expand(b, total) * 500_000,
        keys.ACTIONS: torch.randn(b, total, 2, generator=g),
        keys.OCC: occ,
        keys.OCC_MASK_CAMERA: torch.rand(b, total, x, y, z, generator=g) > 0.2,
        keys.OCC_MASK_LIDAR: torch.rand(b, total, x, y, z, generator=g) > 0.2,
        keys.FLOW: torch.randn(b, total, x, y, z, 2, generator=g),
        keys.HAS_FLOW: torch.ones(b, dtype=torch.bool),
        keys.BOXES: boxes,
        keys.BOX_LABELS: labels,
        keys.BOX_COUNT: (labels >= 0).sum(-1),
    }


@pytest.fixture
def synthetic_batch() -> Callable[..., dict]:
    """``synthetic_batch(cfg, batch_size=1, seed=0)`` -> a clip for that config."""
    return make_batch


@pytest.fixture
def debug_cfg() -> WorldModelConfig:
    return preset("debug")
