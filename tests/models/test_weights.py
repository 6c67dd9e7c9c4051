"""Backbone checkpoints in and out (``models.weights``): torchvision and mmdet / mmdet3d layouts, caffe style,
frozen stages, the backbone lr multiplier, the frozen-BN-over-random-weights error and export-encoder's formats
round-tripping through ``finetune --init``.

The mmdet key list is written here by hand from mmdet's ``ResNet`` / ``Bottleneck`` (``conv{1,2,3}``,
``bn{1,2,3}``, ``downsample.{0,1}``, stem ``conv1`` / ``bn1``, stride on the 1x1 conv in caffe style) and mmcv's
``ModulatedDeformConv2dPack`` (``weight`` without bias, ``conv_offset`` a biased conv with 3 x 3 x 3 outputs),
independently of our exporter.
"""

import argparse
import dataclasses
import json
import logging

import pytest
import torch
import torchvision
from safetensors.torch import load_file, save_file

from driveworld.config import ConfigError, apply_overrides, run_preset, to_yaml
from driveworld.keys import IMAGE_MEAN, IMAGE_STD
from driveworld.models.backbone import CAFFE_MEAN, ResNetBackbone, load_backbone_weights
from driveworld.models.bevformer import BEVFormerEncoder
from driveworld.models.build import build_world_model, preset
from driveworld.models.downstream import DownstreamConfig, build_downstream, load_pretrained
from driveworld.models.weights import bevformer_from_mmdet, check_initialisation, mmdet_checkpoint
from driveworld.pretrain import export_encoder
from driveworld.pretrain import main as pretrain_main
from driveworld.train.checkpoint import CheckpointError, save_checkpoint
from driveworld.train.optim import build_optimizer, build_scheduler, parameter_groups

BLOCKS = {50: (3, 4, 6, 3), 101: (3, 4, 23, 3)}
BN = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")


def mmdet_resnet_keys(depth: int, width: int = 64, dcn: tuple[bool, ...] = (False, False, True, True)) -> dict:
    """name -> shape of mmdet's bottleneck ResNet with mmcv DCNv2 (``stage_with_dcn``), by hand."""
    keys: dict[str, tuple[int, ...]] = {"conv1.weight": (width, 3, 7, 7)}

    def bn(name: str, c: int) -> None:
        keys.update({f"{name}.{p}": (() if p == "num_batches_tracked" else (c,)) for p in BN})

    bn("bn1", width)
    inplanes = width
    for s, count in enumerate(BLOCKS[depth]):
        planes = width * 2 ** s
        for i in range(count):
            b = f"layer{s + 1}.{i}"
            keys[f"{b}.conv1.weight"] = (planes, inplanes, 1, 1)
            keys[f"{b}.conv2.weight"] = (planes, planes, 3, 3)
            if dcn[s]:
                keys[f"{b}.conv2.conv_offset.weight"] = (27, planes, 3, 3)  # deform_groups 1 x 3 x 3 x 3
                keys[f"{b}.conv2.conv_offset.bias"] = (27,)
            keys[f"{b}.conv3.weight"] = (planes * 4, planes, 1, 1)
            for j, c in ((1, planes), (2, planes), (3, planes * 4)):
                bn(f"{b}.bn{j}", c)
            if i == 0:
                keys[f"{b}.downsample.0.weight"] = (planes * 4, inplanes, 1, 1)
                bn(f"{b}.downsample.1", planes * 4)
            inplanes = planes * 4
    return keys


