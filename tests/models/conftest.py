"""Synthetic clips in the ``driveworld.keys`` layout, sized by a ``WorldModelConfig``."""

from __future__ import annotations

import math
from collections.abc import Callable

import pytest
import torch

from driveworld.bench import step as bench_step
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
    """A clip of T observed + L future frames with every label the world model reads, on ``camera_rig``."""
    h, w = cfg.image_size
    return bench_step.synthetic_batch(cfg, batch_size, seed, rig=camera_rig(cfg.num_cameras, h, w), car_layer=True)


@pytest.fixture
def synthetic_batch() -> Callable[..., dict]:
    """``synthetic_batch(cfg, batch_size=1, seed=0)`` -> a clip for that config."""
    return make_batch


@pytest.fixture
def debug_cfg() -> WorldModelConfig:
    return preset("debug")
