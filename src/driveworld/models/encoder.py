"""BEV representation model b_t ~ q(b_t | o_t) (supplementary Eq. 4): backbone -> neck -> view transform
-> BEV encoder (``models.bev_net``, optional).

This is the part of DriveWorld that pre-training produces for the downstream tasks (paper Sec. 3.5).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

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
            whole encoder. With a frozen-BatchNorm backbone (``norm_eval``) it also runs the backbone
            ``backbone_chunk`` images at a time, each group checkpointed whole: only the images and the
            backbone's outputs are kept, and backward recomputes one group's block inputs at a time (at the
            paper setting the block inputs of all 24 images are ~22 GB, one image's ~1 GB).
        backbone_chunk: images per group (0: 1 with ``norm_eval``, else no grouping). Grouping with trainable
            BatchNorm is refused, since each group would get its own batch statistics.

    forward: images (B, N, 3, H, W), intrinsics (B, N, 3, 3) for those images, cam2ego (B, N, 4, 4)
    -> (B, C, Y, X).
    """

    def __init__(self, backbone: nn.Module, neck: nn.Module, view_transform: nn.Module, stride: int,
                 activation_checkpointing: bool = False, bev_net: nn.Module | None = None,
                 backbone_chunk: int = 0) -> None:
        super().__init__()
        frozen = getattr(backbone, "norm_eval", False)
        if backbone_chunk < 0 or (backbone_chunk and not frozen):
            raise ValueError(f"backbone_chunk={backbone_chunk} needs a backbone with norm_eval=True (frozen "
                             "BatchNorm) and must be >= 0")
        self.backbone_chunk = backbone_chunk or (1 if frozen else 0)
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
        flat = images.flatten(0, 1)
        if self.checkpointing() and 0 < self.backbone_chunk < len(flat):
            groups = [checkpoint(self.backbone, part, use_reentrant=False) for part in flat.split(self.backbone_chunk)]
            levels = [torch.cat(level) for level in zip(*groups, strict=True)]
        else:
            levels = self.backbone(flat)
        feats = self.neck(levels)
        feats = feats.view(b, n, *feats.shape[1:])
        k = scale_intrinsics(intrinsics, self.stride)
        if isinstance(self.view_transform, LiftSplatShoot | SpatialCrossAttention) and self.checkpointing():
            bev = self.view_transform(feats, k, cam2ego, checkpointing=True)
        else:
            bev = self.view_transform(feats, k, cam2ego)
        return bev if self.bev_net is None else self.bev_net(bev)
