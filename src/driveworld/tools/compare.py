"""Fast paths against their references, and our modules against published peers at the peers' settings.

* BEV pooling: the model's path (``view_transform.bev_pool``: frustum -> point, pixel and pillar indices
  precomputed while the rig repeats, gathers + a segment sum, explicit backward, after BEVPoolv2) against
  ``autograd_bev_pool`` (the model's path before issue #9: the same forward, differentiated by autograd) and
  ``naive_bev_pool`` (geometry recomputed every call, the full depth x context outer product of every frustum
  point scattered, out-of-grid points into a dump row).
* ``compare_sca``: memory of a BEVFormer spatial cross-attention sampling all camera maps at once and one at a time.
* ``compare_lss``: our encoder (neck + LSS view transform) at lift-splat-shoot's setting.
* ``compare_rssm``: our MSSM at MILE's RSSM sizes against ``MinimalRSSM``, a reference written to those sizes.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import torch
import torch.nn.functional as F
import torchvision
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from driveworld.bench.peak import DTYPES, PeakMemory, median, synchronize, time_interleaved
from driveworld.bench.step import Step, autocast, nuscenes_rig
from driveworld.models import view_transform
from driveworld.models.bevformer import BEVFormerEncoder
from driveworld.models.build import EncoderConfig, build_encoder
from driveworld.models.encoder import BEVEncoder
from driveworld.models.losses import balanced_kl, gaussian_kl
from driveworld.models.mssm import MSSM, Gaussian
from driveworld.models.neck import FPNNeck
from driveworld.models.view_transform import (
    BEVGrid,
    LiftSplatShoot,
    PoolGeometry,
    bev_pool,
    frustum_points,
    project_references,
    scale_intrinsics,
)


def naive_bev_pool(depth: torch.Tensor, context: torch.Tensor, intrinsics: torch.Tensor, cam2ego: torch.Tensor,
                   depths: torch.Tensor, grid: BEVGrid) -> torch.Tensor:
    """Reference LSS pooling. depth (B, N, D, h, w), context (B, N, C, h, w), feature-scale intrinsics
    (B, N, 3, 3), cam2ego (B, N, 4, 4), bin depths (D,) -> (B, C, Y, X) in context's dtype, accumulated in
    float32 as ``bev_pool``."""
    b, n, d, h, w = depth.shape
    c = context.shape[2]
    points = frustum_points(intrinsics, cam2ego, (h, w), depths).reshape(b, -1, 3)
    ix = torch.floor((points[..., 0] - grid.x_range[0]) / grid.dx).long()
    iy = torch.floor((points[..., 1] - grid.y_range[0]) / grid.dy).long()
    z = points[..., 2]
    valid = ((ix >= 0) & (ix < grid.nx) & (iy >= 0) & (iy < grid.ny)
             & (z >= grid.z_range[0]) & (z < grid.z_range[1]))
    cells = grid.ny * grid.nx
    batch = torch.arange(b, device=depth.device)[:, None]
    rank = torch.where(valid, batch * cells + iy * grid.nx + ix, b * cells)  # b * cells: the dump row
    src = depth.float()[:, :, :, None] * context.float()[:, :, None]  # (B, N, D, C, h, w)
    src = src.permute(0, 1, 2, 4, 5, 3).reshape(-1, c)
    bev = src.new_zeros(b * cells + 1, c).index_add_(0, rank.reshape(-1), src)[:-1]
    return bev.view(b, grid.ny, grid.nx, c).permute(0, 3, 1, 2).contiguous().to(context.dtype)


def autograd_bev_pool(depth: torch.Tensor, context: torch.Tensor, geometry: PoolGeometry,
                      grid: BEVGrid) -> torch.Tensor:
    """The model's pooling before issue #9: (B, N, D, h, w), (B, N, C, h, w) -> (B, C, Y, X), the same gathers
    and ``index_add_`` as ``bev_pool`` but the pixel index derived per call and the backward left to autograd
    (whose gather backward is a serial ``index_put_`` with accumulation on CPU)."""
    b, n, d, h, w = depth.shape
    c = context.shape[2]
    p = geometry.point_index
    pixel = torch.div(p, d * h * w, rounding_mode="floor") * (h * w) + p % (h * w)
    ctx = context.permute(0, 1, 3, 4, 2).reshape(-1, c)
    src = depth.reshape(-1)[p, None].float() * ctx[pixel].float()
    bev = src.new_zeros(b * grid.ny * grid.nx, c).index_add_(0, geometry.ranks, src)
    return bev.view(b, grid.ny, grid.nx, c).permute(0, 3, 1, 2).contiguous().to(context.dtype)


def bench_pooling(inputs: dict, device: torch.device, repeats: int = 10) -> dict[str, float]:
    """Forward + backward seconds of the three poolings on the captured shapes and geometry of a training step
    (random depth and context), and the largest output deviation from the naive reference. ``autograd`` is the
    model's path before issue #9, ``model`` the one it uses now."""
    b, n, d, c, h, w = inputs["shape"]
    g = torch.Generator().manual_seed(0)
    depth = torch.rand(b, n, d, h, w, generator=g).softmax(2).to(device, inputs["dtype"]).requires_grad_()
    context = torch.randn(b, n, c, h, w, generator=g).to(device, inputs["dtype"]).requires_grad_()
    geometry, grid = inputs["geometry"], inputs["grid"]
    runs: dict[str, Callable[[], torch.Tensor]] = {
        "naive": lambda: naive_bev_pool(depth, context, inputs["intrinsics"], inputs["cam2ego"],
                                        inputs["depths"], grid),
        "autograd": lambda: autograd_bev_pool(depth, context, geometry, grid),
        "model": lambda: bev_pool(depth, context, geometry, grid),
    }
    reference = runs["naive"]().float()  # every path rounds to the input dtype last, so equal means equal
    out: dict[str, float] = {"points": float(b * n * d * h * w), "pooled_points": float(geometry.ranks.numel())}

    def fwd_bwd(run: Callable[[], torch.Tensor]) -> Callable[[], None]:
        def call() -> None:
            depth.grad = context.grad = None
            run().float().sum().backward()
        return call

    seconds = time_interleaved({name: fwd_bwd(run) for name, run in runs.items()}, device, repeats)
    for name, run in runs.items():
        out[f"{name}_s"] = seconds[name]
        out[f"{name}_max_abs_diff"] = (run().float() - reference).abs().max().item()
    out["model_speedup_vs_naive"] = out["naive_s"] / out["model_s"]
    out["model_speedup_vs_autograd"] = out["autograd_s"] / out["model_s"]
    return out


