import dataclasses

import pytest
import torch
from safetensors.torch import load_file, save_file

from driveworld import keys
from driveworld.models.bevformer import BEVFormerEncoder
from driveworld.models.build import build_encoder, build_occ_pretrain_model, build_world_model, preset
from driveworld.models.ssp import SSPConfig

FRAME_KEYS = (keys.IMAGES, keys.INTRINSICS, keys.CAM2EGO, keys.ACTIONS, keys.TIMESTAMPS)


def _model(cfg, seed=0):
    torch.manual_seed(seed)
    return build_world_model(cfg)


def test_clip_outputs_and_metrics(debug_cfg, synthetic_batch):
    model = _model(debug_cfg)
    batch = synthetic_batch(debug_cfg, batch_size=2)
    out = model.predict(batch)
    t, total = debug_cfg.observe_steps, debug_cfg.observe_steps + debug_cfg.imagine_steps
    grid, c = debug_cfg.grid, debug_cfg.encoder.channels
    assert out["bev"].shape == (2, t, c, grid.ny, grid.nx)
    assert out["occupancy"].shape == (2, total, debug_cfg.num_classes, *debug_cfg.occ_size)
    assert out["flow"].shape == (2, total, 2, *debug_cfg.occ_size)
    assert out["action"].shape == (2, total, 2)
    assert out["posterior"].mean.shape == out["prior"].std.shape == (2, t, debug_cfg.mssm.state_dim)
    assert out["future_prior"].mean.shape == (2, debug_cfg.imagine_steps, debug_cfg.mssm.state_dim)
    assert out["objectness"].shape == (2, t, grid.ny, grid.nx)
    assert out["velocity"].shape == (2, t, 2, grid.ny, grid.nx)
    loss, metrics = model(batch)
    assert set(metrics) == {"loss", "kl", "kl_raw", "occ", "occ_future", "action", "action_future", "flow",
                            "objectness", "velocity"}
    assert loss.ndim == 0 and torch.isfinite(loss) and metrics["kl_raw"] >= 0 and metrics["kl"] >= 0


