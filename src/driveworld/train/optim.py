"""AdamW with decoupled weight decay on weights only, and a linear warm-up + cosine learning-rate schedule.

Weight decay applies to the matrices and convolution kernels (>= 2-D parameters); norms, biases and other
vectors are exempt, as in nanoGPT / timm: decaying a BatchNorm scale toward 0 only fights the next layer's
normalisation.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.optim.lr_scheduler import LambdaLR

from driveworld.config import TrainConfig


def parameter_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """Two AdamW groups: trainable >= 2-D tensors with ``weight_decay``, the rest with none."""
    params = [p for p in model.parameters() if p.requires_grad]
    return [{"params": [p for p in params if p.ndim >= 2], "weight_decay": weight_decay},
            {"params": [p for p in params if p.ndim < 2], "weight_decay": 0.0}]


def build_optimizer(model: nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    cuda = next(model.parameters()).device.type == "cuda"
    return torch.optim.AdamW(parameter_groups(model, cfg.weight_decay), lr=cfg.lr, betas=cfg.betas, fused=cuda)


def lr_factor(step: int, warmup_steps: int, total_steps: int, warmup_start: float, min_ratio: float) -> float:
    """Multiplier of the base lr for 0-based step ``step``: linear from ``warmup_start`` to 1 over
    ``warmup_steps``, then cosine from 1 to ``min_ratio`` at ``total_steps``."""
    if step < warmup_steps:
        return warmup_start + (1.0 - warmup_start) * step / warmup_steps
    progress = min(1.0, (step - warmup_steps) / max(1, total_steps - warmup_steps))
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def build_scheduler(optimizer: torch.optim.Optimizer, cfg: TrainConfig) -> LambdaLR:
    """Stepped once per optimiser step, skipped steps included, so the lr is a function of the step alone."""

    def factor(step: int) -> float:
        return lr_factor(step, cfg.warmup_steps, cfg.steps, cfg.warmup_start, cfg.min_lr_ratio)

    return LambdaLR(optimizer, factor)
