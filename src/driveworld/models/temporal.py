"""Temporal fine-tuning: the downstream model's BEV from the T observed frames, not the last one alone.

DriveWorld fine-tunes in the BEVFormer / UniAD frameworks (paper Sec. 3.5 "Fine-tuning on Downstream Tasks" and
Sec. 4.1 "Fine-tuning"), whose BEV at frame t sees the earlier frames; box velocities, motion and planning need
that input. Two ways, picked by the encoder:

* An encoder with temporal self-attention (``BEVEncoder.temporal`` True, the BEVFormer class):
  ``encoder(images, intrinsics, cam2ego, prev_bev=BEV_{t-1}, cur2prev=...)`` chains the frames, as BEVFormer does.
  The history is computed as BEVFormer's ``obtain_history_bev``: encoder in eval mode and under no_grad, then the
  last frame in the module's own mode with gradients. No fusion module.
* Any other encoder (LSS): BEVDet4D's fusion (Huang & Huang, "BEVDet4D: Exploit Temporal Cues in Multi-camera
  3D Object Detection", arXiv 2203.17054, 2022). Every frame is encoded alone; each previous frame's BEV is
  moved onto the current ego frame's grid by ego motion (BEVDet4D's ``shift_feature``, here
  ``heads.common.warp_bev``); [current, previous aligned ...] are concatenated along channels and reduced to C
  channels (``TemporalFusion``; BEVDet4D feeds the concatenation to its BEV encoder).

Gradients: as BEVDet4D (``prepare_bev_feat`` of the adjacent frames under no_grad unless ``pre_grad``), the
previous frames are computed without gradients and only the current frame's encoder pass is trained. This keeps
one frame's activations in memory and roughly one backward pass of compute per step whatever T is, which on CPU
is the difference between a usable and an unusable step time; the fusion module still learns what to read from
the (fixed-this-step) past. They run in the encoder's own mode, as in BEVDet4D, so their normalisation is the
current frame's (BEVFormer's eval-mode history is for its recurrent chain, where the history feeds attention).
With tracking, every observed frame is a current frame for its own boxes, so all T
frames run with gradients once, and each frame's previous-frame inputs are detached: the same gradients as
without tracking.

Causality: the BEV of frame t uses frames max(0, t - history) .. t only. Where fewer than ``history`` previous
frames exist (the start of a clip, a tracking frame near it), the oldest available frame is repeated, aligned
by its own pose, as ``drive.policies.FineTunedPolicy`` repeats the first frame of its buffer and as BEVDet4D uses
the key frame when a scene has no earlier sweep.

Shapes: images (B, T, N, 3, H, W), intrinsics (B, T, N, 3, 3), cam2ego (B, T, N, 4, 4), ego2global
(B, >= T, 4, 4); BEVs (B, C, Y, X); ``encode`` returns (B, F, C, Y, X), F = T with tracking, else 1.
"""

from __future__ import annotations

import torch
from torch import nn

from driveworld import keys
from driveworld.models.heads.common import conv_block, relative_poses, warp_bev
from driveworld.models.view_transform import BEVGrid


class TemporalFusion(nn.Module):
    """BEVDet4D-style fusion of the current BEV with ``history`` previous BEVs already aligned to it.

    forward: current (B, C, Y, X), previous (B, K, C, Y, X) (K = history, newest first) -> (B, C, Y, X)
    = current + out(mix(cat[current, previous...])), mix a 3x3 conv + GroupNorm + ReLU over the (K + 1) C channels
    (a 3x3 window, so a cell compares its neighbours across frames: what a velocity is read from) and out a 1x1
    conv to C channels. ``out`` starts at zero (the "zero convolution" of a residual branch), so at initialisation
    the fused BEV is the current frame's BEV exactly and nothing from the past: a pre-trained encoder's features
    reach the heads unchanged at step 0 and the temporal input is learned from there. The module is
    downstream-only (``load_pretrained`` never fills it) and, for the same reason, a fine-tuned checkpoint saved
    without it behaves as the single-frame model it was.
    """

    def __init__(self, channels: int, history: int) -> None:
        super().__init__()
        if history < 1:
            raise ValueError(f"TemporalFusion needs history >= 1 previous frames, got {history}")
        self.history = history
        self.mix = conv_block((history + 1) * channels, channels)
        self.out = nn.Conv2d(channels, channels, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, current: torch.Tensor, previous: torch.Tensor) -> torch.Tensor:
        if previous.shape[1] != self.history:
            raise ValueError(f"expected {self.history} previous BEVs, got {previous.shape[1]}")
        return current + self.out(self.mix(torch.cat([current, previous.flatten(1, 2)], 1)))


def window(t: int, history: int) -> list[int]:
    """The previous frames frame t reads, newest first: t-1, ..., t-history, clamped at frame 0 (repeated)."""
    return [max(t - j, 0) for j in range(1, history + 1)]