def pooling_step_ab(step: Step, repeats: int = 5, warmup: int = 1) -> dict[str, float]:
    """Whole training steps of one LSS model, alternating the model's pooling ("model") with the one it replaced
    (``autograd_bev_pool``, "before"), timed round-robin (``time_interleaved``) so the machine's load hits both
    alike: the pooling's before/after at the level of the step. Median seconds of each and their ratio."""
    if not isinstance(step.model.encoder.view_transform, LiftSplatShoot):
        raise ValueError("pooling_step_ab needs an LSS view transform")

    def with_pool(pool: Callable) -> Callable[[], None]:
        def call() -> None:
            saved, view_transform.bev_pool = view_transform.bev_pool, pool
            try:
                step()
            finally:
                view_transform.bev_pool = saved
        return call

    seconds = time_interleaved({"before": with_pool(autograd_bev_pool), "model": with_pool(bev_pool)},
                               step.device, repeats, warmup)
    return {"before_step_s": seconds["before"], "model_step_s": seconds["model"],
            "step_speedup": seconds["before"] / seconds["model"], "repeats": repeats}


# ------------------------------------------------------------------------------- BEVFormer-style sampling
def compare_sca(device: torch.device, bev: int = 100, channels: int = 256, cameras: int = 6, frames: int = 1,
                feature_hw: tuple[int, int] = (56, 100), heights: int = 4, points: int = 8, repeats: int = 2,
                paths: tuple[str, ...] = ("whole", "chunked")) -> dict[str, object]:
    """Peak memory and seconds of forward + backward of one paper-preset spatial cross-attention on one feature
    level (``frames`` x six cameras, features at 1/16 of 900 x 1600, ``bev`` x ``bev`` queries, 8 heads of
    ``points`` samples around ``heights`` reference points each) on the nuScenes rig: "whole" samples the B * N
    maps at once, "chunked" one at a time under checkpointing (the model's ``chunk=1``, what activation
    checkpointing uses). ``sampling_tensor_gb``: the size of the whole path's (B * N, C, Q, P) float32
    samples, which its weighted sum keeps for backward."""
    unknown = set(paths) - {"whole", "chunked"}
    if unknown or not paths:
        raise ValueError(f"paths must be among 'whole', 'chunked', got {paths}")
    grid = BEVGrid(nx=bev, ny=bev)
    encoder = BEVFormerEncoder(channels, grid, cameras, num_layers=1, num_levels=1, num_heights=heights,
                               num_points=points).to(device).train()
    layer = encoder.encoder["layers"][0].attentions[1]
    att = layer.deformable_attention
    nn.init.normal_(att.sampling_offsets.weight, std=0.01)  # non-trivial offsets and weights: the paths can differ
    nn.init.normal_(att.attention_weights.weight, std=0.01)
    intrinsics, cam2ego = nuscenes_rig(cameras, (900, 1600))
    k = scale_intrinsics(intrinsics, 16).expand(frames, -1, -1, -1).to(device)
    ref, visible = project_references(encoder.references, k, cam2ego.expand(frames, -1, -1, -1).to(device),
                                      feature_hw)
    refs, visible = [ref], visible.any(dim=-1)
    g = torch.Generator().manual_seed(0)
    value = torch.randn(frames, cameras, channels, *feature_hw, generator=g).to(device).requires_grad_()
    query = encoder.bev_embedding.weight[None].expand(frames, -1, -1)
    pos = encoder.positional_encoding().detach()
    chunks = {"whole": 0, "chunked": 1}
    memory = PeakMemory(device)
    maps, queries = frames * cameras, bev * bev
    out: dict[str, object] = {"setting": {"bev": [bev, bev], "channels": channels, "cameras": cameras,
                                          "frames": frames, "feature_hw": list(feature_hw),
                                          "points": points},
                              "sampling_tensor_gb": maps * channels * queries * points * 4 / 1e9}
    results = {}
    for name in paths:
        def fwd_bwd(chunk: int = chunks[name]) -> torch.Tensor:
            layer.zero_grad(set_to_none=True)
            value.grad = None
            result = layer(query, pos, [value], refs, visible, chunk=chunk)
            result.square().mean().backward()
            return result.detach()

        memory.reset()
        base = memory.current_gb()
        seconds = []
        for _ in range(repeats):
            start = time.perf_counter()
            results[name] = fwd_bwd()
            synchronize(device)
            seconds.append(time.perf_counter() - start)
        out[name] = {"fwd_bwd_s": median(seconds), "peak_gb": memory.peak_gb() - base}
    if len(paths) > 1:
        out["max_abs_diff"] = (results["whole"] - results["chunked"]).abs().max().item()
    return out


