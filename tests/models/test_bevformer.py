"""The BEVFormer encoder (``models.bevformer``): shapes, gradients, temporal alignment, chunking, BEVFormer names."""

import dataclasses

import pytest
import torch

import driveworld.models.view_transform as vt
from driveworld.models.bevformer import BEVFormerEncoder
from driveworld.models.build import build_encoder, preset
from driveworld.models.neck import FPNNeck
from driveworld.models.view_transform import BEVGrid, scale_intrinsics
from driveworld.models.weights import bevformer_from_mmdet, bevformer_mmdet_state
from tests.models.conftest import camera_rig

GRID = BEVGrid(nx=16, ny=16)  # 5 m cells over [-40, 40]^2
C, N, LEVELS = 16, 3, 2


def _encoder(layers=2, perturb=True, seed=0, **kw):
    torch.manual_seed(seed)
    enc = BEVFormerEncoder(C, GRID, num_cams=N, num_layers=layers, num_heads=4, num_levels=LEVELS, num_heights=2,
                           num_points=4, temporal_points=2, **kw)
    if perturb:  # away from the zero init of offsets and attention, as after a training step
        with torch.no_grad():
            for name, p in enc.named_parameters():
                if "sampling_offsets.weight" in name or "attention_weights.weight" in name:
                    p.normal_(std=0.3)
    return enc