def random_state(shapes: dict, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {k: (torch.tensor(7) if not s else torch.rand(s, generator=g) + 0.5) for k, s in shapes.items()}


def test_mmdet_export_has_the_key_list_of_bevformer_r101_dcn():
    expected = mmdet_resnet_keys(101)
    # stem 6 + 33 bottlenecks x (3 convs + 3 BN x 5) + 4 downsamples x 6 + 26 DCN blocks x 2 offset tensors
    assert len(expected) == 6 + 33 * 18 + 4 * 6 + 26 * 2
    net = ResNetBackbone(101, dcn_stages=(3, 4), style="caffe", out_stages=(2, 3, 4))
    ckpt, config = mmdet_checkpoint(net.state_dict(), "caffe", {"source": "test"})
    got = {k: tuple(v.shape) for k, v in ckpt["state_dict"].items()}
    assert got == {f"img_backbone.{k}": s for k, s in expected.items()}
    assert "style='caffe'" in config and "stage_with_dcn=(False, False, True, True)" in config
    assert net.layer3[0].conv1.stride == (2, 2) and net.layer3[0].conv2.stride == (1, 1)  # caffe


@pytest.mark.parametrize("prefix", ["img_backbone.", "backbone."])
def test_reads_mmdet_checkpoints(tmp_path, caplog, prefix):
    shapes = mmdet_resnet_keys(50, width=16)
    state = random_state(shapes)
    file = {prefix + k: v for k, v in state.items()}
    if prefix == "backbone.":  # mmcv's pre-2020 offset name, renamed on load as mmcv does
        file = {k.replace(".conv2.conv_offset.", ".conv2_offset."): v for k, v in file.items()}
    file["img_neck.fpn_convs.0.conv.weight"] = torch.zeros(8, 8, 3, 3)  # other modules: not used
    path = tmp_path / "fcos3d.pth"
    torch.save({"state_dict": file, "meta": {"config": "model = dict(img_backbone=dict(style='caffe'))"}}, path)
    net = ResNetBackbone(50, 16, dcn_stages=(3, 4), style="caffe")
    with caplog.at_level(logging.INFO, logger="driveworld.models.weights"):
        load_backbone_weights(net, path)
    own = net.state_dict()
    assert set(own) == set(shapes)
    assert all(torch.equal(own[k], v) for k, v in state.items())
    assert f"loaded {len(shapes)} tensors" in caplog.text and "missing 0" in caplog.text
    assert "not used 1 tensors of the file: img_neck" in caplog.text
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]  # the file's style is the backbone's
    pytorch = ResNetBackbone(50, 16, dcn_stages=(3, 4))
    with caplog.at_level(logging.WARNING, logger="driveworld.models.weights"):
        load_backbone_weights(pytorch, path)
    assert "model.encoder.style=caffe" in caplog.text  # the file's config says caffe


def test_torchvision_file_into_a_dcn_backbone_and_mismatches(tmp_path, caplog):
    reference = torchvision.models.resnet18()
    path = tmp_path / "r18.pth"
    torch.save(reference.state_dict(), path)
    net = ResNetBackbone(18, dcn_stages=(3, 4), out_stages=(2, 3, 4))
    with caplog.at_level(logging.INFO, logger="driveworld.models.weights"):
        load_backbone_weights(net, path)
    assert torch.equal(net.layer4[1].conv2.weight, reference.layer4[1].conv2.weight)
    assert all(not m.conv2.conv_offset.weight.any() for m in (*net.layer3, *net.layer4))
    assert "missing 8" in caplog.text and "regular convolution" in caplog.text
    dcn_file = tmp_path / "dcn.safetensors"
    save_file(net.state_dict(), str(dcn_file))
    with pytest.raises(ConfigError, match="dcn=true"):
        load_backbone_weights(ResNetBackbone(18), dcn_file)
    with pytest.raises(ConfigError, match="not a ResNet-34"):
        load_backbone_weights(ResNetBackbone(34), path)
    pickled = tmp_path / "pickled.pth"
    torch.save({"args": argparse.Namespace(lr=1)}, pickled)
    with pytest.raises(ConfigError, match="weights_only"):
        load_backbone_weights(net, pickled)