def align(bev: torch.Tensor, ego2global: torch.Tensor, src: int, dst: int, grid: BEVGrid) -> torch.Tensor:
    """BEV (B, C, Y, X) of frame ``src`` on frame ``dst``'s ego grid; ego2global (B, F, 4, 4) of the clip."""
    if src == dst:
        return bev
    dst2src = relative_poses(ego2global, src)[:, dst]  # inv(E_src) @ E_dst: dst ego -> src ego
    return warp_bev(bev, dst2src.to(bev.device), grid)


def _frames(batch: dict, frames: list[int]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The encoder inputs of ``frames``, flattened to (B * len(frames), N, ...)."""
    return tuple(batch[k][:, frames].flatten(0, 1) for k in (keys.IMAGES, keys.INTRINSICS, keys.CAM2EGO))


def encode_single(encoder: nn.Module, batch: dict, frames: list[int]) -> torch.Tensor:
    """Each of ``frames`` encoded on its own: (B, len(frames), C, Y, X); a frozen encoder's cached BEVs
    (``keys.BEV``, the probe's) where the batch has them."""
    if keys.BEV in batch:
        return batch[keys.BEV][:, frames]
    b = batch[keys.IMAGES].shape[0]
    bev = encoder(*_frames(batch, frames))
    return bev.view(b, len(frames), *bev.shape[1:])


def encode_fused(encoder: nn.Module, fusion: TemporalFusion, batch: dict, grid: BEVGrid,
                 tracking: bool) -> torch.Tensor:
    """BEVDet4D path: (B, T, C, Y, X) with tracking (frame t fused from frames <= t), else (B, 1, C, Y, X)."""
    t_obs, k = batch[keys.IMAGES].shape[1], fusion.history
    poses = batch[keys.EGO2GLOBAL]
    if tracking:
        raw = encode_single(encoder, batch, list(range(t_obs)))  # every frame is some loss's current frame
        outs = [fusion(raw[:, t], torch.stack([align(raw[:, s].detach(), poses, s, t, grid)
                                               for s in window(t, k)], 1)) for t in range(t_obs)]
        return torch.stack(outs, 1)
    last = t_obs - 1
    previous = sorted(set(window(last, k)))
    current = encode_single(encoder, batch, [last])[:, 0]
    with torch.no_grad():  # BEVDet4D's adjacent frames: no gradients (see the module docstring)
        past = dict(zip(previous, encode_single(encoder, batch, previous).unbind(1), strict=True))
    aligned = torch.stack([align(past[s], poses, s, last, grid) for s in window(last, k)], 1)
    return fusion(current, aligned)[:, None]


def _chain_step(encoder: nn.Module, batch: dict, t: int, prev: torch.Tensor | None,
                prev_t: int | None) -> torch.Tensor:
    """BEV of frame t given the previous frame's BEV (or None at the start of the chain)."""
    images, intrinsics, cam2ego = (batch[k][:, t] for k in (keys.IMAGES, keys.INTRINSICS, keys.CAM2EGO))
    if prev is None:
        return encoder(images, intrinsics, cam2ego)
    cur2prev = relative_poses(batch[keys.EGO2GLOBAL], prev_t)[:, t].to(images.device)
    return encoder(images, intrinsics, cam2ego, prev_bev=prev, cur2prev=cur2prev)


def encode_chained(encoder: nn.Module, batch: dict, history: int, tracking: bool) -> torch.Tensor:
    """BEVFormer path: BEV_t = encoder(frame t, prev_bev=BEV_{t-1}, cur2prev=inv(E_{t-1}) @ E_t).

    Without tracking the chain runs over frames T-1-history .. T-1 (clamped at 0); the history in eval mode under
    no_grad (BEVFormer's ``obtain_history_bev``), the last frame in the encoder's mode with gradients. With
    tracking the chain covers every observed frame in the encoder's mode, each with gradients for its own boxes,
    the previous BEV detached. Returns (B, T, C, Y, X) with tracking, else (B, 1, C, Y, X).
    """
    t_obs = batch[keys.IMAGES].shape[1]
    if tracking:
        outs: list[torch.Tensor] = []
        for t in range(t_obs):
            prev = outs[-1].detach() if outs else None
            outs.append(_chain_step(encoder, batch, t, prev, t - 1))
        return torch.stack(outs, 1)
    last, start = t_obs - 1, max(t_obs - 1 - history, 0)
    prev = None
    if start < last:
        was_training = encoder.training
        encoder.eval()
        try:
            with torch.no_grad():
                for t in range(start, last):
                    prev = _chain_step(encoder, batch, t, prev, t - 1)
        finally:
            encoder.train(was_training)
    return _chain_step(encoder, batch, last, prev, last - 1)[:, None]
