"""Static Scene Propagation's options: ``model.ssp_warp`` (b^ resampled into each decoded frame with the ego poses),
``ssp_frame``, ``ssp_residual``, ``ssp_imagine_warp`` (imagined frames' b^ moved along the policy's ego motion),
``ssp_detach_imagined``, ``ssp_mask_imagined``, ``ssp_fuse_init`` and the diagnostic ``decode_state=false``
(occupancy from b^ alone)."""

import dataclasses
import math

import pytest
import torch

from driveworld import keys
from driveworld.models.build import build_world_model
from driveworld.models.heads.common import warp_bev
from driveworld.models.view_transform import BEVGrid


def _pose(x: float = 0.0, y: float = 0.0, yaw: float = 0.0) -> torch.Tensor:
    c, s = math.cos(yaw), math.sin(yaw)
    p = torch.eye(4)
    p[:2, :2] = torch.tensor([[c, -s], [s, c]])
    p[:2, 3] = torch.tensor([x, y])
    return p


def test_warp_bev_identity_shift_and_rotation():
    grid = BEVGrid(x_range=(-4.0, 4.0), y_range=(-4.0, 4.0), nx=8, ny=8)
    features = torch.randn(2, 3, 8, 8)
    torch.testing.assert_close(warp_bev(features, torch.eye(4).expand(2, 4, 4), grid), features)
    # the destination ego sits one cell (1 m) ahead of the source: destination cell ix is source cell ix + 1
    shifted = warp_bev(features, _pose(x=1.0)[None].expand(2, 4, 4), grid)
    torch.testing.assert_close(shifted[..., :-1], features[..., 1:])
    assert shifted[..., -1].abs().max() == 0  # off the source grid: zeros
    # a quarter turn of the destination frame: destination (x, y) is source (-y, x)
    turned = warp_bev(features, _pose(yaw=math.pi / 2)[None].expand(2, 4, 4), grid)
    # destination cell (iy, ix) reads source x = -y -> ix_src = 7 - iy, source y = x -> iy_src = ix
    expected = features.flip(-1).transpose(-1, -2)
    torch.testing.assert_close(turned, expected, atol=1e-5, rtol=0)


def _pair(cfg):
    torch.manual_seed(0)
    plain = build_world_model(cfg)
    warped = build_world_model(dataclasses.replace(cfg, ssp_warp=True))
    warped.load_state_dict(plain.state_dict())
    return plain, warped


def _moving(batch: dict, metres_per_frame: float) -> dict:
    total = batch[keys.EGO2GLOBAL].shape[1]
    poses = torch.stack([_pose(x=metres_per_frame * i, yaw=0.1 * i) for i in range(total)]).double()
    return dict(batch, **{keys.EGO2GLOBAL: poses.expand(batch[keys.EGO2GLOBAL].shape[0], -1, -1, -1)})


def _occupancy(model, batch: dict) -> torch.Tensor:
    torch.manual_seed(1)  # the same latent samples for both models
    return model.predict(batch)["occupancy"]


def test_world_model_warp_only_changes_training_with_ego_motion(debug_cfg, synthetic_batch):
    plain, warped = _pair(debug_cfg)
    batch = synthetic_batch(debug_cfg, batch_size=2)
    # standing still, the warp is the identity: the same training outputs for the same SSP frame draw
    plain.train()
    warped.train()
    torch.testing.assert_close(_occupancy(warped, batch), _occupancy(plain, batch))
    moving = _moving(batch, metres_per_frame=3.0)
    assert not torch.allclose(_occupancy(warped, moving), _occupancy(plain, moving))
    # eval reads each frame's own BEV, so the warp changes nothing there
    plain.eval()
    warped.eval()
    with torch.no_grad():
        torch.testing.assert_close(_occupancy(warped, moving), _occupancy(plain, moving))
    warped.train()
    loss, _ = warped(moving)
    loss.backward()
    assert torch.isfinite(loss) and warped.ssp.z[0].weight.grad.abs().sum() > 0


def test_warp_needs_poses_and_ssp(debug_cfg, synthetic_batch):
    _, warped = _pair(debug_cfg)
    batch = synthetic_batch(debug_cfg)
    del batch[keys.EGO2GLOBAL]
    with pytest.raises(ValueError, match=keys.EGO2GLOBAL):
        warped.train().predict(batch)
    with pytest.raises(ValueError, match="ssp_warp"):
        dataclasses.replace(debug_cfg, ssp=False, ssp_warp=True)


