from __future__ import annotations

import json
import os

import pytest
import torch
from safetensors.torch import load_file, save_file
from torch.utils.data import default_collate
from torchvision.models import resnet18

from driveworld import files as files_mod
from driveworld.models.backbone import ResNetBackbone, load_backbone_weights
from driveworld.pretrain import build_model, export_encoder
from driveworld.train.checkpoint import (
    CheckpointError,
    complete_checkpoints,
    find_latest,
    load_checkpoint,
    load_weights,
    save_checkpoint,
)
from driveworld.train.loop import train
from tests.train.conftest import debug_config


def _save(directory, step, keep_last=3):
    weights = {"w": torch.full((3,), float(step))}
    return save_checkpoint(directory, step, weights, {"step": step, "t": torch.arange(step)}, {"config_hash": "h"},
                           keep_last)


def test_keep_last_k_and_latest(tmp_path):
    for step in range(1, 6):
        _save(tmp_path, step, keep_last=2)
    assert complete_checkpoints(tmp_path) == [4, 5]
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "latest", "step_0000004.json", "step_0000004.safetensors", "step_0000004.state.pt",
        "step_0000005.json", "step_0000005.safetensors", "step_0000005.state.pt"]
    ckpt = load_checkpoint(tmp_path)
    assert ckpt.step == 5 and ckpt.weights["w"].tolist() == [5.0] * 3 and ckpt.state["t"].tolist() == list(range(5))
    assert ckpt.meta["config_hash"] == "h" and ckpt.meta["git_hash"]
    (tmp_path / "latest").unlink()  # a lost pointer falls back to the newest complete checkpoint
    assert find_latest(tmp_path).name == "step_0000005.safetensors"


def test_failure_mid_write_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    _save(tmp_path, 2)
    real_replace, calls = os.replace, []

    def crash_on_second(src, dst):  # the weights land, then the process "dies" writing the state file
        calls.append(dst)
        if len(calls) == 2:
            raise OSError("disk full")
        real_replace(src, dst)

    monkeypatch.setattr(files_mod.os, "replace", crash_on_second)  # checkpoints write through files.atomic_write
    with pytest.raises(OSError, match="disk full"):
        _save(tmp_path, 4)
    monkeypatch.undo()
    assert complete_checkpoints(tmp_path) == [2]
    ckpt = load_checkpoint(tmp_path)
    assert ckpt.step == 2 and ckpt.weights["w"].tolist() == [2.0] * 3
    assert not [p for p in tmp_path.iterdir() if ".tmp" in p.name]  # no temporary left behind
    with pytest.raises(CheckpointError, match="incomplete"):
        load_checkpoint(tmp_path / "step_0000004.safetensors")


class _RunsCode:
    def __reduce__(self):
        return (os.system, ("touch PWNED",))


def test_pickle_that_runs_code_is_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    evil = tmp_path / "evil.pt"
    torch.save({"weight": torch.zeros(2), "payload": _RunsCode()}, evil)
    with pytest.raises(CheckpointError, match="refusing to load .*evil.pt.*could execute code"):
        load_weights(evil)
    _save(tmp_path, 1)
    os.replace(evil, tmp_path / "step_0000001.state.pt")  # a tampered checkpoint
    with pytest.raises(CheckpointError, match="refusing to load"):
        load_checkpoint(tmp_path)
    assert not (tmp_path / "PWNED").exists()
    plain = tmp_path / "plain.pt"
    torch.save({"weight": torch.ones(2)}, plain)
    assert load_weights(plain)["weight"].tolist() == [1.0, 1.0]


@pytest.fixture(scope="module")
def trained(tmp_path_factory, clips):
    cfg = debug_config("train.steps=3", "train.ckpt_every=0")
    out = tmp_path_factory.mktemp("trained")
    model = build_model(cfg)
    train(model, clips, default_collate, cfg, out)
    return cfg, model, out


def test_checkpoint_round_trip_reproduces_outputs(trained, clips):
    cfg, model, out = trained
    ckpt = load_checkpoint(out)
    assert ckpt.step == 3 and ckpt.meta["config_hash"] and "optimizer" in ckpt.state
    fresh = build_model(debug_config("train.seed=7"))
    fresh.load_state_dict(ckpt.weights)
    batch = default_collate([clips[0], clips[1]])
    model.eval(), fresh.eval()
    with torch.no_grad():
        a, b = model.predict(batch), fresh.predict(batch)
    assert torch.equal(a["occupancy"], b["occupancy"]) and torch.equal(a["action"], b["action"])


def test_export_encoder_uses_torchvision_names(trained, tmp_path):
    _, model, out = trained
    sidecar = export_encoder(out, tmp_path / "encoder.safetensors")
    weights = load_file(tmp_path / "encoder.safetensors")
    assert set(sidecar["groups"]) == {"backbone", "neck", "view_transform", "bev_net"}  # FAST: no task prompt
    assert sidecar["step"] == 3 and sidecar["backbone"] == {"depth": 18, "base_width": 16, "dcn": False}
    assert json.loads((tmp_path / "encoder.json").read_text()) == sidecar
    backbone = {k.removeprefix("backbone."): v for k, v in weights.items() if k.startswith("backbone.")}
    torchvision_keys = {k for k in resnet18().state_dict() if not k.startswith("fc.")}
    assert set(backbone) == torchvision_keys
    save_file(backbone, tmp_path / "resnet.safetensors")
    fresh = ResNetBackbone(18, 16, out_stages=(2, 3, 4))
    load_backbone_weights(fresh, tmp_path / "resnet.safetensors")
    assert torch.equal(fresh.layer4[1].conv2.weight, model.encoder.backbone.layer4[1].conv2.weight)