def _forward_gflop(fn: Callable[[], torch.Tensor]) -> float:
    """Forward GFLOP only: FlopCounterMode's backward formula ignores conv groups, so it counts EfficientNet's
    depthwise backward ~20x too high."""
    counter = FlopCounterMode(display=False)
    with counter:
        fn()
    return counter.get_total_flops() / 1e9


# --------------------------------------------------------------------------------------- lift-splat-shoot
LSS_GRID = BEVGrid(x_range=(-50.0, 50.0), y_range=(-50.0, 50.0), z_range=(-10.0, 10.0), nx=200, ny=200)


class EfficientNetTrunk(nn.Module):
    """torchvision EfficientNet-b0 (random init) as LSS uses it: stride-16 (112 ch) and stride-32 (320 ch)
    features, in our backbone's list-of-levels interface so ``FPNNeck`` fuses them."""

    out_channels = (112, 320)
    out_strides = (16, 32)

    def __init__(self) -> None:
        super().__init__()
        features = torchvision.models.efficientnet_b0(weights=None).features
        self.to_16, self.to_32 = features[:6], features[6:8]

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        s16 = self.to_16(x)
        return [s16, self.to_32(s16)]


def lss_encoder(trunk: str, channels: int = 64, depth_bins: tuple[float, float, float] = (4.0, 45.0, 1.0),
                grid: BEVGrid = LSS_GRID) -> BEVEncoder:
    """Our encoder at stride 16 with C = 64 and LSS's depth bins on ``trunk`` "efficientnet_b0" or "resnet18"."""
    if trunk == "resnet18":
        return build_encoder(EncoderConfig(depth=18, channels=channels, stride=16, depth_bins=depth_bins), grid)
    if trunk != "efficientnet_b0":
        raise ValueError(f"trunk must be 'efficientnet_b0' or 'resnet18', got {trunk!r}")
    backbone = EfficientNetTrunk()
    neck = FPNNeck(backbone.out_channels, backbone.out_strides, channels, 16)
    return BEVEncoder(backbone, neck, LiftSplatShoot(channels, channels, grid, depth_bins), 16)


