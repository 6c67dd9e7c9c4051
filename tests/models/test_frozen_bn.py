"""Frozen BatchNorm (``encoder.norm_eval``, BEVFormer's setting) and the backbone run in checkpointed groups of
images that it makes exact (``encoder.backbone_chunk``)."""

import dataclasses

import pytest
import torch
from torch import nn

from driveworld.models.backbone import ResNetBackbone
from driveworld.models.build import EncoderConfig, build_encoder, preset
from driveworld.models.encoder import BEVEncoder
from driveworld.train.loop import checkpoint_backbone_blocks

from .conftest import camera_rig


def test_norm_eval_keeps_batchnorm_frozen_through_train_mode():
    net = ResNetBackbone(18, base_width=8, norm_eval=True, out_stages=(3, 4)).train()
    norms = net.norms()
    assert norms and all(not m.training for m in norms) and net.training
    assert all(not p.requires_grad for m in norms for p in m.parameters())
    before = [m.running_mean.clone() for m in norms]
    out = net(torch.randn(2, 3, 64, 96) * 3 + 1)
    sum(o.sum() for o in out).backward()
    assert all(torch.equal(b, m.running_mean) for b, m in zip(before, norms, strict=True))
    convs = [m for m in net.modules() if isinstance(m, nn.Conv2d)]
    assert all(c.weight.grad is not None and c.weight.grad.abs().sum() > 0 for c in convs)
    # each image is normalised on its own: the batch's features are the per-image features
    x = torch.randn(3, 3, 64, 96)
    torch.testing.assert_close(net(x)[1], torch.cat([net(x[i:i + 1])[1] for i in range(3)]))
    trainable = ResNetBackbone(18, base_width=8).train()
    assert all(m.training for m in trainable.norms())


def _encoder(chunk: int = 0, norm_eval: bool = True, view_transform: str = "bevformer") -> BEVEncoder:
    cfg = preset("debug")
    enc = dataclasses.replace(cfg.encoder, norm_eval=norm_eval, backbone_chunk=chunk, view_transform=view_transform)
    torch.manual_seed(0)
    return build_encoder(enc, cfg.grid, cfg.num_cameras)


def _inputs(n: int = 2, b: int = 2) -> tuple[torch.Tensor, ...]:
    h, w = preset("debug").image_size
    k, cam2ego = camera_rig(n, h, w)
    torch.manual_seed(1)
    return torch.randn(b, n, 3, h, w), k.expand(b, n, 3, 3), cam2ego.expand(b, n, 4, 4)


def _saved_bytes(fn) -> tuple[torch.Tensor, int]:
    """Output of ``fn()`` and the bytes autograd keeps for its backward (inputs included)."""
    total = 0

    def pack(t: torch.Tensor) -> torch.Tensor:
        nonlocal total
        total += t.numel() * t.element_size()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = fn()
    return out, total


@pytest.mark.parametrize("view_transform", ["lss", "bevformer"])
@pytest.mark.parametrize("chunk", [0, 1, 3])
def test_grouped_backbone_changes_memory_not_the_math(view_transform, chunk):
    plain, grouped = _encoder(chunk, view_transform=view_transform), _encoder(chunk, view_transform=view_transform)
    grouped.load_state_dict(plain.state_dict())
    checkpoint_backbone_blocks(grouped)
    assert grouped.checkpointing() and grouped.backbone_chunk == (chunk or 1)
    calls = []
    grouped.backbone.register_forward_pre_hook(lambda module, args: calls.append(len(args[0])))
    images, k, cam2ego = _inputs()
    out_plain, out_grouped = plain(images, k, cam2ego), grouped(images, k, cam2ego)
    # equal up to float summation order (oneDNN picks its conv kernels by batch size): ~1e-5 of values ~1
    torch.testing.assert_close(out_grouped, out_plain, rtol=1e-4, atol=1e-4)
    group = chunk or 1
    assert calls == [min(group, 4 - i) for i in range(0, 4, group)]  # 2 x 2 images, a group at a time
    weight = torch.randn_like(out_plain)
    (out_plain * weight).sum().backward()
    (out_grouped * weight).sum().backward()
    assert len(calls) == 2 * len(range(0, 4, group))  # each group recomputed once in backward
    for (name, p), q in zip(plain.named_parameters(), grouped.parameters(), strict=True):
        if p.requires_grad:
            torch.testing.assert_close(q.grad, p.grad, rtol=1e-3, atol=1e-4 * p.grad.abs().max().item(), msg=name)


def test_grouping_keeps_less_for_backward_than_block_checkpointing_alone():
    blocks_only, grouped = _encoder(norm_eval=True), _encoder(norm_eval=True)
    checkpoint_backbone_blocks(blocks_only)
    checkpoint_backbone_blocks(grouped)
    blocks_only.backbone_chunk = 0  # block checkpointing without groups, as before backbone_chunk
    images, k, cam2ego = _inputs()
    _, kept_blocks = _saved_bytes(lambda: blocks_only(images, k, cam2ego))
    _, kept_grouped = _saved_bytes(lambda: grouped(images, k, cam2ego))
    # blocks alone keep every block's input for all 4 images; groups keep the images and the backbone's outputs
    stem_output = 4 * grouped.backbone.conv1.out_channels * (images.shape[-2] // 4) * (images.shape[-1] // 4) * 4
    assert kept_blocks - kept_grouped > stem_output


def test_trainable_batchnorm_never_runs_in_groups():
    encoder = _encoder(norm_eval=False)
    checkpoint_backbone_blocks(encoder)
    assert encoder.backbone_chunk == 0
    calls = []
    encoder.backbone.register_forward_pre_hook(lambda module, args: calls.append(len(args[0])))
    encoder(*_inputs())
    assert calls == [4]  # all images at once: one set of batch statistics
    with pytest.raises(ValueError, match="backbone_chunk=2 needs a backbone with norm_eval=True"):
        BEVEncoder(ResNetBackbone(18, base_width=8), nn.Identity(), nn.Identity(), 16, backbone_chunk=2)
    cfg = preset("debug")
    with pytest.raises(ValueError, match="encoder.backbone_chunk=2 must be >= 0 and needs encoder.norm_eval=true"):
        dataclasses.replace(cfg, encoder=EncoderConfig(backbone_chunk=2))


def test_the_paper_preset_freezes_batchnorm_as_bevformer():
    assert preset("paper").encoder.norm_eval and not preset("cpu").encoder.norm_eval