def test_caffe_style_moves_the_stride_and_the_input_normalisation():
    caffe, pytorch = ResNetBackbone(50, 8, style="caffe"), ResNetBackbone(50, 8)
    for stage in (caffe.layer2, caffe.layer3, caffe.layer4):
        assert stage[0].conv1.stride == (2, 2) and stage[0].conv2.stride == (1, 1)
    assert pytorch.layer2[0].conv1.stride == (1, 1) and pytorch.layer2[0].conv2.stride == (2, 2)
    assert set(caffe.state_dict()) == set(pytorch.state_dict())  # not persistent: the input buffers
    pixels = torch.rand(2, 3, 8, 8)  # RGB in [0, 1]
    x = (pixels - torch.tensor(IMAGE_MEAN).view(3, 1, 1)) / torch.tensor(IMAGE_STD).view(3, 1, 1)
    bgr = 255 * pixels.flip(1) - torch.tensor(CAFFE_MEAN).view(3, 1, 1)
    torch.testing.assert_close(caffe.normalise_input(x), bgr, atol=1e-3, rtol=1e-5)
    assert torch.equal(pytorch.normalise_input(x), x)
    dcn = ResNetBackbone(50, 8, dcn_stages=(3, 4), style="caffe")
    assert dcn.layer3[0].conv2.stride == (1, 1) and dcn.layer3[0].conv2.conv_offset.stride == (1, 1)
    assert [f.shape for f in dcn(torch.randn(1, 3, 64, 64))] == [f.shape for f in pytorch(torch.randn(1, 3, 64, 64))]


def test_frozen_stages_follow_mmdet():
    net = ResNetBackbone(18, 8, frozen_stages=1, out_stages=(2, 3, 4)).train()
    frozen = [net.conv1, net.bn1, net.layer1]
    assert all(not p.requires_grad for m in frozen for p in m.parameters())
    assert all(p.requires_grad for p in net.layer2.parameters())
    assert not net.bn1.training and not net.layer1[0].bn1.training and net.layer2[0].bn1.training
    before = net.layer1[0].bn1.running_mean.clone(), net.layer2[0].bn1.running_mean.clone()
    sum(f.sum() for f in net(torch.randn(2, 3, 32, 32))).backward()
    assert net.layer1[0].conv1.weight.grad is None and net.layer2[0].conv1.weight.grad is not None
    assert torch.equal(before[0], net.layer1[0].bn1.running_mean)
    assert not torch.equal(before[1], net.layer2[0].bn1.running_mean)
    stem_only = ResNetBackbone(18, 8, frozen_stages=0)
    assert not stem_only.conv1.weight.requires_grad and stem_only.layer1[0].conv1.weight.requires_grad
    assert all(p.requires_grad for p in ResNetBackbone(18, 8).parameters())


def test_backbone_lr_mult_adds_slower_groups_and_keeps_the_rest():
    cfg = apply_overrides(run_preset("debug"), ["model.task_prompt=false"])
    model = build_world_model(cfg.model)
    today = [{"params": [p for p in model.parameters() if p.requires_grad and p.ndim >= 2], "weight_decay": 0.01},
             {"params": [p for p in model.parameters() if p.requires_grad and p.ndim < 2], "weight_decay": 0.0}]
    same = build_optimizer(model, cfg.train)
    assert cfg.train.backbone_lr_mult == 1.0 and len(same.param_groups) == 2
    for got, want in zip(same.param_groups, today, strict=True):
        assert [id(p) for p in got["params"]] == [id(p) for p in want["params"]]
        assert got["weight_decay"] == want["weight_decay"] and got["lr"] == cfg.train.lr
    slow = apply_overrides(cfg, ["train.backbone_lr_mult=0.1", "train.steps=20", "train.warmup_steps=4"]).train
    groups = parameter_groups(model, slow.weight_decay, slow.backbone_lr_mult, slow.lr)
    backbone = {id(p) for p in model.encoder.backbone.parameters()}
    assert [len(g["params"]) for g in groups[:2]] == [sum(1 for p in w["params"] if id(p) not in backbone)
                                                       for w in today]
    assert {id(p) for g in groups[2:] for p in g["params"]} == backbone
    assert [g["weight_decay"] for g in groups] == [0.01, 0.0, 0.01, 0.0]
    assert all(p.ndim >= 2 for p in groups[2]["params"]) and all(p.ndim < 2 for p in groups[3]["params"])
    optimizer = build_optimizer(model, slow)
    scheduler = build_scheduler(optimizer, slow)
    assert optimizer.param_groups[0]["lr"] == pytest.approx(slow.lr * slow.warmup_start)
    for _ in range(slow.steps):
        ratios = [g["lr"] / g["initial_lr"] for g in optimizer.param_groups]
        assert ratios == pytest.approx([ratios[0]] * 4)  # one schedule, scaled per group
        optimizer.step()
        scheduler.step()
    assert optimizer.param_groups[2]["lr"] == pytest.approx(0.1 * slow.lr * slow.min_lr_ratio)
    assert run_preset("paper").train.backbone_lr_mult == 0.1