def _inputs(b=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    intrinsics, cam2ego = camera_rig(N, 32, 88)
    k = scale_intrinsics(intrinsics, 8).expand(b, N, 3, 3).clone()
    k[-1, :, 0, 0] *= 1.2  # a different rig per batch row, so chunks that span rows would show a mix-up
    feats = [torch.randn(b, N, C, 4, 11, generator=g).requires_grad_(),
             torch.randn(b, N, C, 2, 6, generator=g).requires_grad_()]
    return feats, k, cam2ego.expand(b, N, 4, 4)


def _weighted_grads(out, *inputs):
    weight = torch.randn(out.shape, generator=torch.Generator().manual_seed(1))
    return torch.autograd.grad((out * weight).sum(), inputs)


def test_neck_levels_halve_from_the_output_stride_and_keep_the_one_level_path():
    feats = [torch.randn(2, c, 64 // s, 128 // s) for c, s in ((8, 8), (16, 16), (32, 32))]
    torch.manual_seed(0)
    one = FPNNeck((8, 16, 32), (8, 16, 32), 12, 8)
    torch.manual_seed(0)
    four = FPNNeck((8, 16, 32), (8, 16, 32), 12, 8, num_outs=4)  # BEVFormer's: 3 backbone levels + 1 extra conv
    for name, t in one.state_dict().items():  # the first level's modules draw the same weights
        assert torch.equal(four.state_dict()[name], t), name
    outs = four(feats)
    assert [tuple(o.shape) for o in outs] == [(2, 12, 8, 16), (2, 12, 4, 8), (2, 12, 2, 4), (2, 12, 1, 2)]
    torch.testing.assert_close(outs[0], one(feats))


def test_output_shape_and_gradients_reach_every_parameter():
    enc = _encoder()
    feats, k, e = _inputs()
    prev = torch.randn(2, C, GRID.ny, GRID.nx)
    out = enc(feats, k, e, prev, torch.eye(4).expand(2, 4, 4))
    assert out.shape == (2, C, GRID.ny, GRID.nx)
    out.square().mean().backward()
    missing = [n for n, p in enc.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing
    assert all(f.grad.abs().sum() > 0 for f in feats)


def test_zero_initialised_offsets_and_attention_weights_get_gradients():
    enc = _encoder(perturb=False)
    zero = {n: p for n, p in enc.named_parameters() if n.endswith(("sampling_offsets.weight",
                                                                   "attention_weights.weight"))}
    assert len(zero) == 4 * 2 and all(not p.any() for p in zero.values())  # BEVFormer's init
    feats, k, e = _inputs()
    enc(feats, k, e).square().mean().backward()
    assert all(p.grad.abs().sum() > 0 for p in zero.values())


def test_aligned_previous_bev_equals_the_current_one_on_the_overlap():
    """The ego drove 2 cells forward (+x) and 1 cell left (+y): a world point at current (x, y) was at
    (x + 2 dx, y + dy) before, so the previous BEV is the current one moved by (+1, +2) cells (iy, ix)."""
    enc = _encoder()
    with torch.no_grad():  # temporal offsets from the ring bias only: sampling reaches 2 cells (+1 bilinear)
        for layer in enc.encoder["layers"]:
            layer.attentions[0].sampling_offsets.weight.zero_()
    cur = torch.randn(2, C, GRID.ny, GRID.nx)
    prev = torch.zeros_like(cur)
    prev[..., 1:, 2:] = cur[..., :-1, :-2]  # prev[iy + 1, ix + 2] = cur[iy, ix]
    cur2prev = torch.eye(4).repeat(2, 1, 1)
    cur2prev[:, 0, 3], cur2prev[:, 1, 3] = 2 * GRID.dx, GRID.dy
    aligned = enc.align_prev_bev(prev, cur2prev)
    torch.testing.assert_close(aligned[..., :-1, :-2], cur[..., :-1, :-2])
    assert not aligned[..., -1, :].any() and not aligned[..., :, -2:].any()  # cells the previous frame did not see

    feats, k, e = _inputs()
    with torch.no_grad():
        same = enc(feats, k, e, cur, torch.eye(4).expand(2, 4, 4))
        moved = enc(feats, k, e, prev, cur2prev)
        unaligned = enc(feats, k, e, prev, torch.eye(4).expand(2, 4, 4))
        first = enc(feats, k, e)
    # outputs agree wherever the temporal samples stay on the overlap
    inner = (..., slice(0, GRID.ny - 6), slice(0, GRID.nx - 7))
    torch.testing.assert_close(moved[inner], same[inner], atol=1e-5, rtol=1e-5)
    assert (unaligned[inner] - same[inner]).abs().max() > 1e-2  # the ego motion matters
    assert (first - same).abs().max() > 1e-2  # and so does the previous BEV


def test_first_frame_is_the_query_queued_with_itself():
    """BEVFormer's TSA without a previous BEV attends to (query, query); in layer 0 the query is the BEV queries,
    so one layer equals being handed those queries as the (aligned) previous BEV; later layers use their own."""
    feats, k, e = _inputs()
    eye = torch.eye(4).expand(2, 4, 4)
    for layers in (1, 2):
        enc = _encoder(layers=layers)
        q0 = enc.bev_embedding.weight.detach().t().reshape(1, C, GRID.ny, GRID.nx).expand(2, -1, -1, -1)
        with torch.no_grad():
            none, given = enc(feats, k, e), enc(feats, k, e, q0, eye)
        if layers == 1:
            torch.testing.assert_close(none, given, atol=1e-5, rtol=1e-5)
        else:
            assert (none - given).abs().max() > 1e-3
    with pytest.raises(ValueError, match="go together"):
        enc(feats, k, e, q0)


@pytest.mark.parametrize("chunk", [1, 2, 4])
def test_chunked_equals_the_whole_path_with_gradients(chunk):
    enc = _encoder()
    feats, k, e = _inputs()
    prev, cur2prev = torch.randn(2, C, GRID.ny, GRID.nx), torch.eye(4).expand(2, 4, 4)
    whole = enc(feats, k, e, prev, cur2prev)
    enc.chunk_cameras = chunk  # 4 does not divide B * N = 6 and its chunks span batch rows
    chunked = enc(feats, k, e, prev, cur2prev)
    torch.testing.assert_close(chunked, whole)
    params = [*feats, *enc.parameters()]
    for got, want in zip(_weighted_grads(chunked, *params), _weighted_grads(whole, *params), strict=True):
        torch.testing.assert_close(got, want)
    with torch.no_grad():
        torch.testing.assert_close(enc(feats, k, e, prev, cur2prev), whole.detach())


def test_checkpointing_samples_one_camera_at_a_time_and_eval_chunks(monkeypatch):
    enc = _encoder()
    feats, k, e = _inputs(b=1)
    whole = enc(feats, k, e)
    calls: list[int] = []
    original = vt._sample_and_weigh

    def counting(maps, *args):
        calls.append(maps.shape[0])
        return original(maps, *args)

    monkeypatch.setattr(vt, "_sample_and_weigh", counting)
    heads = 4  # every call samples one level of (maps x heads) per-head maps
    checkpointed = enc(feats, k, e, checkpointing=True)
    tsa, sca = [2 * heads] * 1, [heads] * (N * LEVELS)  # TSA: the queue of 2 BEVs; SCA: one camera, each level
    assert calls == (tsa + sca) * 2
    calls.clear()
    checkpointed.sum().backward()
    assert calls == (sca + tsa) * 2  # each chunk (and the temporal sampling) recomputed in backward
    torch.testing.assert_close(checkpointed, whole)
    calls.clear()
    with torch.no_grad():
        enc.eval()(feats, k, e)
    assert calls == (tsa + [vt.EVAL_CHUNK_CAMERAS * heads] * (N * LEVELS // vt.EVAL_CHUNK_CAMERAS)) * 2


def test_encoder_passes_the_previous_bev_and_lss_refuses_it():
    cfg = preset("debug")
    lss = build_encoder(cfg.encoder, cfg.grid)
    images = torch.randn(1, cfg.num_cameras, 3, *cfg.image_size)
    k, e = camera_rig(cfg.num_cameras, *cfg.image_size)
    k, e = k[None], e[None]
    assert not lss.temporal
    with pytest.raises(ValueError, match="no temporal self-attention"):
        lss(images, k, e, prev_bev=torch.zeros(1, 32, 25, 25), cur2prev=torch.eye(4)[None])
    enc_cfg = dataclasses.replace(cfg.encoder, view_transform="bevformer", feature_levels=3, bevformer_layers=1)
    torch.manual_seed(0)
    bev = build_encoder(enc_cfg, cfg.grid, cfg.num_cameras)
    assert bev.temporal and bev.neck.num_outs == 3
    first = bev(images, k, e)
    assert first.shape == (1, enc_cfg.channels, cfg.grid.ny, cfg.grid.nx)
    second = bev(images, k, e, prev_bev=first, cur2prev=torch.eye(4)[None])
    assert second.shape == first.shape and not torch.allclose(second, first)


def bevformer_keys(layers, channels, heads, levels, points, temporal_points, ffn, bev_h, bev_w, cams):
    """The encoder part of a BEVFormer checkpoint, from its sources (projects/mmdet3d_plugin/bevformer):
    BEVFormerHead's ``bev_embedding`` and ``positional_encoding`` (mmdet's LearnedPositionalEncoding,
    num_feats = C / 2), PerceptionTransformer's ``level_embeds`` / ``cams_embeds``, and per BEVFormerLayer
    TemporalSelfAttention (num_bev_queue 2, num_levels 1), SpatialCrossAttention around MSDeformableAttention3D,
    mmcv's FFN and three LayerNorms."""
    head, tr = "pts_bbox_head.", "pts_bbox_head.transformer."
    keys = {head + "bev_embedding.weight": (bev_h * bev_w, channels),
            head + "positional_encoding.row_embed.weight": (bev_h, channels // 2),
            head + "positional_encoding.col_embed.weight": (bev_w, channels // 2),
            tr + "level_embeds": (levels, channels), tr + "cams_embeds": (cams, channels)}
    for i in range(layers):
        p = f"{tr}encoder.layers.{i}."
        linears = {"attentions.0.sampling_offsets": (2 * heads * 1 * temporal_points * 2, 2 * channels),
                   "attentions.0.attention_weights": (2 * heads * 1 * temporal_points, 2 * channels),
                   "attentions.0.value_proj": (channels, channels), "attentions.0.output_proj": (channels, channels),
                   "attentions.1.deformable_attention.sampling_offsets": (heads * levels * points * 2, channels),
                   "attentions.1.deformable_attention.attention_weights": (heads * levels * points, channels),
                   "attentions.1.deformable_attention.value_proj": (channels, channels),
                   "attentions.1.output_proj": (channels, channels),
                   "ffns.0.layers.0.0": (ffn, channels), "ffns.0.layers.1": (channels, ffn)}
        for name, shape in linears.items():
            keys[p + name + ".weight"], keys[p + name + ".bias"] = shape, shape[:1]
        for j in range(3):
            keys[f"{p}norms.{j}.weight"] = keys[f"{p}norms.{j}.bias"] = (channels,)
    return keys


def test_mmdet_names_are_bevformers_and_round_trip():
    """BEVFormer base's sizes (256 channels, 8 heads, 4 levels, 8 + 4 points, FFN 512, 6 cameras) on a small
    BEV and two layers: the names and shapes are those of a BEVFormer checkpoint's encoder."""
    grid = BEVGrid(nx=6, ny=5)
    enc = BEVFormerEncoder(256, grid, num_cams=6, num_layers=2)
    mm = bevformer_mmdet_state(enc.state_dict())
    assert {k: tuple(v.shape) for k, v in mm.items()} == bevformer_keys(2, 256, 8, 4, 8, 4, 512, 5, 6, 6)
    back = BEVFormerEncoder(256, grid, num_cams=6, num_layers=2)
    mm["pts_bbox_head.transformer.decoder.layers.0.norms.0.weight"] = torch.ones(256)  # not ours: left out
    back.load_state_dict(bevformer_from_mmdet(mm), strict=True)
    assert all(torch.equal(back.state_dict()[k], v) for k, v in enc.state_dict().items())
    with pytest.raises(ValueError, match="not a BEVFormer encoder tensor"):
        bevformer_mmdet_state({"value.weight": torch.zeros(1)})