def test_ssp_frame_own_trains_with_the_eval_frames(debug_cfg):
    torch.manual_seed(0)
    model = build_world_model(dataclasses.replace(debug_cfg, ssp_frame="own"))
    ny, nx = debug_cfg.grid.ny, debug_cfg.grid.nx
    c = model.ssp.fuse.out_channels
    bev = torch.randn(2, 3, c, ny, nx)
    total = 5
    model.eval()
    expected = model._static(bev, total)
    # training mode for the world model, BatchNorm of z in eval mode: only the choice of frame can differ
    model.train()
    model.ssp.eval()
    own = model._static(bev, total)
    torch.testing.assert_close(own, expected)
    # every observed frame reads its own b', every imagined frame the latest observed one
    torch.testing.assert_close(own[:, :3], model.ssp(bev.flatten(0, 1)).view(bev.shape))
    for k in range(3, total):
        torch.testing.assert_close(own[:, k], own[:, 2])
    # the paper's default shares one random frame's b^ across the whole clip
    model.ssp.frame = "random"
    shared = model._static(bev, total)
    assert all(torch.equal(shared[:, k], shared[:, 0]) for k in range(total))
    assert not torch.allclose(shared, own)


def test_ssp_frame_is_validated(debug_cfg):
    with pytest.raises(ValueError, match="ssp_frame"):
        dataclasses.replace(debug_cfg, ssp_frame="nearest")
    with pytest.raises(ValueError, match="ssp_frame='own'"):
        dataclasses.replace(debug_cfg, ssp=False, ssp_frame="own")
    with pytest.raises(ValueError, match="ssp_frame='own'"):
        dataclasses.replace(debug_cfg, ssp_warp=True, ssp_frame="own")


def test_ssp_residual_adds_an_identity_path(debug_cfg):
    torch.manual_seed(0)
    plain = build_world_model(debug_cfg).ssp
    residual = build_world_model(dataclasses.replace(debug_cfg, ssp_residual=True)).ssp
    # the same parameters, so checkpoints of either form hold the same keys
    assert [n for n, _ in plain.named_parameters()] == [n for n, _ in residual.named_parameters()]
    residual.load_state_dict(plain.state_dict())
    plain.eval()
    residual.eval()
    bev = torch.randn(2, plain.fuse.out_channels, debug_cfg.grid.ny, debug_cfg.grid.nx)
    torch.testing.assert_close(residual(bev), bev + plain(bev))
    with torch.no_grad():
        residual.z[-1].weight.zero_()
        residual.z[-1].bias.zero_()
    torch.testing.assert_close(residual(bev), bev)  # z' = 0: b^ is b' itself
    with pytest.raises(ValueError, match="ssp_residual"):
        dataclasses.replace(debug_cfg, ssp=False, ssp_residual=True)


def test_decode_state_false_decodes_from_static_scene_propagation_alone(debug_cfg, synthetic_batch):
    cfg = dataclasses.replace(debug_cfg, decode_state=False, ssp_frame="own")
    torch.manual_seed(0)
    model = build_world_model(cfg).eval()
    batch = synthetic_batch(cfg)
    other = dict(batch, **{keys.ACTIONS: batch[keys.ACTIONS] + 1.0})  # a different latent, the same images
    with torch.no_grad():
        out, out_other = model.predict(batch), model.predict(other)
    assert not torch.allclose(out["action"], out_other["action"])  # the latent did change
    torch.testing.assert_close(out["occupancy"], out_other["occupancy"])
    # with the state BEV, the same change of latent reaches the occupancy
    full = build_world_model(dataclasses.replace(cfg, decode_state=True)).eval()
    full.load_state_dict(model.state_dict())
    with torch.no_grad():
        assert not torch.allclose(full.predict(batch)["occupancy"], full.predict(other)["occupancy"])
    model.train()
    loss, _ = model(batch)
    loss.backward()
    assert all(p.grad is None for p in model.state_decoder.parameters())
    assert model.ssp.z[0].weight.grad.abs().sum() > 0
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.encoder.parameters())
    with pytest.raises(ValueError, match="decode_state"):
        dataclasses.replace(debug_cfg, ssp=False, decode_state=False)