def test_streaming_reproduces_the_clip_path(debug_cfg, synthetic_batch):
    model = _model(debug_cfg).eval()
    batch = synthetic_batch(debug_cfg, batch_size=2, seed=1)
    with torch.no_grad():
        clip = model.predict(batch)
    t, horizon = debug_cfg.observe_steps, debug_cfg.imagine_steps
    state = None
    for i in range(t):
        out, state = model.observe_stream({k: batch[k][:, i] for k in FRAME_KEYS}, state,
                                          horizon=horizon if i == t - 1 else 0)
        torch.testing.assert_close(out["occupancy"], clip["occupancy"][:, i], atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(out["action"], clip["action"][:, i], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(out["future_occupancy"], clip["occupancy"][:, t:], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(out["future_action"], clip["action"][:, t:], atol=1e-5, rtol=1e-4)
    frame = {k: batch[k][:, -1] for k in FRAME_KEYS if k != keys.TIMESTAMPS}
    for _ in range(3 * debug_cfg.mssm.memory_size):
        out, state = model.observe_stream(frame, state)
    assert state["latent"]["bank"].shape[1] == debug_cfg.mssm.memory_size


def test_every_trainable_parameter_gets_a_gradient(debug_cfg, synthetic_batch):
    model = _model(debug_cfg)
    loss, _ = model(synthetic_batch(debug_cfg, batch_size=2))
    loss.backward()
    trainable = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    without = [n for n, p in trainable if p.grad is None or not p.grad.any()]
    assert without == []
    # the frozen text encoder is outside the module; its embeddings are a buffer, not a parameter
    assert "prompt.embeddings" in dict(model.named_buffers())


def test_only_observed_inputs_change_predictions(debug_cfg, synthetic_batch):
    model = _model(debug_cfg).eval()
    batch = synthetic_batch(debug_cfg)
    t = debug_cfg.observe_steps
    with torch.no_grad():
        base = model.predict(batch)
        future = dict(batch)
        future[keys.OCC] = batch[keys.OCC].clone()
        future[keys.OCC][:, t:] = torch.randint_like(future[keys.OCC][:, t:], 0, 18)
        future[keys.ACTIONS] = batch[keys.ACTIONS].clone()
        # a_{T-1} onwards are targets only: imagination runs on the policy's actions
        future[keys.ACTIONS][:, t - 1:] += 5.0
        future[keys.FLOW] = batch[keys.FLOW] + 1.0
        same = model.predict(future)
        images = dict(batch, **{keys.IMAGES: batch[keys.IMAGES] + torch.randn_like(batch[keys.IMAGES])})
        changed = model.predict(images)
    for name in ("occupancy", "action"):
        torch.testing.assert_close(same[name], base[name])
        assert not torch.allclose(changed[name][:, :t], base[name][:, :t])
        assert not torch.allclose(changed[name][:, t:], base[name][:, t:])


def test_ablation_switches_change_the_parameter_set(debug_cfg, synthetic_batch):
    def names(cfg):
        return {n for n, _ in _model(cfg).named_parameters()}

    full = names(debug_cfg)
    replace = dataclasses.replace
    variants = {
        "ssp": (replace(debug_cfg, ssp=SSPConfig(enabled=False)), ("ssp.",)),
        "dmb": (replace(debug_cfg, dmb=False), ("mssm.memory.",)),
        "mln": (replace(debug_cfg, mln=False), ("mssm.mln.", "velocity_head.")),
        "task_prompt": (replace(debug_cfg, task_prompt=False), ("prompt.",)),
        "rssm": (replace(debug_cfg, latent="rssm", ssp=SSPConfig(enabled=False), dmb=False, mln=False),
                 ("ssp.", "mssm.memory.", "mssm.mln.", "velocity_head.")),
    }
    for switch, (cfg, prefixes) in variants.items():
        removed = full - names(cfg)
        assert names(cfg) <= full, switch
        assert all(n.startswith(prefixes) for n in removed), switch
        assert {p for p in prefixes if any(n.startswith(p) for n in removed)} == set(prefixes), switch
    rssm = _model(variants["rssm"][0])
    loss, metrics = rssm(synthetic_batch(debug_cfg))
    loss.backward()
    assert "velocity" not in metrics and torch.isfinite(loss)
    with pytest.raises(ValueError, match="rssm"):
        replace(debug_cfg, latent="rssm")


def test_safetensors_round_trip_reproduces_outputs(tmp_path, debug_cfg, synthetic_batch):
    model = _model(debug_cfg).eval()
    batch = synthetic_batch(debug_cfg)
    with torch.no_grad():
        expected = model.predict(batch)
    save_file(model.state_dict(), str(tmp_path / "model.safetensors"))
    other = _model(debug_cfg, seed=1).eval()
    other.load_state_dict(load_file(str(tmp_path / "model.safetensors")))
    with torch.no_grad():
        got = other.predict(batch)
    for name in ("occupancy", "flow", "action", "bev"):
        torch.testing.assert_close(got[name], expected[name], atol=0, rtol=0)


def test_adamw_lowers_the_loss_on_a_fixed_batch(debug_cfg, synthetic_batch):
    model = _model(debug_cfg)
    batch = synthetic_batch(debug_cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    losses = []
    for _ in range(50):
        loss, _ = model(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert sum(losses[-5:]) / 5 < 0.75 * losses[0]


def test_single_frame_occupancy_baseline(debug_cfg, synthetic_batch):
    torch.manual_seed(0)
    model = build_occ_pretrain_model(debug_cfg)
    batch = synthetic_batch(debug_cfg, batch_size=2)
    out = model.predict(batch)
    assert out["occupancy"].shape == (2, debug_cfg.observe_steps, debug_cfg.num_classes, *debug_cfg.occ_size)
    loss, metrics = model(batch)
    loss.backward()
    assert set(metrics) == {"loss", "occ", "flow"}
    assert all(p.grad is not None for p in model.parameters())
    world = {n for n, _ in _model(debug_cfg).named_parameters() if n.startswith("encoder.")}
    assert world == {n for n, _ in model.named_parameters() if n.startswith("encoder.")}


def test_objectives_and_ablation_rows_share_the_initial_weights_of_shared_modules(debug_cfg):
    shared = ("encoder.", "occupancy_head.", "prompt.")

    def weights(model):
        return {n: p for n, p in model.state_dict().items() if n.startswith(shared)}

    world = weights(_model(debug_cfg))
    torch.manual_seed(0)
    single = weights(build_occ_pretrain_model(debug_cfg))
    rssm = weights(_model(dataclasses.replace(debug_cfg, latent="rssm", ssp=SSPConfig(enabled=False), dmb=False,
                                              mln=False)))
    assert world.keys() == single.keys() == rssm.keys() and any(n.startswith("prompt.") for n in world)
    for other in (single, rssm):
        for name, value in world.items():
            torch.testing.assert_close(other[name], value, msg=name)
    # the seed still decides them, and the modules only one objective has keep their own draws
    assert not torch.equal(weights(_model(debug_cfg, seed=1))["occupancy_head.lift.weight"],
                           world["occupancy_head.lift.weight"])
    assert not torch.equal(_model(debug_cfg).mssm.prior[0].weight, _model(debug_cfg, seed=1).mssm.prior[0].weight)


def test_bevformer_view_transform_trains(debug_cfg, synthetic_batch):
    encoder = dataclasses.replace(debug_cfg.encoder, view_transform="bevformer", feature_levels=2, bevformer_layers=2)
    cfg = dataclasses.replace(debug_cfg, encoder=encoder)
    model = _model(cfg)
    assert isinstance(model.encoder.view_transform, BEVFormerEncoder) and model.encoder.temporal
    loss, _ = model(synthetic_batch(cfg))  # pre-training: every frame without a previous BEV
    loss.backward()
    assert model.encoder.view_transform.bev_embedding.weight.grad.any()
    assert model.encoder.view_transform.cams_embeds.shape[0] == cfg.num_cameras  # the rig's camera count


def test_presets():
    cpu = preset("cpu")
    assert (cpu.num_cameras, cpu.image_size, cpu.occ_size) == (6, (64, 176), (100, 100, 8))
    assert (cpu.observe_steps, cpu.imagine_steps, cpu.grid.nx) == (4, 4, 50)
    paper = preset("paper")
    assert (paper.encoder.depth, paper.encoder.dcn, paper.occ_size) == (101, True, (200, 200, 16))
    encoder = build_encoder(paper.encoder, paper.grid)
    assert sum(1 for n in encoder.state_dict() if n.endswith("conv2.conv_offset.weight")) == 23 + 3
    view = encoder.view_transform  # BEVFormer base: 6 layers, 4 FPN levels at strides 8-64
    assert isinstance(view, BEVFormerEncoder) and len(view.encoder["layers"]) == 6
    assert view.level_embeds.shape == (4, 256) and encoder.stride == 8 and encoder.neck.num_outs == 4
    with pytest.raises(KeyError):
        preset("huge")
