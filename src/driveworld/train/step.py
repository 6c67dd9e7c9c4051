"""One optimiser step: the whole of what training does to the weights, in one readable function."""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import nn

from driveworld.train.numerics import BufferSnapshot, all_finite
from driveworld.train.rng import fold_seed


@dataclass
class StepOutput:
    """metrics: the model's named terms (``loss`` first), each a () tensor averaged over the micro-batches;
    grad_norm: () tensor, the global L2 norm before clipping; lr: the learning rate this step used;
    skipped: True if the loss or a gradient was non-finite and nothing was applied."""

    metrics: dict[str, torch.Tensor]
    grad_norm: torch.Tensor
    lr: float
    skipped: bool


def _single_rank(flag: torch.Tensor) -> bool:
    return bool(flag)


def train_step(
    model: nn.Module,
    batches: Sequence[dict],
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    *,
    autocast: Callable[[], contextlib.AbstractContextManager] = contextlib.nullcontext,
    grad_clip: float = 0.0,
    seeds: Sequence[int] | None = None,
    frame_generator: torch.Generator | None = None,
    any_rank: Callable[[torch.Tensor], bool] = _single_rank,
) -> StepOutput:
    """Forward, backward and update on ``batches``, the micro-batches of one optimiser step.

    Args:
        model: ``model(batch) -> (loss, metrics)``, possibly DDP-wrapped; in train mode.
        batches: micro-batches laid out as in ``driveworld.keys`` (images (B, T, N, 3, H, W), ...), on the
            model's device; their gradients are averaged (each loss is divided by ``len(batches)``).
        optimizer, scheduler: stepped once; the scheduler also on a skipped step, so the lr follows the step.
        autocast: factory of the forward pass's precision context (``numerics.autocast_factory``).
        grad_clip: max global gradient L2 norm; 0 disables clipping (the norm is still reported).
        seeds: one per micro-batch; torch's global generator and ``frame_generator`` are reseeded from it
            before that forward pass, which makes the model's noise a function of the data position only.
        frame_generator: the world model's generator of Static Scene Propagation frames, or None.
        any_rank: reduces this rank's "step is bad" flag across ranks (DDP: every rank must skip together,
            or the replicas diverge); the default is the single-process identity.
    """
    snapshot = BufferSnapshot(model)
    optimizer.zero_grad(set_to_none=True)
    n = len(batches)
    totals: dict[str, torch.Tensor] = {}
    loss_total = torch.zeros(())
    for i, batch in enumerate(batches):
        if seeds is not None:
            torch.manual_seed(seeds[i])
            if frame_generator is not None:  # its own stream, not a copy of the global one
                frame_generator.manual_seed(fold_seed(seeds[i], "frame"))
        # DDP all-reduces gradients in backward: only the last micro-batch needs to.
        sync = contextlib.nullcontext() if i == n - 1 or not hasattr(model, "no_sync") else model.no_sync()
        with sync:
            with autocast():
                loss, metrics = model(batch)
            (loss / n).backward()
        loss_total = loss_total.to(loss.device) + loss.detach().float()
        for name, value in metrics.items():
            totals[name] = totals.get(name, 0.0) + value.detach().float() / n
    params = [p for group in optimizer.param_groups for p in group["params"]]
    # max_norm=inf computes the norm without clipping; a non-finite norm is caught below, not raised.
    grad_norm = torch.nn.utils.clip_grad_norm_(params, grad_clip if grad_clip > 0 else float("inf"))
    lr = optimizer.param_groups[0]["lr"]
    skipped = any_rank(~all_finite(loss_total, grad_norm))
    if skipped:
        snapshot.restore()
        optimizer.zero_grad(set_to_none=True)
        with warnings.catch_warnings():  # "scheduler.step() before optimizer.step()": intended here
            warnings.simplefilter("ignore", UserWarning)
            scheduler.step()
    else:
        optimizer.step()
        scheduler.step()
    return StepOutput(totals, grad_norm.detach(), lr, skipped)
