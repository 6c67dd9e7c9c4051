"""BEV representation model b_t ~ q(b_t | o_t) (supplementary Eq. 4): backbone -> neck -> view transform
-> BEV encoder (``models.bev_net``, optional).

This is the part of DriveWorld that pre-training produces for the downstream tasks (paper Sec. 3.5).
"""

from __future__ import annotations

import torch
from torch import nn

from driveworld.models.view_transform import LiftSplatShoot, SpatialCrossAttention, scale_intrinsics


class BEVEncoder(nn.Module):
    """Multi-camera images -> BEV features.

    Args:
        backbone: images (B * N, 3, H, W) -> list of multi-scale features.
        neck: that list -> (B * N, C, H / stride, W / stride).
        view_transform: (B, N, C, h, w) features, feature-scale intrinsics, cam2ego -> (B, C, Y, X).
        stride: the neck's output stride, used to scale the intrinsics.
        bev_net: (B, C, Y, X) -> (B, C, Y, X) after the view transform, or None.
        activation_checkpointing: recompute the view transform in backward (LSS: depth net and pooling;
            BEVFormer: sampled one camera map at a time). ``train.activation_checkpointing`` turns it on together
            with the backbone's blocks (``train.loop.checkpoint_backbone_blocks``), so one switch covers the
            whole encoder.

    forward: images (B, N, 3, H, W), intrinsics (B, N, 3, 3) for those images, cam2ego (B, N, 4, 4)
    -> (B, C, Y, X).
    """

    def __init__(self, backbone: nn.Module, neck: nn.Module, view_transform: nn.Module, stride: int,
                 activation_checkpointing: bool = False, bev_net: nn.Module | None = None) -> None:
        super().__init__()
        self.backbone = backbone
        self.neck = neck
        self.view_transform = view_transform
        self.bev_net = bev_net
        self.stride = stride
        self.activation_checkpointing = activation_checkpointing

    def checkpointing(self) -> bool:
        """Whether this forward checkpoints the view transform (only while training)."""
        return self.training and self.activation_checkpointing

    def forward(self, images: torch.Tensor, intrinsics: torch.Tensor, cam2ego: torch.Tensor) -> torch.Tensor:
        b, n = images.shape[:2]
        feats = self.neck(self.backbone(images.flatten(0, 1)))
        feats = feats.view(b, n, *feats.shape[1:])
        k = scale_intrinsics(intrinsics, self.stride)
        if isinstance(self.view_transform, LiftSplatShoot | SpatialCrossAttention) and self.checkpointing():
            bev = self.view_transform(feats, k, cam2ego, checkpointing=True)
        else:
            bev = self.view_transform(feats, k, cam2ego)
        return bev if self.bev_net is None else self.bev_net(bev)
