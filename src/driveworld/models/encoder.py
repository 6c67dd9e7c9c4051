"""BEV representation model b_t ~ q(b_t | o_t) (supplementary Eq. 4): backbone -> neck -> view transform
-> BEV encoder (``models.bev_net``, optional).

This is the part of DriveWorld that pre-training produces for the downstream tasks (paper Sec. 3.5).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

from driveworld.models.bevformer import BEVFormerEncoder
from driveworld.models.view_transform import LiftSplatShoot, scale_intrinsics


class BEVEncoder(nn.Module):
    """Multi-camera images -> BEV features.

    Args:
        backbone: images (B * N, 3, H, W) -> list of multi-scale features.
        neck: that list -> (B * N, C, H / stride, W / stride), or a list of such levels at stride, 2 stride, ...
        view_transform: (B, N, C, h, w) features (LSS) or the list of levels (``BEVFormerEncoder``),
            intrinsics at the first level's scale, cam2ego -> (B, C, Y, X).
        stride: the neck's (first) output stride, used to scale the intrinsics.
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
    -> (B, C, Y, X). With a temporal view transform (``temporal``: BEVFormer's temporal self-attention) also
    prev_bev (B, C, Y, X), the previous frame's output, and cur2prev (B, 4, 4), current ego -> previous ego
    coordinates; both None (pre-training, a first frame) is BEVFormer's first-frame behaviour.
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

    @property
    def temporal(self) -> bool:
        """Whether forward reads the previous BEV (``prev_bev`` / ``cur2prev``)."""
        return getattr(self.view_transform, "temporal", False)

    def forward(self, images: torch.Tensor, intrinsics: torch.Tensor, cam2ego: torch.Tensor,
                prev_bev: torch.Tensor | None = None, cur2prev: torch.Tensor | None = None) -> torch.Tensor:
        if not self.temporal and (prev_bev is not None or cur2prev is not None):
            raise ValueError(f"{type(self.view_transform).__name__} has no temporal self-attention: prev_bev / "
                             "cur2prev need view_transform=bevformer")
        b, n = images.shape[:2]
        flat = images.flatten(0, 1)
        if self.checkpointing() and 0 < self.backbone_chunk < len(flat):
            groups = [checkpoint(self.backbone, part, use_reentrant=False) for part in flat.split(self.backbone_chunk)]
            levels = [torch.cat(level) for level in zip(*groups, strict=True)]
        else:
            levels = self.backbone(flat)
        feats = self.neck(levels)
        maps = [f.view(b, n, *f.shape[1:]) for f in (feats if isinstance(feats, list) else [feats])]
        k = scale_intrinsics(intrinsics, self.stride)
        if isinstance(self.view_transform, BEVFormerEncoder):
            bev = self.view_transform(maps, k, cam2ego, prev_bev, cur2prev, checkpointing=self.checkpointing())
        elif isinstance(self.view_transform, LiftSplatShoot) and self.checkpointing():
            bev = self.view_transform(maps[0], k, cam2ego, checkpointing=True)
        else:
            bev = self.view_transform(maps[0], k, cam2ego)
        return bev if self.bev_net is None else self.bev_net(bev)
