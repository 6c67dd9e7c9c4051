"""Image encoder backbone: ResNet-18/50/101 with optional deformable convolutions (paper Sec. 4.1).

DriveWorld pre-trains the image encoder that BEVFormer and UniAD fine-tune, so the module tree mirrors
torchvision's ResNet exactly (``conv1``, ``bn1``, ``layer{1..4}.{i}.conv{1,2,3}``, ``...downsample.{0,1}``)
and the state dict exports with a plain prefix strip. The classifier (``avgpool``, ``fc``) is dropped.

ResNet101-DCN follows BEVFormer: stages 3 and 4 replace each block's 3x3 ``conv2`` by a modulated
deformable convolution (DCNv2). Its offset/mask branch is ``conv2.conv_offset`` as in mmcv's
``ModulatedDeformConv2dPack``, zero-initialised so every block starts as a regular convolution whose response
is scaled by the initial mask sigmoid(0) = 0.5 (mmcv's convention, kept for weight compatibility).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import torch
from safetensors.torch import load_file
from torch import nn
from torchvision.models.resnet import BasicBlock, Bottleneck
from torchvision.ops import DeformConv2d

log = logging.getLogger(__name__)

# depth -> (block type, blocks per stage), as in torchvision.models.resnet{18,50,101}.
RESNET_SPECS: dict[int, tuple[type[BasicBlock] | type[Bottleneck], tuple[int, int, int, int]]] = {
    18: (BasicBlock, (2, 2, 2, 2)),
    34: (BasicBlock, (3, 4, 6, 3)),
    50: (Bottleneck, (3, 4, 6, 3)),
    101: (Bottleneck, (3, 4, 23, 3)),
}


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

    Input (B, 3, H, W); output a list of (B, C_i, H / s_i, W / s_i), one per ``out_stages`` entry.
    """

    def __init__(
        self,
        depth: int = 50,
        base_width: int = 64,
        dcn_stages: Sequence[int] = (),
        out_stages: Sequence[int] = (3, 4),
        norm_eval: bool = False,
    ) -> None:
        super().__init__()
        self.norm_eval = norm_eval
        if depth not in RESNET_SPECS:
            raise ValueError(f"ResNet depth must be one of {sorted(RESNET_SPECS)}, got {depth}")
        if not out_stages or any(s not in (1, 2, 3, 4) for s in (*out_stages, *dcn_stages)):
            raise ValueError(f"stages are numbered 1..4; got out_stages={out_stages}, "
                             f"dcn_stages={dcn_stages}")
        block, counts = RESNET_SPECS[depth]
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
                                       dcn=stage in dcn_stages)
            self.add_module(f"layer{stage}", layer)
            stage_channels.append(in_ch)
        self.out_channels = [stage_channels[s - 1] for s in self.out_stages]
        self.out_strides = [2 ** (s + 1) for s in self.out_stages]
        for name, m in self.named_modules():
            if isinstance(m, (nn.Conv2d, DeformConv2d)) and not name.endswith("conv_offset"):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        if norm_eval:
            for m in self.norms():
                m.requires_grad_(False)
            self.train(self.training)

    def norms(self) -> list[nn.BatchNorm2d]:
        return [m for m in self.modules() if isinstance(m, nn.BatchNorm2d)]

    def train(self, mode: bool = True) -> ResNetBackbone:
        super().train(mode)
        if self.norm_eval:  # after every model.train(): the frozen statistics must never be updated
            for m in self.norms():
                m.eval()
        return self

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        feats = []
        for stage in range(1, max(self.out_stages) + 1):
            x = getattr(self, f"layer{stage}")(x)
            if stage in self.out_stages:
                feats.append(x)
        return feats


def _make_stage(
    block: type[BasicBlock] | type[Bottleneck], in_ch: int, planes: int, count: int, stride: int, dcn: bool
) -> tuple[nn.Sequential, int]:
    out_ch = planes * block.expansion
    blocks = []
    for i in range(count):
        downsample = None
        if i == 0 and (stride != 1 or in_ch != out_ch):
            downsample = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride=stride, bias=False),
                                       nn.BatchNorm2d(out_ch))
        b = block(in_ch, planes, stride if i == 0 else 1, downsample)
        if dcn:
            conv = b.conv2
            b.conv2 = ModulatedDeformConv3x3(conv.in_channels, conv.out_channels, stride=conv.stride[0])
        blocks.append(b)
        in_ch = out_ch
    return nn.Sequential(*blocks), out_ch


def load_backbone_weights(backbone: ResNetBackbone, path: str | Path) -> None:
    """Load a torchvision-format ResNet state dict (``.safetensors``, else a ``torch.save`` file).

    The file is read without unpickling code (``weights_only=True``). ``fc.*`` keys are dropped; the only
    keys allowed to be missing are the DCN offset branches, which keep their zero init. Anything else that
    does not match raises, so a wrong depth or a differently named checkpoint is caught here.
    """
    path = Path(path)
    if path.suffix == ".safetensors":
        state = load_file(str(path))
    else:
        state = torch.load(path, map_location="cpu", weights_only=True)
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    result = backbone.load_state_dict(state, strict=False)
    missing = [k for k in result.missing_keys if ".conv_offset." not in k]
    if missing or result.unexpected_keys:
        raise ValueError(f"{path} is not a matching torchvision ResNet state dict: missing {missing[:5]}, "
                         f"unexpected {result.unexpected_keys[:5]}")
    log.info("loaded %d backbone tensors from %s (%d DCN offset tensors keep their zero init)",
             len(state), path, len(result.missing_keys))
