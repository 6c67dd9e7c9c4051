"""AdamW with decoupled weight decay on weights only, and a linear warm-up + cosine learning-rate schedule.

Weight decay applies to the matrices and convolution kernels (>= 2-D parameters); norms, biases and other
vectors are exempt, as in nanoGPT / timm: decaying a BatchNorm scale toward 0 only fights the next layer's
normalisation. ``train.backbone_lr_mult`` scales the image backbone's learning rate, as BEVFormer / UniAD do for
the pre-trained ResNet (``paramwise_cfg=dict(custom_keys={'img_backbone': dict(lr_mult=0.1)})``).
"""

from __future__ import annotations

import math
import warnings

import torch
from torch import nn
from torch.optim.lr_scheduler import CosineAnnealingLR, LambdaLR, LinearLR, LRScheduler, SequentialLR

from driveworld.config import TrainConfig
from driveworld.models.backbone import ResNetBackbone


def parameter_groups(model: nn.Module, weight_decay: float, backbone_lr_mult: float = 1.0,
                     lr: float | None = None) -> list[dict]:
    """AdamW groups: trainable >= 2-D tensors with ``weight_decay``, the rest with none.

    With ``backbone_lr_mult`` != 1 the parameters of every ``ResNetBackbone`` in ``model`` form two more groups
    (same weight-decay split) with lr ``lr * backbone_lr_mult``, after the others, so ``param_groups[0]`` keeps
    the base lr. With 1.0 the two groups are exactly those of a model without the option."""
    params = [p for p in model.parameters() if p.requires_grad]
    if backbone_lr_mult == 1.0:
        return [{"params": [p for p in params if p.ndim >= 2], "weight_decay": weight_decay},
                {"params": [p for p in params if p.ndim < 2], "weight_decay": 0.0}]
    if lr is None:
        raise ValueError("backbone_lr_mult != 1 needs the base lr")
    backbone = {id(p) for m in model.modules() if isinstance(m, ResNetBackbone) for p in m.parameters()}
    rest = [p for p in params if id(p) not in backbone]
    own = [p for p in params if id(p) in backbone]
    slow = lr * backbone_lr_mult
    return [{"params": [p for p in rest if p.ndim >= 2], "weight_decay": weight_decay},
            {"params": [p for p in rest if p.ndim < 2], "weight_decay": 0.0},
            {"params": [p for p in own if p.ndim >= 2], "weight_decay": weight_decay, "lr": slow},
            {"params": [p for p in own if p.ndim < 2], "weight_decay": 0.0, "lr": slow}]


def build_optimizer(model: nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    cuda = next(model.parameters()).device.type == "cuda"
    groups = parameter_groups(model, cfg.weight_decay, cfg.backbone_lr_mult, cfg.lr)
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=cfg.betas, fused=cuda)


def build_scheduler(optimizer: torch.optim.Optimizer, cfg: TrainConfig) -> LRScheduler:
    """Linear warm-up from ``warmup_start`` x lr over ``warmup_steps``, then cosine decay to ``min_lr_ratio`` x lr at
    ``steps`` (torch's ``LinearLR`` then ``CosineAnnealingLR``). Stepped once per optimiser step, skipped steps
    included, so the lr is a function of the step alone. Groups of different base lrs (``backbone_lr_mult``) each
    decay to ``min_lr_ratio`` x their own lr (mmcv's ``min_lr_ratio``), with the same closed-form cosine."""
    t_max = max(1, cfg.steps - cfg.warmup_steps)
    if len({g["initial_lr"] if "initial_lr" in g else g["lr"] for g in optimizer.param_groups}) > 1:
        ratio = cfg.min_lr_ratio
        decay: LRScheduler = LambdaLR(
            optimizer, lambda s: ratio + (1.0 - ratio) * 0.5 * (1.0 + math.cos(math.pi * min(s, t_max) / t_max)))
    else:
        decay = CosineAnnealingLR(optimizer, T_max=t_max, eta_min=cfg.lr * cfg.min_lr_ratio)
    if cfg.warmup_steps == 0:
        return decay
    warmup = LinearLR(optimizer, start_factor=cfg.warmup_start, end_factor=1.0, total_iters=cfg.warmup_steps)
    return SequentialLR(optimizer, [warmup, decay], milestones=[cfg.warmup_steps])


def schedule_at(optimizer: torch.optim.Optimizer, cfg: TrainConfig, step: int) -> LRScheduler:
    """``build_scheduler``'s schedule for ``cfg`` advanced to ``step``, for a resumed run (the optimizer's state
    restored): the lr is a function of the step and of this run's config alone. So a run resumed with more
    ``steps`` follows the longer schedule; a restored scheduler state would keep the old length, past which torch's
    cosine rises again. With the steps unchanged the replay gives the uninterrupted run's lrs exactly."""
    for group in optimizer.param_groups:  # as build_scheduler first found them
        group["lr"] = group.get("initial_lr", group["lr"])
    scheduler = build_scheduler(optimizer, cfg)
    with warnings.catch_warnings():  # no optimizer step in this process yet: torch warns of the order, wrongly here
        warnings.filterwarnings("ignore", message="Detected call of `lr_scheduler.step")
        for _ in range(step):
            scheduler.step()
    return scheduler
