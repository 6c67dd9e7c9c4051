"""One DriveWorld training step: wall time, FLOPs, MFU, peak memory and where the time goes.

A step is what the training loop does per batch: zero the gradients, forward under the chosen precision,
backward, AdamW update. FLOPs come from ``torch.utils.flop_counter.FlopCounterMode`` over forward + backward.
Not counted: the optimizer's element-wise work (as in every MFU convention), torchvision's deformable convolutions
and ``grid_sample`` (no formula), so the paper preset's MFU is a lower bound. The per-module breakdown is measured
on a separate, instrumented step because its hooks synchronise the device at every module boundary.
"""

from __future__ import annotations

import contextlib
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode
from torchvision.models.resnet import BasicBlock, Bottleneck

from driveworld import keys
from driveworld.classes import FREE
from driveworld.models.build import WorldModelConfig, build_world_model
from driveworld.models.losses import world_model_loss
from driveworld.models.view_transform import LiftSplatShoot
from driveworld.models.world_model import DriveWorld
from driveworld.sim.rig import build_rig
from driveworld.train.loop import checkpoint_backbone_blocks

from .peak import PeakMemory, median, synchronize, time_calls

# Breakdown categories -> module-name prefixes inside DriveWorld. The velocity head and Static Scene Propagation
# belong to the MSSM in the paper (Sec. 3.1); the occupancy head and policy are the decoders of Sec. 3.2.
CATEGORIES: dict[str, tuple[str, ...]] = {
    "backbone": ("encoder.backbone",),
    "neck": ("encoder.neck",),
    "view_transform": ("encoder.view_transform",),
    "bev_net": ("encoder.bev_net",),
    "mssm": ("mssm", "velocity_head", "ssp"),
    "decoders": ("state_decoder", "occupancy_head", "policy"),
    "prompts": ("prompt",),
}