def compare_lss(device: torch.device, image_size: tuple[int, int] = (128, 352), num_cameras: int = 6,
                batch_size: int = 1, trunks: tuple[str, ...] = ("efficientnet_b0", "resnet18"),
                grid: BEVGrid = LSS_GRID, repeats: int = 5) -> dict[str, object]:
    """Forward + backward seconds (fp32) of encoder + 1x1 BEV head + BCE, per trunk, at LSS's setting."""
    intrinsics, cam2ego = nuscenes_rig(num_cameras, image_size)
    images = torch.randn(batch_size, num_cameras, 3, *image_size, device=device)
    k = intrinsics.expand(batch_size, -1, -1, -1).to(device)
    e = cam2ego.expand(batch_size, -1, -1, -1).to(device)
    target = (torch.rand(batch_size, 1, grid.ny, grid.nx, device=device) > 0.9).float()
    results: dict[str, object] = {"setting": {"cameras": num_cameras, "image_size": list(image_size),
                                              "depth_bins_m": [4.0, 45.0, 1.0], "bev": [grid.ny, grid.nx],
                                              "cell_m": grid.dx, "batch_size": batch_size, "dtype": "fp32"}}
    runs = {}
    for trunk in trunks:
        torch.manual_seed(0)
        encoder = lss_encoder(trunk, grid=grid).to(device).train()
        head = nn.Conv2d(64, 1, 1).to(device)

        def loss(encoder: BEVEncoder = encoder, head: nn.Module = head) -> torch.Tensor:
            return F.binary_cross_entropy_with_logits(head(encoder(images, k, e)), target)

        def fwd_bwd(encoder: BEVEncoder = encoder, loss: Callable[[], torch.Tensor] = loss) -> None:
            encoder.zero_grad(set_to_none=True)
            loss().backward()

        runs[trunk] = fwd_bwd
        results[trunk] = {"params_m": sum(p.numel() for p in encoder.parameters()) / 1e6,
                          "forward_gflop": _forward_gflop(loss)}
    for trunk, seconds in time_interleaved(runs, device, repeats).items():
        results[trunk]["fwd_bwd_s"] = seconds
    return results


