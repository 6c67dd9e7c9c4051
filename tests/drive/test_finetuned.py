"""A fine-tuned run with a planning head drives closed-loop: ``driveworld finetune`` for one step on the tiny
world, then ``driveworld drive --policy RUN_DIR``, which renders the six cameras at every keyframe."""

from __future__ import annotations

import json

import numpy as np
import pytest

from driveworld.cli import main
from driveworld.drive import cli as drive_cli
from driveworld.drive.policies import FineTunedPolicy, Observation
from driveworld.drive.world import SceneBuilder, load_world


@pytest.fixture(scope="module")
def run_dir(tiny_world, tmp_path_factory):
    index = tmp_path_factory.mktemp("ft_index") / "index.npz"
    assert main(["prepare", "--dataroot", str(tiny_world), "--version", "v1.0-trainval", "--occ", "occ3d", "--out",
                 str(index)]) == 0
    run = tmp_path_factory.mktemp("ft_run") / "ft"
    assert main(["finetune", "--preset", "debug", "--data", str(index), "--out", str(run), "--init", "scratch",
                 "--tasks", "planning", "--steps", "1", "--set", "train.eval_clips=1"]) == 0
    return run


def test_finetuned_run_drives_rendering_every_keyframe(tiny_world, run_dir, tmp_path, monkeypatch):
    calls = []

    def counting(start, pose, actors, colors, radius=80.0):
        images = render(start, pose, actors, colors, radius)
        calls.append(images.shape)
        return images

    render = drive_cli.render_view
    monkeypatch.setattr(drive_cli, "render_view", counting)
    out = tmp_path / "drive"
    assert main(["drive", "--policy", str(run_dir), "--world", str(tiny_world), "--split", "train", "--scenes", "1",
                 "--horizon-s", "3", "--no-media", "--out", str(out), "--quiet"]) == 0
    result = json.loads((out / "drive.json").read_text())
    assert result["policy"] == f"run:{run_dir.name}" and len(result["scenes"]) == 1
    scene = result["scenes"][0]
    # 3 s at 10 Hz, unless it ended early with the reason recorded
    assert scene["steps"] == 30 or scene["diverged"]
    keyframes = -(-scene["steps"] // 5) if not scene["diverged"] else len(calls)
    assert len(calls) == keyframes >= 1  # one six-camera render per 2 Hz plan, nothing else (no media)
    assert all(shape == (6, 32, 88, 3) for shape in calls)
    assert 0.0 <= result["aggregate"]["pdm_score"] <= 1.0


def test_finetuned_policy_buffer_and_plan_shape(tiny_world, run_dir):
    builder = SceneBuilder(load_world(tiny_world))
    start = builder.start(0)
    policy = FineTunedPolicy(run_dir)
    policy.reset(start)
    rng = np.random.default_rng(0)
    status = np.tile([5.0, 0.0, 0.0, 0.0], (4, 1))
    plans = []
    for k in range(policy.T + 1):
        images = rng.integers(0, 255, (6, 32, 88, 3), dtype=np.uint8)
        plans.append(policy.plan(Observation(0.5 * k, np.zeros(3), status, 2, images)))
        assert len(policy.buffer) == min(k + 1, policy.T)  # a rolling buffer of the last T frames
    assert all(p.shape == (6, 2) and np.isfinite(p).all() for p in plans)
    assert not np.allclose(plans[0], plans[-1])  # the plan reads the images


def test_finetuned_policy_picks_its_cameras_by_channel(tiny_world, run_dir):
    start = SceneBuilder(load_world(tiny_world)).start(0)
    policy = FineTunedPolicy(run_dir)
    policy.channels, policy.n_cam = ("CAM_BACK", "CAM_FRONT"), 2  # a run trained on data.cameras=[CAM_BACK, ...]
    policy.reset(start)
    assert [start.cameras[c].channel for c in policy.columns] == ["CAM_BACK", "CAM_FRONT"]
    policy.channels = ("CAM_ROOF",)
    with pytest.raises(ValueError, match="CAM_ROOF"):
        policy.reset(start)


def test_the_policy_encodes_each_frame_once_and_plans_as_from_the_images(tiny_world, run_dir, monkeypatch):
    """The buffer's per-frame BEVs give the plans re-encoding the T frames' images gives (a temporal model)."""
    import torch

    start = SceneBuilder(load_world(tiny_world)).start(0)
    cached, direct = FineTunedPolicy(run_dir), FineTunedPolicy(run_dir)
    assert cached.model.fusion is not None  # the run is temporal: earlier frames reach the plan
    torch.manual_seed(0)
    torch.nn.init.normal_(cached.model.fusion.out.weight, std=0.2)
    direct.model.load_state_dict(cached.model.state_dict())
    monkeypatch.setattr(direct, "_bev", lambda frame: None)  # no BEV kept: every plan re-encodes the images
    calls = []
    encoder_forward = cached.model.encoder.forward
    monkeypatch.setattr(cached.model.encoder, "forward", lambda *a, **k: calls.append(1) or encoder_forward(*a, **k))
    rng = np.random.default_rng(1)
    status = np.tile([5.0, 0.0, 0.0, 0.0], (4, 1))
    for policy in (cached, direct):
        policy.reset(start)
    for k in range(cached.T + 2):
        images = rng.integers(0, 255, (6, 32, 88, 3), dtype=np.uint8)
        pose = np.array([1.5 * k, 0.1 * k, 0.05 * k])  # the ego moves: the alignment matters
        obs = Observation(0.5 * k, pose, status, 2, images)
        np.testing.assert_allclose(cached.plan(obs), direct.plan(obs), rtol=1e-5, atol=1e-5)
    assert len(calls) == cached.T + 2  # one encoder pass per rendered frame