def test_world_model_reduces_to_the_single_frame_baseline(debug_cfg, synthetic_batch):
    """With the state BEV off, a residual z whose branch is zero and a fuse that passes b^ through, DriveWorld's
    observed frames are decoded exactly as the single-frame baseline decodes them: the two objectives share the
    encoder, the decoder l and the prompt, so their comparison (docs/results/pretrain.md) is like for like."""
    from driveworld.models.build import build_occ_pretrain_model

    cfg = dataclasses.replace(debug_cfg, decode_state=False, ssp_residual=True, ssp_frame="own")
    torch.manual_seed(0)
    world = build_world_model(cfg).eval()
    single = build_occ_pretrain_model(cfg).eval()
    shared = {k: v for k, v in world.state_dict().items() if k.split(".")[0] in ("encoder", "occupancy_head", "prompt")}
    single.load_state_dict(shared)
    with torch.no_grad():
        world.ssp.z[-1].weight.zero_()
        world.ssp.z[-1].bias.zero_()
        c = world.ssp.fuse.out_channels
        world.ssp.fuse.weight.zero_()
        world.ssp.fuse.weight[:, c:, 0, 0] = torch.eye(c)
        world.ssp.fuse.bias.zero_()
    batch = synthetic_batch(cfg)
    t = batch[keys.IMAGES].shape[1]
    with torch.no_grad():
        ours, theirs = world.predict(batch), single.predict(batch)
    torch.testing.assert_close(ours["occupancy"][:, :t], theirs["occupancy"])
    # and the default world model does not reduce to it
    default = build_world_model(debug_cfg).eval()
    default.load_state_dict(world.state_dict())
    with torch.no_grad():
        assert not torch.allclose(default.predict(batch)["occupancy"][:, :t], theirs["occupancy"])


def _imagine_warp_pair(cfg):
    torch.manual_seed(0)
    plain = build_world_model(dataclasses.replace(cfg, ssp_frame="own"))
    moved = build_world_model(dataclasses.replace(cfg, ssp_frame="own", ssp_imagine_warp=True))
    moved.load_state_dict(plain.state_dict())
    return plain, moved


def test_imagine_warp_moves_b_hat_along_the_policys_ego_motion(debug_cfg):
    _, model = _imagine_warp_pair(debug_cfg)
    c, ny, nx = model.ssp.fuse.out_channels, debug_cfg.grid.ny, debug_cfg.grid.nx
    static = torch.randn(2, 1, c, ny, nx).expand(-1, 5, -1, -1, -1)  # 3 observed + 2 imagined, latest b^
    speed = 4.0
    actions = torch.tensor([speed, 0.0]).expand(2, 5, 2)
    moved = model._imagined_static(static, actions, [None] * 5, 3)
    torch.testing.assert_close(moved[:, :3], static[:, :3])  # observed frames keep their own b^
    for k in (1, 2):  # imagined frame k sits speed * 0.5 s * k ahead of the latest observed frame
        expected = warp_bev(static[:, 0], _pose(x=speed * 0.5 * k)[None].expand(2, 4, 4), debug_cfg.grid)
        torch.testing.assert_close(moved[:, 2 + k], expected, atol=1e-5, rtol=1e-5)
    still = model._imagined_static(static, torch.zeros(2, 5, 2), [None] * 5, 3)
    torch.testing.assert_close(still, static)  # standing still: b^ stays
    with pytest.raises(ValueError, match="ssp_imagine_warp"):
        dataclasses.replace(debug_cfg, ssp_imagine_warp=True)  # random frame, unwarped: b^ not aligned
    with pytest.raises(ValueError, match="ssp_imagine_warp"):
        dataclasses.replace(debug_cfg, ssp=False, ssp_imagine_warp=True)