# ------------------------------------------------------------------------------------------------- RSSM
class MinimalRSSM(nn.Module):
    """Reference recurrent state-space model at MILE's sizes: s_{t-1} -> linear -> GRU(h), actions embedded to
    64-d, prior MLP(h, a) and posterior MLP(h, x, a) -> diagonal Gaussians with std = softplus + min_std.

    forward: embeddings (B, T, E), actions (B, T, A) -> sum over t of the mean KL(posterior || prior).
    """

    def __init__(self, embed_dim: int, hidden_dim: int, state_dim: int, action_dim: int = 2,
                 action_embed: int = 64, min_std: float = 0.1) -> None:
        super().__init__()
        self.hidden_dim, self.state_dim, self.min_std = hidden_dim, state_dim, min_std
        self.pre_gru = nn.Sequential(nn.Linear(state_dim, hidden_dim), nn.LeakyReLU())
        self.gru = nn.GRUCell(hidden_dim, hidden_dim)
        self.prior_action = nn.Sequential(nn.Linear(action_dim, action_embed), nn.LeakyReLU())
        self.posterior_action = nn.Sequential(nn.Linear(action_dim, action_embed), nn.LeakyReLU())
        prior_in, post_in = hidden_dim + action_embed, hidden_dim + embed_dim + action_embed
        self.prior = nn.Sequential(nn.Linear(prior_in, prior_in), nn.LeakyReLU(), nn.Linear(prior_in, 2 * state_dim))
        self.posterior = nn.Sequential(nn.Linear(post_in, post_in), nn.LeakyReLU(),
                                       nn.Linear(post_in, 2 * state_dim))

    def _gaussian(self, out: torch.Tensor) -> Gaussian:
        mean, raw = out.chunk(2, dim=-1)
        return Gaussian(mean, F.softplus(raw) + self.min_std)

    def forward(self, embeddings: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        b, steps = embeddings.shape[:2]
        h = embeddings.new_zeros(b, self.hidden_dim)
        s = embeddings.new_zeros(b, self.state_dim)
        kl = embeddings.new_zeros(())
        for t in range(steps):
            a = actions[:, t - 1] if t else torch.zeros_like(actions[:, 0])
            h = self.gru(self.pre_gru(s), h)
            prior = self._gaussian(self.prior(torch.cat([h, self.prior_action(a)], -1)))
            post = self._gaussian(self.posterior(torch.cat([h, embeddings[:, t], self.posterior_action(a)], -1)))
            s = post.sample()
            kl = kl + gaussian_kl(post, prior).mean()
        return kl


def _mssm_kl(mssm: MSSM, embeddings: torch.Tensor, actions: torch.Tensor, velocity: torch.Tensor) -> torch.Tensor:
    """Observe every step (as the reference does) and sum Eq. 3's balanced KL with free nats."""
    b, steps = embeddings.shape[:2]
    state = mssm.initial(b, embeddings.device)
    reset = torch.ones(b, dtype=torch.bool, device=embeddings.device)
    kl = embeddings.new_zeros(())
    for t in range(steps):
        a = actions[:, t - 1] if t else torch.zeros_like(actions[:, 0])
        state, post, prior = mssm.observe(embeddings[:, t], a, state, reset=reset if t == 0 else None,
                                          velocity=velocity[:, t] if mssm.mln is not None else None)
        kl = kl + balanced_kl(post, prior, 0.75, 1.0).mean()
    return kl


def compare_rssm(device: torch.device, hidden_dim: int = 1024, state_dim: int = 512, embed_dim: int = 512,
                 batch_size: int = 4, steps: int = 8, dtypes: tuple[str, ...] = ("fp32", "bf16"),
                 repeats: int = 9) -> dict[str, object]:
    """Forward + backward seconds (KL loss) of the reference and of our MSSM with and without the Dynamic
    Memory Bank and MLN (without both it is the RSSM row of Tab. 1). The MSSM's BEV embedding net is skipped:
    both models get the same x_t."""
    g = torch.Generator().manual_seed(0)
    embeddings = torch.randn(batch_size, steps, embed_dim, generator=g).to(device)
    actions = torch.randn(batch_size, steps, 2, generator=g).to(device)
    velocity = torch.randn(batch_size, steps, 16, 2, generator=g).to(device)
    torch.manual_seed(0)
    models: dict[str, tuple[nn.Module, Callable[[nn.Module], torch.Tensor]]] = {
        "reference_rssm": (MinimalRSSM(embed_dim, hidden_dim, state_dim), lambda m: m(embeddings, actions)),
        "mssm": (MSSM(8, (4, 4), embed_dim=embed_dim, hidden_dim=hidden_dim, state_dim=state_dim, num_objects=16),
                 lambda m: _mssm_kl(m, embeddings, actions, velocity)),
        "mssm_no_dmb_mln": (MSSM(8, (4, 4), embed_dim=embed_dim, hidden_dim=hidden_dim, state_dim=state_dim,
                                 dmb=False, mln=False), lambda m: _mssm_kl(m, embeddings, actions, velocity)),
    }
    unknown = set(dtypes) - set(DTYPES)
    if unknown:
        raise ValueError(f"dtypes must be among {sorted(DTYPES)}, got {sorted(unknown)}")
    results: dict[str, object] = {"setting": {"hidden": hidden_dim, "state": state_dim, "embed": embed_dim,
                                              "batch_size": batch_size, "steps": steps}}
    runs = {}
    for name, (model, loss_fn) in models.items():
        model = model.to(device).train()
        results[name] = {"params_m": sum(p.numel() for p in model.parameters()) / 1e6}
        for dtype in dtypes:
            def fwd_bwd(model: nn.Module = model, loss_fn: Callable = loss_fn, dtype: str = dtype) -> None:
                model.zero_grad(set_to_none=True)
                with autocast(device, dtype):
                    loss = loss_fn(model)
                loss.backward()

            runs[name, dtype] = fwd_bwd
        results[name]["forward_gflop"] = _forward_gflop(lambda model=model, loss_fn=loss_fn: loss_fn(model))
    for (name, dtype), seconds in time_interleaved(runs, device, repeats).items():
        results[name][f"{dtype}_s"] = seconds
    return results
