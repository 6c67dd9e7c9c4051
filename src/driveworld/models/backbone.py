"""Image encoder backbone: ResNet-18/50/101 with optional deformable convolutions (paper Sec. 4.1).

DriveWorld pre-trains the image encoder that BEVFormer and UniAD fine-tune, so the module tree mirrors
torchvision's ResNet exactly (``conv1``, ``bn1``, ``layer{1..4}.{i}.conv{1,2,3}``, ``...downsample.{0,1}``)
and the state dict exports with a plain prefix strip. The classifier (``avgpool``, ``fc``) is dropped.

ResNet101-DCN follows BEVFormer: stages 3 and 4 replace each block's 3x3 ``conv2`` by a modulated
deformable convolution (DCNv2). Its offset/mask branch is ``conv2.conv_offset`` as in mmcv's
``ModulatedDeformConv2dPack``, zero-initialised so every block starts as a regular convolution whose response
is scaled by the initial mask sigmoid(0) = 0.5 (mmcv's convention, kept for weight compatibility).

``style`` follows mmdet's ResNet: "pytorch" puts a bottleneck's stride on the 3x3 ``conv2`` (torchvision),
"caffe" on the 1x1 ``conv1`` (the FCOS3D R101-DCN that BEVFormer and UniAD start from). The style also says
which input the weights expect; the data pipeline always yields RGB images normalised with ImageNet's mean and
std (``keys.IMAGE_MEAN`` / ``IMAGE_STD``), and a caffe-style backbone turns them into BGR 0-255 minus
``CAFFE_MEAN`` (std 1), BEVFormer's ``img_norm_cfg``, before its stem. ``frozen_stages`` is mmdet's too.
Checkpoint layouts in and out (torchvision, mmdet / mmdet3d) live in ``models.weights``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import torch
from torch import nn
from torchvision.models.resnet import BasicBlock, Bottleneck
from torchvision.ops import DeformConv2d

from driveworld.keys import IMAGE_MEAN, IMAGE_STD

# depth -> (block type, blocks per stage), as in torchvision.models.resnet{18,50,101}.
RESNET_SPECS: dict[int, tuple[type[BasicBlock] | type[Bottleneck], tuple[int, int, int, int]]] = {
    18: (BasicBlock, (2, 2, 2, 2)),
    34: (BasicBlock, (3, 4, 6, 3)),
    50: (Bottleneck, (3, 4, 6, 3)),
    101: (Bottleneck, (3, 4, 23, 3)),
}
STYLES = ("pytorch", "caffe")
CAFFE_MEAN = (103.530, 116.280, 123.675)  # BGR, 0-255, std 1 (BEVFormer / UniAD img_norm_cfg)


class ModulatedDeformConv3x3(DeformConv2d):
    """DCNv2 3x3 convolution whose offsets and masks come from a zero-initialised 3x3 conv.

    (B, C_in, H, W) -> (B, C_out, H / stride, W / stride). Parameters: ``weight`` (no bias, the block's BN
    follows) and ``conv_offset`` predicting 2 * 9 offsets and 9 mask logits per output pixel.
    """

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1, dilation: int = 1) -> None:
        super().__init__(in_channels, out_channels, 3, stride=stride, padding=dilation, dilation=dilation,
                         bias=False)
        self.conv_offset = nn.Conv2d(in_channels, 27, 3, stride=stride, padding=dilation, dilation=dilation)
        nn.init.zeros_(self.conv_offset.weight)
        nn.init.zeros_(self.conv_offset.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        o1, o2, mask = self.conv_offset(x).chunk(3, dim=1)
        return super().forward(x, torch.cat([o1, o2], dim=1), mask.sigmoid())


class ResNetBackbone(nn.Module):
    """Multi-scale ResNet features.

    Args:
        depth: 18, 34, 50 or 101.
        base_width: channels of the stem and stage 1 (64 in every torchvision model; smaller values give
            the tiny test presets, whose weights cannot be loaded from torchvision files).
        dcn_stages: stages (1..4) whose blocks use ``ModulatedDeformConv3x3`` for ``conv2``.
        out_stages: stages whose outputs ``forward`` returns, strides 4, 8, 16, 32 for stages 1..4.
        norm_eval: freeze every BatchNorm, as BEVFormer / UniAD configure the ResNet101-DCN they fine-tune
            (``norm_cfg=dict(type='BN2d', requires_grad=False), norm_eval=True``): the layers stay in eval mode
            (running statistics from the loaded weights, never updated) and their affine parameters get no
            gradient. Each image is then normalised independently of the others in its batch, which is what
            lets ``BEVEncoder`` run the backbone a few images at a time under checkpointing with unchanged math.
        style: "pytorch" or "caffe": where a bottleneck's stride sits, and the input normalisation its weights
            expect (see the module docstring); BasicBlock networks (18, 34) differ only in the latter.
        frozen_stages: mmdet's: -1 trains everything, 0 freezes the stem, k the stem and stages 1..k (no
            gradient, eval mode through ``train()``); BEVFormer / UniAD use 1.

    Input (B, 3, H, W) ImageNet-normalised RGB; output a list of (B, C_i, H / s_i, W / s_i), one per
    ``out_stages`` entry.
    """

    def __init__(
        self,
        depth: int = 50,
        base_width: int = 64,
        dcn_stages: Sequence[int] = (),
        out_stages: Sequence[int] = (3, 4),
        norm_eval: bool = False,
        style: Literal["pytorch", "caffe"] = "pytorch",
        frozen_stages: int = -1,
    ) -> None:
        super().__init__()
        self.norm_eval = norm_eval
        if depth not in RESNET_SPECS:
            raise ValueError(f"ResNet depth must be one of {sorted(RESNET_SPECS)}, got {depth}")
        if not out_stages or any(s not in (1, 2, 3, 4) for s in (*out_stages, *dcn_stages)):
            raise ValueError(f"stages are numbered 1..4; got out_stages={out_stages}, "
                             f"dcn_stages={dcn_stages}")
        if style not in STYLES or not -1 <= frozen_stages <= 4:
            raise ValueError(f"style must be one of {STYLES} and frozen_stages in -1..4; got {style!r}, "
                             f"{frozen_stages}")
        block, counts = RESNET_SPECS[depth]
        self.depth, self.base_width, self.style, self.frozen_stages = depth, base_width, style, frozen_stages
        self.dcn_stages = tuple(sorted(dcn_stages))
        self.out_stages = tuple(sorted(out_stages))
        self.conv1 = nn.Conv2d(3, base_width, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(base_width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        in_ch = base_width
        stage_channels = []
        for stage, count in enumerate(counts, start=1):
            planes = base_width * 2 ** (stage - 1)
            layer, in_ch = _make_stage(block, in_ch, planes, count, stride=1 if stage == 1 else 2,
                                       dcn=stage in dcn_stages, caffe=style == "caffe")
            self.add_module(f"layer{stage}", layer)
            stage_channels.append(in_ch)
        # Activations in channels-last (NHWC) layout: a CPU ResNet-18 forward + backward at the cpu preset's shapes
        # is about 1.25x faster in it, to float rounding the same values. The weights stay contiguous, so state
        # dicts, checkpoints and exports keep their layout (safetensors refuses non-contiguous tensors) and the
        # weight gradients stay contiguous too (what DDP's buckets expect).
        self.channels_last = True
        self.out_channels = [stage_channels[s - 1] for s in self.out_stages]
        self.out_strides = [2 ** (s + 1) for s in self.out_stages]
        for name, m in self.named_modules():
            if isinstance(m, (nn.Conv2d, DeformConv2d)) and not name.endswith("conv_offset"):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        # ImageNet-normalised RGB -> caffe BGR 0-255 minus CAFFE_MEAN: x_bgr * scale + shift, channel-wise.
        # Not persistent: the state dict stays the plain ResNet's.
        if style == "caffe":
            mean, std = torch.tensor(IMAGE_MEAN).flip(0), torch.tensor(IMAGE_STD).flip(0)
            self.register_buffer("input_scale", (255.0 * std).view(3, 1, 1), persistent=False)
            self.register_buffer("input_shift", (255.0 * mean - torch.tensor(CAFFE_MEAN)).view(3, 1, 1),
                                 persistent=False)
        for m in self.frozen_modules() + (self.norms() if norm_eval else []):
            m.requires_grad_(False)
        self.train(self.training)

    def frozen_modules(self) -> list[nn.Module]:
        """mmdet's ``frozen_stages``: -1 none, 0 the stem (``conv1``, ``bn1``), k the stem and stages 1..k."""
        if self.frozen_stages < 0:
            return []
        return [self.conv1, self.bn1, *(getattr(self, f"layer{s}") for s in range(1, self.frozen_stages + 1))]

    def norms(self) -> list[nn.BatchNorm2d]:
        return [m for m in self.modules() if isinstance(m, nn.BatchNorm2d)]

    def train(self, mode: bool = True) -> ResNetBackbone:
        super().train(mode)
        # after every model.train(): frozen stages and frozen statistics must never be updated
        for m in self.frozen_modules() + (self.norms() if self.norm_eval else []):
            m.eval()
        return self

    def normalise_input(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) ImageNet-normalised RGB -> the input the style's weights expect (identity for pytorch)."""
        if self.style == "pytorch":
            return x
        return torch.addcmul(self.input_shift.to(x.dtype), x.flip(1), self.input_scale.to(x.dtype))

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.normalise_input(x)
        if self.channels_last:  # NHWC activations: oneDNN's convolutions run faster on them (docs/benchmarks.md)
            x = x.contiguous(memory_format=torch.channels_last)
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        feats = []
        for stage in range(1, max(self.out_stages) + 1):
            x = getattr(self, f"layer{stage}")(x)
            if stage in self.out_stages:
                feats.append(x)
        return feats


