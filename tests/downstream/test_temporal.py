"""Temporal fine-tuning (``models.temporal``): outputs depend on earlier frames, never on later ones."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from torch import nn

from driveworld import keys
from driveworld.models.downstream import DownstreamConfig, DownstreamLossConfig, DownstreamModel, build_downstream
from driveworld.models.heads.detection import DetectionHead
from driveworld.models.temporal import align, window
from tests.downstream.conftest import make_downstream_batch


def _cfg(debug_cfg, t: int = 3):
    return dataclasses.replace(debug_cfg, observe_steps=t)


def _model(world, seed: int = 0, **kwargs) -> DownstreamModel:
    torch.manual_seed(seed)
    model = build_downstream(world, DownstreamConfig(**kwargs))
    if model.fusion is not None:  # past the zero-initialised start, so the past reaches the heads
        nn.init.normal_(model.fusion.out.weight, std=0.5)
    return model.eval()


def _moving(batch: dict, speed: float = 3.0) -> dict:
    """The ego drives along x at ``speed`` m/s, 0.5 s a frame, turning 0.1 rad a frame."""
    poses = batch[keys.EGO2GLOBAL].clone()
    for f in range(poses.shape[1]):
        yaw = 0.1 * f
        poses[:, f, :2, :2] = torch.tensor([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]],
                                           dtype=poses.dtype)
        poses[:, f, 0, 3] = speed * 0.5 * f
    return {**batch, keys.EGO2GLOBAL: poses}


def _outputs(model: DownstreamModel, batch: dict) -> dict[str, torch.Tensor]:
    """The last observed frame's detection heatmap and plan, and with tracking every frame's heatmap (B, T, K, Y, X)."""
    with torch.no_grad():
        bev = model._encode(batch)
        prompts = model._prompts(bev)
        out = {"heatmap": model.heads["detection"](bev[:, -1] + prompts["detection"])["heatmap"]}
        if "planning" in model.tasks:
            out["plan"] = model.predict(batch)["plan"]
        if "tracking" in model.tasks:
            hm = model.heads["detection"]((bev + prompts["tracking"]).flatten(0, 1))["heatmap"]
            out["tracking"] = hm.view(*bev.shape[:2], *hm.shape[1:])
    return out


def _perturb_images(batch: dict, frames: list[int]) -> dict:
    images = batch[keys.IMAGES].clone()
    images[:, frames] = torch.randn_like(images[:, frames])
    return {**batch, keys.IMAGES: images}


@pytest.mark.parametrize("temporal", [True, False])
def test_last_frame_outputs_read_the_earlier_frames_only_when_temporal(debug_cfg, temporal):
    world = _cfg(debug_cfg)
    model = _model(world, tasks=("detection", "planning"), temporal=temporal)
    batch = _moving(make_downstream_batch(world))
    base, changed = _outputs(model, batch), _outputs(model, _perturb_images(batch, [0]))
    for name in ("heatmap", "plan"):
        assert torch.allclose(base[name], changed[name]) != temporal, name
    # The last frame itself always matters.
    assert not torch.allclose(base["heatmap"], _outputs(model, _perturb_images(batch, [2]))["heatmap"])


def test_history_limits_the_frames_read(debug_cfg):
    world = _cfg(debug_cfg)
    model = _model(world, tasks=("detection",), history=1)
    assert model.fusion.history == 1 and window(2, 1) == [1]
    batch = _moving(make_downstream_batch(world))
    base = _outputs(model, batch)["heatmap"]
    assert torch.allclose(base, _outputs(model, _perturb_images(batch, [0]))["heatmap"])
    assert not torch.allclose(base, _outputs(model, _perturb_images(batch, [1]))["heatmap"])


def test_future_entries_do_not_reach_the_outputs(debug_cfg):
    world = _cfg(debug_cfg)
    t = world.observe_steps
    model = _model(world, tasks=("detection", "tracking", "planning"))
    batch = _moving(make_downstream_batch(world))
    future = {k: v.clone() for k, v in batch.items() if torch.is_tensor(v)}
    future[keys.BOXES][:, t:] += 5.0
    future[keys.EGO2GLOBAL][:, t:, :2, 3] += 7.0
    future[keys.TIMESTAMPS][:, t:] += 123_456
    future[keys.ACTIONS][:, t:] += 1.0
    future[keys.COMMAND][:, t:] = (future[keys.COMMAND][:, t:] + 1) % 3
    future[keys.EGO_FUTURE] += 1.0
    future[keys.AGENT_FUTURE] += 1.0
    base, after = _outputs(model, batch), _outputs(model, {**batch, **future})
    assert base.keys() == after.keys()
    for name in base:
        assert torch.equal(base[name], after[name]), name


def test_tracking_frames_are_causal(debug_cfg):
    world = _cfg(debug_cfg)
    model = _model(world, tasks=("detection", "tracking"))
    batch = _moving(make_downstream_batch(world))
    base = _outputs(model, batch)["tracking"]
    later = _outputs(model, _perturb_images(batch, [2]))["tracking"]
    assert torch.equal(base[:, :2], later[:, :2])  # frames 0 and 1 do not see frame 2
    assert not torch.allclose(base[:, 2], later[:, 2])
    earlier = _outputs(model, _perturb_images(batch, [0]))["tracking"]
    assert not torch.allclose(base[:, 1], earlier[:, 1]) and not torch.allclose(base[:, 2], earlier[:, 2])
    # The last tracking frame is the last-frame tasks' BEV: one fused BEV per frame, whatever reads it.
    assert torch.allclose(model._encode(batch)[:, -1], _model(world, tasks=("detection",))._encode(batch)[:, 0],
                          atol=1e-5)


def test_at_initialisation_the_fused_bev_is_the_single_frame_bev(debug_cfg):
    world = _cfg(debug_cfg)
    torch.manual_seed(0)
    temporal = build_downstream(world, DownstreamConfig(tasks=("detection", "tracking"))).eval()
    single = build_downstream(world, DownstreamConfig(tasks=("detection", "tracking"), temporal=False)).eval()
    missing, unexpected = single.load_state_dict(temporal.state_dict(), strict=False)
    assert not missing and unexpected and all(k.startswith("fusion.") for k in unexpected)
    batch = _moving(make_downstream_batch(world))
    with torch.no_grad():
        assert torch.equal(temporal._encode(batch), single._encode(batch))
    # The fusion module still learns: its zero output layer gets a gradient at step 0.
    temporal.train()
    loss, _ = temporal(batch)
    loss.backward()
    assert temporal.fusion.out.weight.grad.abs().sum() > 0
    assert temporal.fusion.mix[0].weight.grad is None or temporal.fusion.mix[0].weight.grad.abs().sum() == 0


def test_previous_bev_is_aligned_by_ego_motion(debug_cfg):
    """A static world feature seen from two poses 2 cells apart lands on the current grid after ``align``."""
    grid = debug_cfg.grid
    b, c = 1, 3
    prev = torch.zeros(b, c, grid.ny, grid.nx)
    iy, ix = grid.ny // 2, grid.nx // 2
    prev[:, :, iy, ix] = torch.tensor([1.0, 2.0, 3.0])[:, None].T
    poses = torch.eye(4, dtype=torch.float64).repeat(b, 2, 1, 1)
    poses[:, 1, 0, 3] = 2 * grid.dx  # the ego moved 2 cells forward: the feature is 2 cells further back
    aligned = align(prev, poses, 0, 1, grid)
    expected = torch.zeros_like(prev)
    expected[:, :, iy, ix - 2] = prev[:, :, iy, ix]
    assert torch.allclose(aligned, expected, atol=1e-5)
    assert torch.equal(align(prev, poses, 1, 1, grid), prev)
    # Turned 180 degrees in place: the cell is mirrored through the ego origin.
    poses[:, 1] = torch.eye(4, dtype=torch.float64)
    poses[:, 1, :2, :2] = -poses[:, 1, :2, :2]
    centre = grid.cell_centres(prev.device)[iy, ix]
    turned = align(prev, poses, 0, 1, grid)
    peak = (turned[0, 0] == turned[0, 0].max()).nonzero()[0]
    assert torch.allclose(grid.cell_centres(prev.device)[peak[0], peak[1]], -centre, atol=1e-5)


class StandInTemporalEncoder(nn.Module):
    """The ``BEVEncoder`` temporal contract: ``temporal`` True, ``forward(..., prev_bev=None, cur2prev=None)``.

    BEV = a 1x1 projection of the images' mean (per camera set) broadcast on the grid, plus half the previous BEV;
    every call is recorded with the module's mode and whether gradients were on.
    """

    temporal = True

    def __init__(self, channels: int, grid) -> None:
        super().__init__()
        self.proj = nn.Linear(3, channels)
        self.grid = grid
        self.calls: list[dict] = []

    def forward(self, images, intrinsics, cam2ego, prev_bev=None, cur2prev=None):
        self.calls.append({"images": images, "prev_bev": prev_bev, "cur2prev": cur2prev, "training": self.training,
                           "grad": torch.is_grad_enabled()})
        feat = self.proj(images.mean((1, 3, 4)))[..., None, None].expand(-1, -1, self.grid.ny, self.grid.nx)
        bev = feat + torch.linspace(0, 1, self.grid.nx)
        return bev if prev_bev is None else bev + 0.5 * prev_bev


def test_chained_path_feeds_the_previous_bev_and_the_relative_pose(debug_cfg):
    world = _cfg(debug_cfg)
    c, grid = world.encoder.channels, world.grid
    encoder = StandInTemporalEncoder(c, grid)
    head = DetectionHead(c, grid, 16)
    model = DownstreamModel(encoder, None, {"detection": head}, ("detection",), grid, DownstreamLossConfig(),
                            history=world.observe_steps - 1)
    assert model.chained and model.fusion is None
    batch = _moving(make_downstream_batch(world))
    model.train()
    bev = model._encode(batch)
    calls = encoder.calls
    assert len(calls) == 3 and bev.shape == (1, 1, c, grid.ny, grid.nx)
    assert calls[0]["prev_bev"] is None and calls[0]["cur2prev"] is None
    poses = batch[keys.EGO2GLOBAL].double()
    for t in (1, 2):
        expected = (torch.linalg.inv(poses[:, t - 1]) @ poses[:, t]).float()
        assert torch.allclose(calls[t]["cur2prev"], expected, atol=1e-5)
        assert torch.equal(calls[t]["images"], batch[keys.IMAGES][:, t])
    # BEVFormer's obtain_history_bev: the history in eval mode without gradients, the last frame trained.
    assert [(k["training"], k["grad"]) for k in calls] == [(False, False), (False, False), (True, True)]
    assert model.training and encoder.training
    # prev_bev of frame t is the chain's output for frame t-1.
    encoder.calls = []
    with torch.no_grad():
        again = model.eval()._encode(batch)
        first = encoder(batch[keys.IMAGES][:, 0], None, None)
    assert torch.allclose(encoder.calls[1]["prev_bev"], first) and torch.allclose(again, bev.detach())
    # The last frame's output depends on frame 0, not on anything after the observed frames.
    encoder.calls = []
    with torch.no_grad():
        assert not torch.allclose(model._encode(_perturb_images(batch, [0])), again)
    loss, _ = model.train()(batch)
    assert torch.isfinite(loss)


def test_chained_tracking_runs_every_frame_with_gradients(debug_cfg):
    world = _cfg(debug_cfg)
    c, grid = world.encoder.channels, world.grid
    encoder = StandInTemporalEncoder(c, grid)
    model = DownstreamModel(encoder, None, {"detection": DetectionHead(c, grid, 16)}, ("detection", "tracking"),
                            grid, DownstreamLossConfig(), history=world.observe_steps - 1).train()
    bev = model._encode(_moving(make_downstream_batch(world)))
    assert bev.shape[1] == 3 and [(k["training"], k["grad"]) for k in encoder.calls] == [(True, True)] * 3
    assert all(not k["prev_bev"].requires_grad for k in encoder.calls[1:])


def test_config_fields_and_old_runs(debug_cfg, tmp_path):
    from driveworld.config import apply_overrides, run_preset, to_yaml
    from driveworld.finetune import load_config_text

    cfg = DownstreamConfig()
    assert cfg.temporal is True and cfg.history is None
    with pytest.raises(ValueError, match="history"):
        DownstreamConfig(history=-1)
    run = apply_overrides(run_preset("debug"), ["downstream.temporal=false", "downstream.history=1"])
    assert run.downstream.temporal is False and run.downstream.history == 1
    text = to_yaml(run_preset("debug"))
    assert load_config_text(text, tmp_path).downstream.temporal is True
    old = "\n".join(line for line in text.splitlines() if not line.strip().startswith(("temporal:", "history:")))
    assert load_config_text(old, tmp_path).downstream.temporal is False  # saved single-frame runs stay so
    assert build_downstream(debug_cfg, DownstreamConfig(temporal=False)).fusion is None


def test_build_with_a_temporal_encoder_has_no_fusion_and_refuses_a_short_tracking_history(debug_cfg, monkeypatch):
    from driveworld.models import downstream

    world = _cfg(debug_cfg)
    monkeypatch.setattr(downstream, "build_encoder",
                        lambda cfg, grid, cameras: StandInTemporalEncoder(cfg.channels, grid))
    model = build_downstream(world, DownstreamConfig(tasks=("detection", "planning")))
    assert model.chained and model.fusion is None and model.history == world.observe_steps - 1
    assert build_downstream(world, DownstreamConfig(tasks=("detection",), history=1)).history == 1
    with pytest.raises(ValueError, match="history"):
        build_downstream(world, DownstreamConfig(tasks=("detection", "tracking"), history=1))