def test_imagine_warp_changes_only_imagined_frames_and_streams(debug_cfg, synthetic_batch):
    from tests.models.test_world_model import FRAME_KEYS

    plain, moved = _imagine_warp_pair(debug_cfg)
    plain.eval()
    moved.eval()
    batch = synthetic_batch(debug_cfg, batch_size=2, seed=1)
    t, horizon = debug_cfg.observe_steps, debug_cfg.imagine_steps
    with torch.no_grad():
        base, clip = plain.predict(batch), moved.predict(batch)
    torch.testing.assert_close(clip["occupancy"][:, :t], base["occupancy"][:, :t])
    assert not torch.allclose(clip["occupancy"][:, t:], base["occupancy"][:, t:])
    state = None
    with torch.no_grad():
        for i in range(t):
            out, state = moved.observe_stream({k: batch[k][:, i] for k in FRAME_KEYS}, state,
                                              horizon=horizon if i == t - 1 else 0)
    torch.testing.assert_close(out["future_occupancy"], clip["occupancy"][:, t:], atol=1e-4, rtol=1e-4)
    moved.train()
    loss, _ = moved(batch)
    loss.backward()
    assert torch.isfinite(loss) and moved.ssp.z[0].weight.grad.abs().sum() > 0
    assert any(p.grad is not None and p.grad.any() for p in moved.policy.parameters())  # from the action L1


def test_detach_imagined_keeps_the_imagined_frames_loss_off_b_hat(debug_cfg, synthetic_batch):
    """With ``ssp_detach_imagined`` (and the state BEV off, so the latent is no second path), the imagined frames'
    occupancy CE reaches the decoder but not z or the encoder; the observed frames' CE still reaches both."""
    cfg = dataclasses.replace(debug_cfg, ssp_frame="own", decode_state=False, ssp_detach_imagined=True)
    torch.manual_seed(0)
    model = build_world_model(cfg).train()
    plain = build_world_model(dataclasses.replace(cfg, ssp_detach_imagined=False)).train()
    plain.load_state_dict(model.state_dict())
    batch = synthetic_batch(cfg)
    t = debug_cfg.observe_steps
    target = batch[keys.OCC][:, t:].long()
    for net, reaches in ((model, False), (plain, True)):
        logits = net.predict(batch)["occupancy"][:, t:]
        torch.nn.functional.cross_entropy(logits.flatten(0, 1), target.flatten(0, 1)).backward()
        z_grad = net.ssp.z[0].weight.grad
        assert (z_grad is not None and z_grad.abs().sum() > 0) == reaches
        assert net.occupancy_head.parameters().__next__().grad.abs().sum() > 0
    model.zero_grad()
    logits = model.predict(batch)["occupancy"][:, :t]
    torch.nn.functional.cross_entropy(logits.flatten(0, 1), batch[keys.OCC][:, :t].long().flatten(0, 1)).backward()
    assert model.ssp.z[0].weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="ssp_detach_imagined"):
        dataclasses.replace(debug_cfg, ssp=False, ssp_detach_imagined=True)


def test_mask_imagined_decodes_the_imagined_frames_from_the_latent_alone(debug_cfg, synthetic_batch):
    """With ``ssp_mask_imagined`` the imagined frames no longer read b^: changing z changes the observed frames'
    occupancy and not the imagined ones', in the clip path and the stream; the imagined frames' CE reaches the
    encoder through the latent only, so it trains the MSSM but not z."""
    from tests.models.test_world_model import FRAME_KEYS

    cfg = dataclasses.replace(debug_cfg, ssp_frame="own", ssp_mask_imagined=True)
    torch.manual_seed(0)
    model = build_world_model(cfg).eval()
    other = build_world_model(cfg).eval()
    other.load_state_dict(model.state_dict())
    with torch.no_grad():
        other.ssp.z[0].weight.mul_(-2.0)
    batch = synthetic_batch(cfg, batch_size=2, seed=1)
    t, horizon = cfg.observe_steps, cfg.imagine_steps
    with torch.no_grad():
        a, b = model.predict(batch)["occupancy"], other.predict(batch)["occupancy"]
    assert not torch.allclose(a[:, :t], b[:, :t])
    torch.testing.assert_close(a[:, t:], b[:, t:])
    unmasked = build_world_model(dataclasses.replace(cfg, ssp_mask_imagined=False)).eval()
    unmasked.load_state_dict(model.state_dict())
    with torch.no_grad():
        plain = unmasked.predict(batch)["occupancy"]
    torch.testing.assert_close(plain[:, :t], a[:, :t])
    assert not torch.allclose(plain[:, t:], a[:, t:])
    state = None
    with torch.no_grad():
        for i in range(t):
            out, state = model.observe_stream({k: batch[k][:, i] for k in FRAME_KEYS}, state,
                                              horizon=horizon if i == t - 1 else 0)
    torch.testing.assert_close(out["future_occupancy"], a[:, t:], atol=1e-4, rtol=1e-4)

    model.train()
    logits = model.predict(batch)["occupancy"][:, t:]
    target = batch[keys.OCC][:, t:].long()
    torch.nn.functional.cross_entropy(logits.flatten(0, 1), target.flatten(0, 1)).backward()
    assert model.ssp.z[0].weight.grad is None or not model.ssp.z[0].weight.grad.any()
    assert any(p.grad is not None and p.grad.any() for p in model.mssm.parameters())
    assert any(p.grad is not None and p.grad.any() for p in model.encoder.parameters())
    for bad in ({"ssp_mask_imagined": True, "decode_state": False},
                {"ssp_mask_imagined": True, "ssp_detach_imagined": True}):
        with pytest.raises(ValueError, match="ssp_mask_imagined"):
            dataclasses.replace(debug_cfg, **bad)