def _make_stage(
    block: type[BasicBlock] | type[Bottleneck], in_ch: int, planes: int, count: int, stride: int, dcn: bool,
    caffe: bool = False,
) -> tuple[nn.Sequential, int]:
    out_ch = planes * block.expansion
    blocks = []
    for i in range(count):
        downsample = None
        s = stride if i == 0 else 1
        if i == 0 and (stride != 1 or in_ch != out_ch):
            downsample = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride=stride, bias=False),
                                       nn.BatchNorm2d(out_ch))
        b = block(in_ch, planes, s, downsample)
        if caffe and block is Bottleneck:  # the stride moves from the 3x3 to the 1x1 (same parameter shapes)
            b.conv1.stride, b.conv2.stride = (s, s), (1, 1)
        if dcn:
            conv = b.conv2
            b.conv2 = ModulatedDeformConv3x3(conv.in_channels, conv.out_channels, stride=conv.stride[0])
        blocks.append(b)
        in_ch = out_ch
    return nn.Sequential(*blocks), out_ch


def load_backbone_weights(backbone: ResNetBackbone, path: str | Path) -> None:
    """Load a torchvision or mmdet / mmdet3d ResNet checkpoint into ``backbone`` (``models.weights.load_backbone``:
    the layouts, the checks and the loading log)."""
    from driveworld.models.weights import load_backbone  # models.weights builds on this module

    load_backbone(backbone, path)
