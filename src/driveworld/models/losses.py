"""DriveWorld pre-training objective (paper Eq. 3, supplementary Eq. 8):

    loss = sum_t^T [KL(q(s_t) || p(s_t)) + CE(y^_t, y_t) + L1(a^_t, a_t)]
         + sum_k^L [CE(y^_k, y_k) + L1(a^_k, a_k)]

plus an L2 occupancy-flow term where flow labels exist (OpenScene) and the auxiliary supervision of the
velocity head that feeds the MLN (``models.memory``). Every term is summed over its frames, as in Eq. 3, and
averaged over the batch and the voxels (cells) of each frame. ``LossConfig`` holds the weights.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F

from driveworld import keys
from driveworld.classes import FREE, OCC
from driveworld.models.mssm import Gaussian
from driveworld.models.view_transform import BEVGrid

# Occ3D classes that move: the objectness target of the velocity head.
DYNAMIC_CLASSES = tuple(OCC[c] for c in ("bicycle", "bus", "car", "construction_vehicle", "motorcycle",
                                         "pedestrian", "trailer", "truck"))


@dataclass
class LossConfig:
    """Weights and options of the pre-training loss.

    kl_balance: alpha of KL balancing (Hafner et al., DreamerV2; MILE uses 0.75, our default): the loss is
        alpha * KL(sg(q) || p) + (1 - alpha) * KL(q || sg(p)). Weighting the prior's side more moves the prior
        toward the posterior faster than the posterior is pulled toward a still-poor prior, which would
        otherwise wash information out of s_t early in training.
    free_nats: each of those two KL terms is floored at this many nats per step (DreamerV3's free bits, 1.0):
        below it the KL has no gradient, leaving the posterior room to carry scene information.
    visibility: which voxels the occupancy losses count: "ignore" (all), "mask_camera" (Occ3D's camera
        visibility, the standard for camera-only training) or "mask_lidar".
    class_weights: optional per-class CE weights (18 for Occ3D); losses are then means over voxels of
        weight[target] * CE.
    class_weighting: where ``class_weights`` is None, "enet" derives them from the training labels before the
        first step (``pretrain.run_pretrain``; stored in the run's config.yaml, so a resumed run keeps them):
        ENet's 1 / ln(1.02 + f_c) (Paszke et al. 2016), scaled so that their mean over the label distribution
        is 1 and the occupancy term keeps its weight in Eq. 3. Occupancy is ~85 % free and a car is 0.04 % of
        the visible voxels of our world, so unweighted CE settles on the label prior: the `cpu` encoder fitting a
        few clips scores no better than the prior without these weights, and well above it with them.
        Occupancy networks weight their CE the same way (SurroundOcc, Occ3D's baselines). "none":
        unweighted CE.
    action_scale: per-component divisors of the action error before its L1 (speed m/s, steering rad), so each
        component is counted in units of its typical size, as MILE trains on normalised actions (its speed
        normalisation is 5 m/s). (1, 1) counts raw units: a speed error of 1 m/s then weighs as much as a
        steering error of 1 rad, ~57 degrees. The reported action L1 (``OccupancyEvaluator``) stays in raw units.

    Defaults: Eq. 3's unit weights for its terms (``kl``, ``occ``, ``action`` and their future parts) and raw action
    units. The speed error then sends the shared encoder ~4x occupancy's gradient, but MILE's balance
    (``action_scale=(5, 1)``, ``kl=0.1``) did not make occupancy learn faster on our world, so the defaults stay
    as the paper has them.
    """

    kl: float = 1.0
    occ: float = 1.0
    occ_future: float = 1.0
    action: float = 1.0
    action_future: float = 1.0
    flow: float = 1.0
    objectness: float = 0.1
    velocity: float = 0.1
    kl_balance: float = 0.75
    free_nats: float = 1.0
    visibility: Literal["ignore", "mask_camera", "mask_lidar"] = "mask_camera"
    class_weights: tuple[float, ...] | None = None
    class_weighting: Literal["none", "enet"] = "none"
    action_scale: tuple[float, ...] = (1.0, 1.0)

    def __post_init__(self) -> None:
        self.action_scale = tuple(float(v) for v in self.action_scale)
        if not self.action_scale or min(self.action_scale) <= 0.0:
            raise ValueError(f"action_scale holds one positive divisor per action component (speed m/s, "
                             f"steering rad), got {self.action_scale}")
        if self.visibility not in ("ignore", "mask_camera", "mask_lidar"):
            raise ValueError(f"visibility must be 'ignore', 'mask_camera' or 'mask_lidar', "
                             f"got {self.visibility!r}")
        if self.class_weighting not in ("none", "enet"):
            raise ValueError(f"class_weighting must be 'none' or 'enet', got {self.class_weighting!r}")
        if not 0.0 <= self.kl_balance <= 1.0:
            raise ValueError(f"kl_balance is a mixing weight in [0, 1], got {self.kl_balance}")


def enet_class_weights(frequencies: torch.Tensor | list[float], c: float = 1.02) -> tuple[float, ...]:
    """Per-class CE weights 1 / ln(c + f_c) from label frequencies f (K,) (any scale; normalised here), scaled
    so that sum_c f_c w_c = 1. Classes absent from the labels get the largest weight, 1 / ln(c)."""
    f = torch.as_tensor(frequencies, dtype=torch.float64)
    if f.ndim != 1 or (f < 0).any() or f.sum() <= 0:
        raise ValueError(f"class frequencies must be a non-negative (K,) vector with a positive sum, got {f}")
    f = f / f.sum()
    w = 1.0 / torch.log(c + f)
    return tuple(float(x) for x in w / (f * w).sum())


def gaussian_kl(p: Gaussian, q: Gaussian) -> torch.Tensor:
    """KL(p || q) of diagonal Gaussians, summed over the last dim: (..., S) -> (...)."""
    var_ratio = (p.std / q.std) ** 2
    mahalanobis = ((p.mean - q.mean) / q.std) ** 2
    return 0.5 * (var_ratio + mahalanobis - 1.0 - var_ratio.log()).sum(-1)


def balanced_kl(posterior: Gaussian, prior: Gaussian, alpha: float, free_nats: float) -> torch.Tensor:
    """Per-step KL loss with balancing and free nats: (..., S) -> (...)."""
    dyn = gaussian_kl(posterior.detach(), prior).clamp(min=free_nats)
    rep = gaussian_kl(posterior, prior.detach()).clamp(min=free_nats)
    return alpha * dyn + (1.0 - alpha) * rep


def _visibility(batch: dict, cfg: LossConfig, frames: slice) -> torch.Tensor | None:
    if cfg.visibility == "ignore":
        return None
    key = keys.OCC_MASK_CAMERA if cfg.visibility == "mask_camera" else keys.OCC_MASK_LIDAR
    if key not in batch:
        raise KeyError(f"LossConfig.visibility={cfg.visibility!r} needs batch[{key!r}]; set "
                       "visibility='ignore' for data without visibility masks")
    return batch[key][:, frames].bool()


def _frame_means(values: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """values (B, F, ...) -> (F,) (masked) means over the batch and the remaining dims."""
    if mask is None:
        return values.flatten(2).mean(dim=(0, 2))
    mask = mask.to(values.dtype)
    total = (values * mask).transpose(0, 1).flatten(1).sum(1)
    return total / mask.transpose(0, 1).flatten(1).sum(1).clamp(min=1.0)


def occupancy_ce(logits: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None,
                 class_weights: tuple[float, ...] | None = None) -> torch.Tensor:
    """logits (B, F, K, X, Y, Z), target (B, F, X, Y, Z) class ids, mask (B, F, X, Y, Z) -> (F,) per frame."""
    weight = None if class_weights is None else logits.new_tensor(class_weights, dtype=torch.float32)
    shape = target.shape
    logits, target = logits.flatten(0, 1).float(), target.flatten(0, 1).long()  # (N, K, X, Y, Z), (N, X, Y, Z)
    # The CE runs over the voxel axes in the logits' memory order: the occupancy head's logits are (K, Z, Y, X) in
    # memory, viewed as (K, X, Y, Z), and cross-entropy on that view would first copy it, and its gradient, whole.
    order = sorted(range(2, logits.dim()), key=lambda d: -logits.stride(d))
    ce = F.cross_entropy(logits.permute(0, 1, *order), target.permute(0, *(d - 1 for d in order)), weight=weight,
                         reduction="none")
    ce = ce.permute(0, *(1 + order.index(d) for d in range(2, logits.dim())))  # back to (N, X, Y, Z)
    return _frame_means(ce.view(shape), mask)


def action_l1(pred: torch.Tensor, target: torch.Tensor, scale: Sequence[float] | None = None) -> torch.Tensor:
    """(B, F, A) -> (F,) batch means of the L1 norm over the action components, each error divided by its
    ``scale`` (A,) entry where given (``LossConfig.action_scale``)."""
    error = (pred.float() - target.float()).abs()
    if scale is not None:
        if len(scale) != error.shape[-1]:
            raise ValueError(f"action_scale has {len(scale)} entries for {error.shape[-1]} action components")
        error = error / error.new_tensor(scale)
    return error.sum(-1).mean(0)


def flow_l2(pred: torch.Tensor, batch: dict, mask: torch.Tensor | None) -> torch.Tensor:
    """pred (B, F, 2, X, Y, Z) for the first F frames -> (F,) squared errors on occupied voxels of the samples
    with flow labels (zeros, still in the graph, when the batch has none: DDP needs no unused parameters)."""
    frames = slice(0, pred.shape[1])
    if keys.FLOW not in batch:
        return pred.flatten(2).sum(2).mean(0) * 0.0
    target = batch[keys.FLOW][:, frames].permute(0, 1, 5, 2, 3, 4).float()
    valid = batch[keys.OCC][:, frames] != FREE
    if keys.HAS_FLOW in batch:
        valid = valid & batch[keys.HAS_FLOW].bool().view(-1, 1, 1, 1, 1)
    if mask is not None:
        valid = valid & mask
    return _frame_means(((pred.float() - target) ** 2).sum(2), valid)


def motion_targets(batch: dict, grid: BEVGrid, steps: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Velocity-head targets for the first ``steps`` frames at BEV resolution (Y, X) = (grid.ny, grid.nx).

    objectness (B, F, Y, X) float: a cell holds a voxel of a moving class (``DYNAMIC_CLASSES``).
    velocity (B, F, 2, Y, X) and its mask (B, F, Y, X): the mean occupancy flow of a cell's moving voxels
    where ``HAS_FLOW``, else the (vx, vy) of the boxes whose centres fall in the cell.
    """
    occ = batch[keys.OCC][:, :steps]
    b, f = occ.shape[:2]
    dynamic = torch.isin(occ, occ.new_tensor(DYNAMIC_CLASSES))  # (B, F, X, Y, Z)
    size = (grid.ny, grid.nx)

    def pool_sum(x: torch.Tensor) -> torch.Tensor:  # (B, F, C, X, Y) sums -> (B, F, C, Y, X) at BEV size
        x = x.transpose(-1, -2).flatten(0, 1)
        area = x.shape[-2] * x.shape[-1] / (grid.ny * grid.nx)
        return (F.adaptive_avg_pool2d(x, size) * area).view(b, f, -1, *size)

    objectness = pool_sum(dynamic.any(-1)[:, :, None].float())[:, :, 0].gt(0).float()
    velocity = torch.zeros(b, f, 2, *size, device=occ.device)
    mask = torch.zeros(b, f, *size, dtype=torch.bool, device=occ.device)
    if keys.BOXES in batch:
        boxes = batch[keys.BOXES][:, :steps].float()
        vel = boxes[..., 7:9]
        ix = torch.floor((boxes[..., 0] - grid.x_range[0]) / grid.dx).long()
        iy = torch.floor((boxes[..., 1] - grid.y_range[0]) / grid.dy).long()
        valid = ((batch[keys.BOX_LABELS][:, :steps] >= 0) & torch.isfinite(vel).all(-1)
                 & (ix >= 0) & (ix < grid.nx) & (iy >= 0) & (iy < grid.ny))
        cell = torch.where(valid, iy * grid.nx + ix, 0)
        weight = valid.float()
        sums = vel.new_zeros(b, f, grid.ny * grid.nx, 2).scatter_add_(
            2, cell[..., None].expand(-1, -1, -1, 2), torch.nan_to_num(vel) * weight[..., None])
        counts = weight.new_zeros(b, f, grid.ny * grid.nx).scatter_add_(2, cell, weight)
        velocity = (sums / counts.clamp(min=1)[..., None]).permute(0, 1, 3, 2).reshape(b, f, 2, *size)
        mask = counts.view(b, f, *size) > 0
    if keys.FLOW in batch:
        weight = dynamic.float()
        flow = batch[keys.FLOW][:, :steps].float()
        sums = pool_sum((flow * weight[..., None]).sum(-2).permute(0, 1, 4, 2, 3))
        counts = pool_sum(weight.sum(-1)[:, :, None])[:, :, 0]
        has_flow = batch.get(keys.HAS_FLOW, torch.ones(b, dtype=torch.bool, device=occ.device)).bool()
        has = has_flow.view(b, 1, 1, 1)
        velocity = torch.where(has[:, :, None], sums / counts.clamp(min=1e-6)[:, :, None], velocity)
        mask = torch.where(has, counts > 0, mask)
    return objectness, velocity, mask


def world_model_loss(outputs: dict, batch: dict, cfg: LossConfig, grid: BEVGrid) -> tuple[torch.Tensor, dict]:
    """Eq. 3 on the outputs of ``DriveWorld.predict``; returns the weighted total and the unweighted terms.

    Terms: kl (balanced, free nats), kl_raw (KL(q || p), for monitoring only), occ, occ_future, action,
    action_future, and where the model has the heads: flow, objectness, velocity.
    """
    steps = outputs["posterior"].mean.shape[1]
    logits, actions = outputs["occupancy"], batch[keys.ACTIONS]
    frames = slice(0, logits.shape[1])
    mask = _visibility(batch, cfg, frames)
    occ = occupancy_ce(logits, batch[keys.OCC][:, frames], mask, cfg.class_weights)
    act = action_l1(outputs["action"], actions[:, frames], cfg.action_scale)
    post, prior = outputs["posterior"], outputs["prior"]
    terms = {
        "kl": balanced_kl(post, prior, cfg.kl_balance, cfg.free_nats).mean(0).sum(),  # Eq. 3: sum_t KL(q || p)
        "kl_raw": gaussian_kl(post, prior).mean(0).sum().detach(),
        "occ": occ[:steps].sum(),  # Eq. 3: sum_t CE(y^_t, y_t)
        "occ_future": occ[steps:].sum(),  # Eq. 3: sum_k CE(y^_k, y_k) over the imagined frames
        "action": act[:steps].sum(),  # Eq. 3: sum_t L1(a^_t, a_t)
        "action_future": act[steps:].sum(),  # Eq. 3: sum_k L1(a^_k, a_k)
    }
    if outputs.get("flow") is not None:
        terms["flow"] = flow_l2(outputs["flow"], batch, mask).sum()
    if "objectness" in outputs:
        objectness, velocity, vmask = motion_targets(batch, grid, steps)
        terms["objectness"] = F.binary_cross_entropy_with_logits(
            outputs["objectness"].float(), objectness, reduction="none").mean(dim=(0, 2, 3)).sum()
        error = (outputs["velocity"].float() - velocity).abs().sum(2)
        terms["velocity"] = _frame_means(error, vmask).sum()
    total = sum(getattr(cfg, name) * value for name, value in terms.items() if name != "kl_raw")
    return total, terms


def pretrain_loss(outputs: dict, batch: dict, cfg: LossConfig) -> tuple[torch.Tensor, dict]:
    """Single-frame occupancy pre-training: CE (+ flow L2) over the observed frames of ``outputs``."""
    frames = slice(0, outputs["occupancy"].shape[1])
    mask = _visibility(batch, cfg, frames)
    occ = occupancy_ce(outputs["occupancy"], batch[keys.OCC][:, frames], mask, cfg.class_weights)
    terms = {"occ": occ.sum()}
    if outputs.get("flow") is not None:
        terms["flow"] = flow_l2(outputs["flow"], batch, mask).sum()
    total = sum(getattr(cfg, name) * value for name, value in terms.items())
    return total, terms