def test_fuse_init_static_starts_as_b_hat_and_changes_nothing_else(debug_cfg):
    torch.manual_seed(0)
    default = build_world_model(debug_cfg)
    torch.manual_seed(0)
    static = build_world_model(dataclasses.replace(debug_cfg, ssp_fuse_init="static"))
    a, b = default.state_dict(), static.state_dict()
    assert [k for k in a if not torch.equal(a[k], b[k])] == ["ssp.fuse.weight", "ssp.fuse.bias"]
    c, ny, nx = static.ssp.fuse.out_channels, debug_cfg.grid.ny, debug_cfg.grid.nx
    state_bev, b_hat = torch.randn(2, c, ny, nx), torch.randn(2, c, ny, nx)
    torch.testing.assert_close(static.ssp.combine(state_bev, b_hat), b_hat)
    assert not torch.allclose(default.ssp.combine(state_bev, b_hat), b_hat)
    # the state BEV's weights start at zero but are trained: their gradient is not zero
    static.ssp.combine(state_bev, b_hat).square().sum().backward()
    assert static.ssp.fuse.weight.grad[:, :c].abs().sum() > 0
    with pytest.raises(ValueError, match="ssp_fuse_init"):
        dataclasses.replace(debug_cfg, ssp_fuse_init="identity")
    with pytest.raises(ValueError, match="ssp_fuse_init"):
        dataclasses.replace(debug_cfg, ssp=False, ssp_fuse_init="static")


def test_state_dropout_zeroes_the_state_bev_of_whole_clips_in_training_only(debug_cfg, synthetic_batch):
    cfg = dataclasses.replace(debug_cfg, ssp_frame="own")
    torch.manual_seed(0)
    full = build_world_model(cfg)
    dropped = build_world_model(dataclasses.replace(cfg, state_dropout=0.5))
    zeroed = build_world_model(dataclasses.replace(cfg, decode_state=False))
    dropped.load_state_dict(full.state_dict())
    zeroed.load_state_dict(full.state_dict())
    batch = synthetic_batch(cfg, batch_size=8)
    for model in (full, dropped, zeroed):
        model.train()
        for module in model.modules():  # z's BatchNorm would mix the clips of a batch: keep its running stats
            if isinstance(module, torch.nn.modules.batchnorm._BatchNorm):
                module.eval()
    dropped.frame_generator.manual_seed(3)
    kept = torch.rand(8, generator=torch.Generator().manual_seed(3)) >= 0.5
    assert 0 < int(kept.sum()) < 8  # this seed keeps some clips and drops others
    out, with_state, without = (_occupancy(m, batch) for m in (dropped, full, zeroed))
    torch.testing.assert_close(out[kept], with_state[kept])  # kept clips read m(h~, s) in every frame
    torch.testing.assert_close(out[~kept], without[~kept])  # dropped clips decode from b^ alone
    # eval always reads the state BEV
    dropped.eval()
    full.eval()
    with torch.no_grad():
        torch.testing.assert_close(_occupancy(dropped, batch), _occupancy(full, batch))
    for bad in (1.0, -0.1):
        with pytest.raises(ValueError, match="state_dropout"):
            dataclasses.replace(cfg, state_dropout=bad)
    with pytest.raises(ValueError, match="state_dropout"):
        dataclasses.replace(cfg, decode_state=False, state_dropout=0.5)