def nuscenes_rig(num_cameras: int, image_size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Intrinsics (N, 3, 3) and cam2ego (N, 4, 4) of the first ``num_cameras`` nuScenes cameras, as the
    embedded world renders them, so the LSS frustum covers the grid as real data does."""
    h, w = image_size
    cams = [s for s in build_rig(w, h) if s.modality == "camera"][:num_cameras]
    intrinsics = torch.from_numpy(np.stack([c.intrinsic for c in cams])).float()
    cam2ego = torch.from_numpy(np.stack([c.sensor2ego for c in cams])).float()
    return intrinsics, cam2ego


def synthetic_batch(cfg: WorldModelConfig, batch_size: int, seed: int = 0, device: torch.device | None = None,
                    rig: tuple[torch.Tensor, torch.Tensor] | None = None,
                    car_layer: bool = False) -> dict[str, torch.Tensor]:
    """A clip batch with every key the world model reads, random content. ``rig``: (intrinsics (N, 3, 3),
    cam2ego (N, 4, 4)), by default the nuScenes rig; ``car_layer``: cars (class 4) scattered over the second
    height layer, above the random ground layer (the tests' clips)."""
    g = torch.Generator().manual_seed(seed)
    b, t, n = batch_size, cfg.observe_steps, cfg.num_cameras
    total = t + cfg.imagine_steps
    x, y, z = cfg.occ_size
    intrinsics, cam2ego = rig if rig is not None else nuscenes_rig(n, cfg.image_size)
    occ = torch.full((b, total, x, y, z), FREE)
    occ[..., 0] = torch.randint(0, FREE, (b, total, x, y), generator=g)
    if car_layer:
        occ[..., 1] = torch.where(torch.rand(b, total, x, y, generator=g) < 0.2, 4, FREE)
    boxes = torch.zeros(b, total, 8, 9)
    boxes[..., :2] = torch.rand(b, total, 8, 2, generator=g) * 60 - 30
    boxes[..., 7:9] = torch.randn(b, total, 8, 2, generator=g)
    labels = torch.randint(-1, 10, (b, total, 8), generator=g)
    batch = {
        keys.IMAGES: torch.randn(b, t, n, 3, *cfg.image_size, generator=g),
        keys.INTRINSICS: intrinsics.expand(b, t, n, 3, 3).clone(),
        keys.CAM2EGO: cam2ego.expand(b, t, n, 4, 4).clone(),
        keys.EGO2GLOBAL: torch.eye(4, dtype=torch.float64).expand(b, total, 4, 4).clone(),
        keys.TIMESTAMPS: torch.arange(total).expand(b, total) * 500_000,
        keys.ACTIONS: torch.randn(b, total, 2, generator=g),
        keys.OCC: occ,
        keys.OCC_MASK_CAMERA: torch.rand(b, total, x, y, z, generator=g) > 0.2,
        keys.OCC_MASK_LIDAR: torch.rand(b, total, x, y, z, generator=g) > 0.2,
        keys.FLOW: torch.randn(b, total, x, y, z, 2, generator=g),
        keys.HAS_FLOW: torch.ones(b, dtype=torch.bool),
        keys.BOXES: boxes,
        keys.BOX_LABELS: labels,
        keys.BOX_COUNT: (labels >= 0).sum(-1),
    }
    return batch if device is None else {k: v.to(device) for k, v in batch.items()}


def autocast(device: torch.device, dtype: str) -> contextlib.AbstractContextManager:
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=dtype == "bf16")


def enable_checkpointing(model: DriveWorld) -> list[str]:
    """What ``train.activation_checkpointing`` does to a model: every backbone residual block recomputed in
    backward (``train.loop.checkpoint_backbone_blocks``), which the encoder follows by checkpointing its view
    transform (LSS: depth net and pooling; BEVFormer: each camera map sampled on its own, ``models.bevformer``'s
    ``chunk``). Returns the names of what is checkpointed."""
    blocks = checkpoint_backbone_blocks(model)
    names = [name for name, m in model.encoder.backbone.named_modules() if isinstance(m, BasicBlock | Bottleneck)]
    return [f"encoder.backbone.{name}" for name in names[:blocks]] + ["encoder.view_transform"]


def _tensors(value: object) -> Iterator[torch.Tensor]:
    if isinstance(value, torch.Tensor):
        yield value
    elif isinstance(value, (tuple, list)):
        for v in value:
            yield from _tensors(v)
    elif isinstance(value, dict):
        for v in value.values():
            yield from _tensors(v)


class ModuleTimer:
    """Forward and backward seconds per category of ``CATEGORIES``.

    Forward: from a category's outermost module entry to its exit (nested calls and DriveWorld's direct calls of
    sub-modules, such as ``mssm.observe`` running ``mssm.prior``, count once). Backward has no module exit to
    observe, so it is a timeline: a gradient hook on each outermost output marks "this category's backward
    starts", and the time until the next mark goes to it. The first interval, from ``backward()`` to the first
    mark, is the loss's backward. Glue between modules (stacking, reshapes) lands in the category before it.
    """

    def __init__(self, model: nn.Module, device: torch.device) -> None:
        self.device = device
        self.forward: dict[str, float] = defaultdict(float)
        self.backward: dict[str, float] = defaultdict(float)
        self._depth: dict[str, int] = defaultdict(int)
        self._entered: dict[str, float] = {}
        self._mark: tuple[str, float] | None = None
        self._handles = []
        for name, module in model.named_modules():
            category = next((c for c, prefixes in CATEGORIES.items()
                             if any(name == p or name.startswith(p + ".") for p in prefixes)), None)
            if category is not None:
                self._handles.append(module.register_forward_pre_hook(self._enter(category)))
                self._handles.append(module.register_forward_hook(self._exit(category)))

    def now(self) -> float:
        synchronize(self.device)
        return time.perf_counter()

    def _enter(self, category: str) -> Callable:
        def hook(module: nn.Module, args: object) -> None:
            if self._depth[category] == 0:
                self._entered[category] = self.now()
            self._depth[category] += 1
        return hook

    def _exit(self, category: str) -> Callable:
        def hook(module: nn.Module, args: object, output: object) -> None:
            self._depth[category] -= 1
            if self._depth[category]:
                return
            self.forward[category] += self.now() - self._entered[category]
            for t in _tensors(output):
                if t.requires_grad:
                    t.register_hook(lambda grad: self.mark(category))
        return hook

    def mark(self, category: str) -> None:
        now = self.now()
        if self._mark is not None:
            self.backward[self._mark[0]] += now - self._mark[1]
        self._mark = (category, now)

    def close_backward(self) -> None:
        self.mark("")  # attributes the last interval; the empty label is never reported
        self._mark = None

    def remove(self) -> None:
        for h in self._handles:
            h.remove()


@dataclass
class Step:
    """A model, its optimizer and the batch, with the step the training loop runs."""

    model: DriveWorld
    optimizer: torch.optim.Optimizer
    batch: dict[str, torch.Tensor]
    device: torch.device
    dtype: str
    forward: Callable[[dict], tuple[torch.Tensor, dict]]

    def __call__(self) -> torch.Tensor:
        self.optimizer.zero_grad(set_to_none=True)
        with autocast(self.device, self.dtype):
            loss, _ = self.forward(self.batch)
        loss.backward()
        self.optimizer.step()
        return loss.detach()


def make_step(cfg: WorldModelConfig, batch_size: int, device: torch.device, dtype: str, *,
              checkpointing: bool = False, seed: int = 0) -> Step:
    torch.manual_seed(seed)
    model = build_world_model(cfg).to(device).train()
    if checkpointing:
        enable_checkpointing(model)
    optimizer = torch.optim.AdamW(model.parameters(), lr=2e-4)
    return Step(model, optimizer, synthetic_batch(cfg, batch_size, seed, device), device, dtype, model)


def count_flops(step: Step) -> tuple[float, dict[str, float]]:
    """FLOPs of one forward + backward, and forward FLOPs per category. The per-module split is taken from a
    separate forward (its graph is dropped): FlopCounterMode attributes backward ops to the wrong modules."""
    with autocast(step.device, step.dtype):
        counter = FlopCounterMode(display=False)
        with counter:
            loss, _ = step.model(step.batch)
            loss.backward()
        step.optimizer.zero_grad(set_to_none=True)
        forward = FlopCounterMode(display=False, depth=None)
        with forward:
            step.model(step.batch)
    per_module = {name.removeprefix(f"{type(step.model).__name__}."): sum(c.values())
                  for name, c in forward.get_flop_counts().items()}
    categories = {c: float(sum(per_module.get(p, 0) for p in prefixes)) for c, prefixes in CATEGORIES.items()}
    return float(counter.get_total_flops()), categories


def breakdown(step: Step, forward_flops: dict[str, float]) -> dict[str, object]:
    """Seconds per category on one instrumented step (``step_s``, slower than an untimed step by the hooks'
    synchronisation) and their shares of it, plus the loss (Eq. 3, timed around ``world_model_loss``), the
    optimizer update, and ``other``: the forward glue between modules that no category covers."""
    model = step.model
    timer = ModuleTimer(model, step.device)
    step.optimizer.zero_grad(set_to_none=True)
    start = timer.now()
    try:
        with autocast(step.device, step.dtype):
            outputs = model.predict(step.batch)
            loss_start = timer.now()
            loss, _ = world_model_loss(outputs, step.batch, model.loss_cfg, model.grid)
            timer.forward["loss"] += timer.now() - loss_start
        timer.mark("loss")
        loss.backward()
        timer.close_backward()
        update_start = timer.now()
        step.optimizer.step()
        end = timer.now()
    finally:
        timer.remove()
    total = end - start
    rows = {}
    for name in (*CATEGORIES, "loss"):
        f, b = timer.forward.get(name, 0.0), timer.backward.get(name, 0.0)
        rows[name] = {"s": f + b, "forward_s": f, "backward_s": b, "forward_gflop": forward_flops.get(name, 0.0) / 1e9}
    rows["optimizer"] = {"s": end - update_start, "forward_s": 0.0, "backward_s": 0.0, "forward_gflop": 0.0}
    other = max(total - sum(r["s"] for r in rows.values()), 0.0)
    rows["other"] = {"s": other, "forward_s": other, "backward_s": 0.0, "forward_gflop": 0.0}
    for row in rows.values():
        row["share"] = row["s"] / total
    return {"step_s": total, "modules": rows}


def time_step(step: Step, repeats: int, warmup: int) -> tuple[list[float], float]:
    """Seconds per step and the peak memory (GB) of the timed steps."""
    memory = PeakMemory(step.device)
    for _ in range(warmup):  # the first step also loads the prompt text encoder and fills the geometry cache
        step()
    memory.reset()
    times = time_calls(step, step.device, repeats, warmup=0)
    return times, memory.peak_gb()


def eval_pass(step: Step, repeats: int = 1, warmup: int = 1) -> dict[str, object]:
    """What ``pretrain.OccupancyEvaluator`` runs per batch -- ``predict`` and the loss on its outputs, eval mode,
    no_grad, the step's precision -- timed, with its peak memory (GB, as ``time_step``'s: on CUDA every tensor
    allocated, the weights and AdamW moments of the training process included; ``held_gb`` says how much of it
    that is). The BEVFormer encoder samples ``bevformer_chunk_cameras`` maps at a time there (0:
    ``EVAL_CHUNK_CAMERAS``)."""
    from driveworld.models.bevformer import BEVFormerEncoder
    from driveworld.models.view_transform import EVAL_CHUNK_CAMERAS

    model = step.model
    step.optimizer.zero_grad(set_to_none=True)  # as after a training step's update: no gradient is held

    def once() -> None:
        with torch.no_grad(), autocast(step.device, step.dtype):
            world_model_loss(model.predict(step.batch), step.batch, model.loss_cfg, model.grid)

    memory = PeakMemory(step.device)
    model.eval()
    try:
        for _ in range(warmup):
            once()
        synchronize(step.device)
        held = memory.current_gb()
        memory.reset()
        times = time_calls(once, step.device, repeats, warmup=0)
        peak = memory.peak_gb()
    finally:
        model.train()
    view = model.encoder.view_transform
    chunk = (view.chunk_cameras or EVAL_CHUNK_CAMERAS) if isinstance(view, BEVFormerEncoder) else None
    return {"step_s": median(times), "step_s_all": times, "peak_mem_gb": peak, "held_gb": held,
            "sca_chunk_cameras": chunk}


def bench_step(cfg: WorldModelConfig, batch_size: int, device: torch.device, dtype: str, *, repeats: int = 5,
               warmup: int = 2, compile_model: bool = False, checkpointing: bool = False, flops: bool = True,
               with_breakdown: bool = True, seed: int = 0) -> tuple[dict[str, object], Step]:
    """Time ``repeats`` training steps and measure their peak memory; FLOPs and the breakdown of the same model
    when asked. Returns the results and the step (for ``pooling_inputs``)."""
    step = make_step(cfg, batch_size, device, dtype, checkpointing=checkpointing, seed=seed)
    out: dict[str, object] = {}
    if compile_model:
        out["compile"] = _compile(step)
        if "error" in out["compile"]:  # time the eager step instead; the error says why
            step.forward = step.model
    times, peak_gb = time_step(step, repeats, warmup)
    step_s = median(times)
    # The minimum is the least disturbed step: on a shared machine it is the closer estimate of the model's cost.
    out.update(step_s=step_s, step_s_min=min(times), step_s_all=times, clips_per_s=batch_size / step_s,
               peak_mem_gb=peak_gb)
    if flops:
        total, forward_flops = count_flops(step)
        out.update(flops=total, achieved_flops_per_s=total / step_s)
        if with_breakdown:
            out["breakdown"] = breakdown(step, forward_flops)
    return out, step


def _compile(step: Step) -> dict[str, object]:
    """torch.compile the model's forward; the first compiled step is the compile time. One eager step runs first:
    it loads the task prompts' text encoder, which dynamo cannot trace. Failures are reported, not raised."""
    step()
    start = time.perf_counter()
    try:
        step.forward = torch.compile(step.model)
        step()
        synchronize(step.device)
    except Exception as err:  # any backend failure is a result to report, not a crash of the bench
        return {"error": f"{type(err).__name__}: {str(err).splitlines()[0][:300] if str(err) else ''}"}
    return {"compile_s": time.perf_counter() - start}


def pooling_inputs(step: Step) -> dict[str, object] | None:
    """The LSS geometry and shapes this step pools with, for ``compare.bench_pooling``; None for BEVFormer."""
    view = step.model.encoder.view_transform
    if not isinstance(view, LiftSplatShoot):
        return None
    captured: dict[str, object] = {}

    def hook(module: LiftSplatShoot, args: tuple, output: torch.Tensor) -> None:
        feats, intrinsics, cam2ego = args
        b, n, _, h, w = feats.shape
        captured.update(geometry=module.geometry(intrinsics, cam2ego, (h, w)), intrinsics=intrinsics.float(),
                        cam2ego=cam2ego.float(), depths=module.depths.float(), grid=module.grid,
                        shape=(b, n, module.num_bins, output.shape[1], h, w), dtype=output.dtype)

    handle = view.register_forward_hook(hook)
    batch = step.batch
    try:  # the clip's frames are flattened into the batch, as DriveWorld.predict does
        with torch.no_grad(), autocast(step.device, step.dtype):
            step.model.encoder(batch[keys.IMAGES].flatten(0, 1), batch[keys.INTRINSICS].flatten(0, 1),
                               batch[keys.CAM2EGO].flatten(0, 1))
    finally:
        handle.remove()
    return captured