def test_frozen_batchnorm_over_random_weights_is_refused_at_run_start(tmp_path, capsys):
    paper = preset("paper").encoder
    assert paper.norm_eval and paper.frozen_stages == 1 and paper.style == "caffe" and paper.weights is None
    with pytest.raises(ConfigError, match=r"model\.encoder\.weights=FILE.*model\.encoder\.norm_eval=false"):
        check_initialisation(paper)
    check_initialisation(dataclasses.replace(paper, weights="r101_dcn_fcos3d_pretrain.pth"))
    check_initialisation(paper, init="runs/pre/checkpoints/step_0000100.safetensors")  # brings its backbone
    check_initialisation(dataclasses.replace(paper, norm_eval=False, frozen_stages=-1))
    check_initialisation(preset("cpu").encoder), check_initialisation(preset("debug").encoder)
    code = pretrain_main(["--preset", "paper", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "model.encoder.weights=FILE" in err
    assert not (tmp_path / "run").exists()


def _pretrained(tmp_path, *overrides: str):
    """A debug world model (plus overrides) saved as a training checkpoint with its config."""
    cfg = apply_overrides(run_preset("debug"), list(overrides))
    torch.manual_seed(3)
    model = build_world_model(cfg.model)
    with torch.no_grad():  # non-zero offsets and BN statistics, so a transfer that drops them is caught
        for name, t in model.encoder.backbone.state_dict().items():
            if "running_var" in name:
                t.copy_(torch.rand_like(t) + 0.5)
            elif t.is_floating_point():
                t.add_(0.01 * torch.randn_like(t))
    save_checkpoint(tmp_path / "run" / "checkpoints", 5, model.state_dict(), {}, {"config": to_yaml(cfg)}, 1)
    return cfg, model


def test_export_formats_round_trip_through_finetune_init(tmp_path, caplog):
    cfg, world = _pretrained(tmp_path, "model.encoder.depth=50", "model.encoder.dcn=true",
                             "model.encoder.style=caffe")
    own = world.encoder.backbone.state_dict()
    sidecar = export_encoder(tmp_path / "run", tmp_path / "encoder.safetensors")
    assert sidecar["format"] == "safetensors" and sidecar["groups"]["prompt"] > 0 and sidecar["backbone"]["dcn"]
    mm = export_encoder(tmp_path / "run", tmp_path / "r50_dcn.pth", "mmdet")
    assert json.loads((tmp_path / "r50_dcn.json").read_text()) == mm and mm["tensors"] == len(own)
    ckpt = torch.load(tmp_path / "r50_dcn.pth", weights_only=True)
    expected = mmdet_resnet_keys(50, width=cfg.model.encoder.base_width)
    assert {k: tuple(v.shape) for k, v in ckpt["state_dict"].items()} == {f"img_backbone.{k}": s
                                                                          for k, s in expected.items()}
    assert "style='caffe'" in ckpt["meta"]["config"]
    with pytest.raises(CheckpointError, match="--format mmdet"):
        export_encoder(tmp_path / "run", tmp_path / "r50.pth", "torchvision")
    enc = dataclasses.replace(cfg.model.encoder, weights=str(tmp_path / "r50_dcn.pth"))  # model.encoder.weights
    again = build_world_model(dataclasses.replace(cfg.model, encoder=enc)).encoder.backbone.state_dict()
    assert all(torch.equal(again[k], v) for k, v in own.items())
    for name in ("encoder.safetensors", "r50_dcn.pth"):
        model = build_downstream(cfg.model, DownstreamConfig(tasks=("mapping",), init=str(tmp_path / name)))
        loaded = model.encoder.backbone.state_dict()
        assert all(torch.equal(loaded[k], v) for k, v in own.items()), name
    with caplog.at_level(logging.INFO, logger="driveworld.models.downstream"):
        report = load_pretrained(model, tmp_path / "encoder.safetensors")
    exported = load_file(tmp_path / "encoder.safetensors")
    assert set(report.loaded) == {("" if k.startswith("prompt.") else "encoder.") + k for k in exported}
    assert sum(k.startswith("encoder.backbone.") for k in report.loaded) == len(own)
    save_file({k: v for k, v in exported.items() if k.startswith("prompt.")}, str(tmp_path / "prompt.safetensors"))
    with pytest.raises(ValueError, match="0 of the encoder's"):
        load_pretrained(model, tmp_path / "prompt.safetensors")


def test_torchvision_export_loads_strictly(tmp_path):
    cfg, world = _pretrained(tmp_path, "model.task_prompt=false", "model.encoder.base_width=64")
    for suffix in (".pth", ".safetensors"):
        sidecar = export_encoder(tmp_path / "run", tmp_path / f"r18{suffix}", "torchvision")
        state = (torch.load(tmp_path / "r18.pth", weights_only=True) if suffix == ".pth"
                 else load_file(tmp_path / "r18.safetensors"))
        reference = torchvision.models.resnet18(weights=None)
        reference.load_state_dict(state, strict=True)
        assert torch.equal(reference.layer4[1].bn2.running_var, world.encoder.backbone.layer4[1].bn2.running_var)
        assert "fc" in sidecar["note"]
    model = build_downstream(cfg.model, DownstreamConfig(tasks=("mapping",), init=str(tmp_path / "r18.pth")))
    own = world.encoder.backbone.state_dict()
    assert all(torch.equal(model.encoder.backbone.state_dict()[k], v) for k, v in own.items())


def test_mmdet_export_writes_a_bevformer_encoder_under_bevformers_names(tmp_path):
    _, world = _pretrained(tmp_path, "model.encoder.view_transform=bevformer", "model.encoder.feature_levels=2",
                             "model.encoder.bevformer_layers=1")
    view = world.encoder.view_transform
    assert isinstance(view, BEVFormerEncoder)
    mm = export_encoder(tmp_path / "run", tmp_path / "bevformer.pth", "mmdet")
    state = torch.load(tmp_path / "bevformer.pth", weights_only=True)["state_dict"]
    backbone = {k for k in state if k.startswith("img_backbone.")}
    assert len(backbone) == len(world.encoder.backbone.state_dict()) and mm["tensors"] == len(state)
    ours = {k for k in state if k.startswith("pts_bbox_head.")}
    assert ours == set(state) - backbone and len(ours) == len(view.state_dict())
    assert {"pts_bbox_head.bev_embedding.weight", "pts_bbox_head.positional_encoding.row_embed.weight",
            "pts_bbox_head.transformer.level_embeds", "pts_bbox_head.transformer.cams_embeds",
            "pts_bbox_head.transformer.encoder.layers.0.attentions.1.deformable_attention.sampling_offsets.weight",
            } <= ours
    back = bevformer_from_mmdet(state)
    assert back.keys() == view.state_dict().keys()
    assert all(torch.equal(back[k], v) for k, v in view.state_dict().items())

