"""Downstream model (paper Sec. 3.6): the pre-trained BEV encoder and Task Prompts, fine-tuned with task heads.

"During fine-tuning, both the encoder and decoder with Task Prompts are trained simultaneously": the encoder,
the prompt network and every head learn. Prompt conditioning follows the supplementary "Task Prompt": before
each head, the BEV features get that task's prompt map q(g(p_text)) (C, Y, X) added, the same operation the
world model applies before its occupancy decoder, so the pre-trained prompt network transfers unchanged.

Frames: the heads read the BEV of the last observed frame, whose labels the detection, mapping, motion,
occupancy and planning targets describe, and, when tracking is enabled, the BEV of every observed frame:
tracking runs the detection head with the "tracking" prompt on every observed frame (trained on each frame's
boxes) and ``eval.downstream`` links those detections over time with ``heads.tracking``. With
``DownstreamConfig.temporal`` (the default) the BEV of frame t is temporal, from frames <= t (``models.temporal``:
BEVFormer's chained temporal self-attention for an encoder that has it, BEVDet4D's ego-motion-aligned fusion
otherwise), so velocities, forecasts and plans see motion; ``temporal=false`` is the single-frame baseline.

The tasks form a cascade, as in UniAD: tracking and motion need detection (motion forecasts detected agents at
evaluation), occupancy needs detection and motion (its instances are forecast agents). ``DownstreamConfig``
checks this. ``load_pretrained`` moves a pre-training checkpoint's encoder and prompt weights in and logs
which tensors were loaded, which are missing and which were not used.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from driveworld import keys
from driveworld.models import weights
from driveworld.models.build import WorldModelConfig, build_encoder
from driveworld.models.encoder import BEVEncoder
from driveworld.models.heads.detection import DetectionHead, Detections
from driveworld.models.heads.mapping import MappingHead
from driveworld.models.heads.motion import MotionHead
from driveworld.models.heads.occupancy import FutureOccupancyHead, assign_instances, future_instances, is_vehicle
from driveworld.models.heads.planning import PlanningHead
from driveworld.models.prompt import TaskPrompt
from driveworld.models.temporal import TemporalFusion, encode_chained, encode_fused, encode_single
from driveworld.models.view_transform import BEVGrid

log = logging.getLogger(__name__)

TASKS = ("detection", "tracking", "mapping", "motion", "occupancy", "planning")
PROMPT_TASK = {"detection": "detection", "tracking": "tracking", "mapping": "mapping",
               "motion": "motion_forecasting", "occupancy": "occupancy_prediction", "planning": "planning"}
REQUIRES = {"tracking": ("detection",), "motion": ("detection",), "occupancy": ("detection", "motion")}
FUTURE_STEPS = 6  # keys.EGO_FUTURE / keys.AGENT_FUTURE: 6 waypoints, 0.5 s apart
TRANSFERRED = ("encoder.", "prompt.")  # the parts of a pre-trained model that fine-tuning starts from
_ENCODER_PARTS = ("backbone.", "neck.", "view_transform.", "bev_net.")  # keys of a bare BEVEncoder state dict


@dataclass
class DownstreamLossConfig:
    """Weight of each named loss term; ``planning_collision`` > 0 turns the planner's collision penalty on."""

    detection_heatmap: float = 1.0
    detection_regression: float = 0.25  # CenterPoint's regression weight
    tracking_heatmap: float = 1.0
    tracking_regression: float = 0.25
    mapping_bce: float = 1.0
    mapping_dice: float = 1.0
    motion_regression: float = 1.0
    motion_classification: float = 0.5
    occupancy_bce: float = 1.0
    occupancy_dice: float = 1.0
    planning_l1: float = 1.0
    planning_collision: float = 0.0


@dataclass
class DownstreamConfig:
    """Fine-tuning setup. ``map_size``: (Y, X) of ``keys.MAP`` (None: the BEV grid's); ``init``: "scratch" or a
    file for ``load_pretrained``; ``fraction``: share of the train scenes used (paper Tab. 2)."""

    tasks: tuple[str, ...] = TASKS
    channels: int = 64  # conv width of every head
    hidden: int = 128  # MLP width of the motion and planning heads
    map_size: tuple[int, int] | None = None
    num_modes: int = 6
    min_radius: int = 2  # detection Gaussian radius floor (cells)
    max_detections: int = 100
    score_threshold: float = 0.1
    # detection and tracking losses normalised per CenterPoint task group (heads.detection.TASK_GROUPS)
    task_groups: bool = False
    use_ego_status: bool = False
    loss: DownstreamLossConfig = field(default_factory=DownstreamLossConfig)
    init: str = "scratch"
    fraction: float = 1.0
    # Temporal fine-tuning (models.temporal): the BEV of frame t from frames <= t; false: single-frame baseline.
    temporal: bool = True
    history: int | None = None  # previous frames read with temporal (None: all T - 1 observed ones)

    def __post_init__(self) -> None:
        self.tasks = tuple(self.tasks)
        if self.history is not None and self.history < 0:
            raise ValueError(f"history must be >= 0 previous frames (or None for all), got {self.history}")
        unknown = set(self.tasks) - set(TASKS)
        if unknown or not self.tasks:
            raise ValueError(f"tasks must be a non-empty subset of {TASKS}, got {self.tasks}")
        for task in self.tasks:
            missing = [r for r in REQUIRES.get(task, ()) if r not in self.tasks]
            if missing:
                raise ValueError(f"task {task!r} builds on {missing} (a cascade as in UniAD): add them to tasks")
        if self.loss.planning_collision > 0 and not {"planning", "occupancy"} <= set(self.tasks):
            raise ValueError("loss.planning_collision penalises the plan with predicted occupancy: it needs the "
                             "'planning' and 'occupancy' tasks")


def ego_status(batch: dict, t: int) -> torch.Tensor:
    """(B, 3) speed, steering and acceleration at the last observed frame, from ``keys.ACTIONS`` (B, T+L, 2)."""
    actions = batch[keys.ACTIONS][:, :t].float()
    accel = torch.zeros_like(actions[:, -1, 0])
    if t > 1:
        dt = torch.full_like(accel, 0.5)
        if keys.TIMESTAMPS in batch:
            dt = (batch[keys.TIMESTAMPS][:, t - 1] - batch[keys.TIMESTAMPS][:, t - 2]).float().clamp(min=1) * 1e-6
        accel = (actions[:, -1, 0] - actions[:, -2, 0]) / dt
    return torch.stack([actions[:, -1, 0], actions[:, -1, 1], accel], -1)


class DownstreamModel(nn.Module):
    """Encoder + Task Prompts + heads, with the training contract ``forward(batch) -> (loss, metrics)``.

    Args:
        encoder: images (B, N, 3, H, W) -> BEV (B, C, Y, X).
        prompt: the Task Prompt network, or None (pre-trained without prompts: nothing is added).
        heads: task -> head: "detection" ``DetectionHead`` (also used by tracking), "mapping" ``MappingHead``,
            "motion" ``MotionHead``, "occupancy" ``FutureOccupancyHead``, "planning" ``PlanningHead``.
        tasks: the tasks trained and predicted; grid: the BEV grid; loss: term weights.
        history: previous frames each BEV reads (0: single-frame). With an encoder whose ``temporal`` is True
            they are chained through its temporal self-attention; otherwise ``fusion`` (a ``TemporalFusion`` of
            that history) fuses them, and is required.
    """

    def __init__(self, encoder: BEVEncoder, prompt: TaskPrompt | None, heads: Mapping[str, nn.Module],
                 tasks: tuple[str, ...], grid: BEVGrid, loss: DownstreamLossConfig, history: int = 0,
                 fusion: TemporalFusion | None = None) -> None:
        super().__init__()
        missing = [t for t in tasks if ("detection" if t == "tracking" else t) not in heads]
        if missing:
            raise ValueError(f"no head for tasks {missing}")
        self.encoder = encoder
        self.prompt = prompt
        self.heads = nn.ModuleDict(heads)
        self.tasks = tuple(tasks)
        self.grid = grid
        self.loss_cfg = loss
        self.history = history
        self.chained = history > 0 and getattr(encoder, "temporal", False)
        if history > 0 and not self.chained and (fusion is None or fusion.history != history):
            raise ValueError(f"history={history} on an encoder without temporal self-attention needs a "
                             f"TemporalFusion of that history")
        self.fusion = fusion if history > 0 and not self.chained else None

    def _encode(self, batch: dict) -> torch.Tensor:
        """BEV of the observed frames the tasks need: (B, T, C, Y, X) with tracking, else (B, 1, C, Y, X); frame
        t's from frames max(0, t - history) .. t (``models.temporal``)."""
        tracking = "tracking" in self.tasks
        if self.chained:
            if keys.BEV in batch:  # a frozen encoder's chained BEVs of every frame (the probe's cache)
                return batch[keys.BEV] if tracking else batch[keys.BEV][:, -1:]
            return encode_chained(self.encoder, batch, self.history, tracking)
        if self.fusion is not None:
            return encode_fused(self.encoder, self.fusion, batch, self.grid, tracking)
        t = batch[keys.IMAGES].shape[1]
        return encode_single(self.encoder, batch, list(range(t)) if tracking else [t - 1])

    def _prompts(self, like: torch.Tensor) -> dict[str, torch.Tensor]:
        """task -> prompt map (C, Y, X) to add to the BEV (zeros without a prompt network)."""
        if self.prompt is None:
            return {task: like.new_zeros(()) for task in self.tasks}
        maps = self.prompt([PROMPT_TASK[t] for t in self.tasks])
        return dict(zip(self.tasks, maps, strict=True))

    def _motion(self, bev: torch.Tensor, boxes: torch.Tensor, labels: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.heads["motion"](bev, boxes[..., :2], boxes[..., 6], labels)

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Training contract: loss = sum of weighted terms; metrics = ``loss`` and every unweighted term, detached.

        Targets: ``keys.BOXES`` / ``BOX_LABELS`` (detection: last observed frame; tracking: every observed
        frame), ``MAP`` (last observed frame), ``AGENT_FUTURE`` (+ mask) of the last observed frame's boxes,
        future vehicle instances from ``BOXES`` / ``BOX_IDS`` / ``EGO2GLOBAL``, ``EGO_FUTURE`` (+ mask),
        ``COMMAND`` and, with ego status, ``ACTIONS``. Inputs: ``IMAGES`` / ``INTRINSICS`` / ``CAM2EGO`` of the T
        observed frames and, with a history, their ``EGO2GLOBAL`` (ego-motion alignment); nothing after frame T.
        """
        t = batch[keys.IMAGES].shape[1]
        bev = self._encode(batch)
        prompts, now = self._prompts(bev), bev[:, -1]
        boxes, labels = batch[keys.BOXES].float(), batch[keys.BOX_LABELS]
        terms: dict[str, torch.Tensor] = {}
        if "detection" in self.tasks:
            head = self.heads["detection"]
            out = head(now + prompts["detection"])
            for name, value in head.loss(out, head.targets(boxes[:, t - 1], labels[:, t - 1])).items():
                terms[f"detection_{name}"] = value
        if "tracking" in self.tasks:
            head = self.heads["detection"]
            out = head((bev + prompts["tracking"]).flatten(0, 1))
            target = head.targets(boxes[:, :t].flatten(0, 1), labels[:, :t].flatten(0, 1))
            for name, value in head.loss(out, target).items():
                terms[f"tracking_{name}"] = value
        if "mapping" in self.tasks:
            head = self.heads["mapping"]
            for name, value in head.loss(head(now + prompts["mapping"]), batch[keys.MAP][:, t - 1]).items():
                terms[f"mapping_{name}"] = value
        if "motion" in self.tasks:
            out = self._motion(now + prompts["motion"], boxes[:, t - 1], labels[:, t - 1])
            mask = batch[keys.AGENT_FUTURE_MASK].bool() & (labels[:, t - 1] >= 0)[..., None]
            for name, value in self.heads["motion"].loss(out, batch[keys.AGENT_FUTURE].float(), mask).items():
                terms[f"motion_{name}"] = value
        occupancy = None
        if "occupancy" in self.tasks:
            head = self.heads["occupancy"]
            occupancy = head(now + prompts["occupancy"])
            gt = future_instances(boxes, labels, batch[keys.BOX_IDS], batch[keys.EGO2GLOBAL], t - 1, head.frames,
                                  self.grid)
            for name, value in head.loss(occupancy, gt).items():
                terms[f"occupancy_{name}"] = value
        if "planning" in self.tasks:
            plan = self._plan(now + prompts["planning"], batch, t)
            terms["planning_l1"] = PlanningHead.loss(plan, batch[keys.EGO_FUTURE].float(),
                                                     batch[keys.EGO_FUTURE_MASK].bool())
            if self.loss_cfg.planning_collision > 0:
                future = occupancy.detach().sigmoid()[:, 1:]
                terms["planning_collision"] = PlanningHead.collision_penalty(plan, future, self.grid)
        loss = sum(getattr(self.loss_cfg, name) * value for name, value in terms.items())
        return loss, {"loss": loss.detach(), **{k: v.detach() for k, v in terms.items()}}

    def _plan(self, bev: torch.Tensor, batch: dict, t: int) -> torch.Tensor:
        head = self.heads["planning"]
        status = ego_status(batch, t) if head.ego_status is not None else None
        return head(bev, batch[keys.COMMAND][:, t - 1], status)

    @torch.no_grad()
    def predict(self, batch: dict) -> dict:
        """Per-task predictions for a batch of clips (call ``eval()`` first). Keys, for the enabled tasks:

        detections: list (B) of ``Detections`` of the last observed frame, ego frame;
        tracking: list (B) of lists (T) of ``Detections`` of each observed frame, in that frame's ego frame
            (track ids are assigned by ``heads.tracking.CenterPointTracker``);
        map: (B, 4, Y_map, X_map) logits;
        trajectories: list (B) of (N_b, K, 6, 2) ego-frame forecasts of that sample's detections, mode_probs:
            list (B) of (N_b, K);
        occupancy: (B, F, Y, X) vehicle occupancy probabilities of the present and future frames, instances:
            (B, F, Y, X) int64 instance ids (0 background; one id per detected vehicle over the horizon);
        plan: (B, 6, 2) ego waypoints.
        """
        t = batch[keys.IMAGES].shape[1]
        bev = self._encode(batch)
        prompts, now = self._prompts(bev), bev[:, -1]
        out: dict = {}
        if "detection" in self.tasks:
            head = self.heads["detection"]
            out["detections"] = head.decode(head(now + prompts["detection"]))
        if "tracking" in self.tasks:
            b, frames = bev.shape[:2]
            decoded = self.heads["detection"].decode(self.heads["detection"]((bev + prompts["tracking"]).flatten(0, 1)))
            out["tracking"] = [decoded[i * frames : (i + 1) * frames] for i in range(b)]
        if "mapping" in self.tasks:
            out["map"] = self.heads["mapping"](now + prompts["mapping"])
        if "motion" in self.tasks:
            out["trajectories"], out["mode_probs"] = self._forecast(now + prompts["motion"], out["detections"])
        if "occupancy" in self.tasks:
            out["occupancy"] = self.heads["occupancy"](now + prompts["occupancy"]).sigmoid()
            out["instances"] = self._instances(out["occupancy"], out["detections"], out["trajectories"],
                                               out["mode_probs"])
        if "planning" in self.tasks:
            out["plan"] = self._plan(now + prompts["planning"], batch, t)
        return out

    def _forecast(self, bev: torch.Tensor, detections: list[Detections]) -> tuple[list, list]:
        """Motion of each sample's detections, padded to the batch's largest count for one head call."""
        n = max(len(d) for d in detections)
        if n == 0:
            k = self.heads["motion"].num_modes
            return ([bev.new_zeros(0, k, FUTURE_STEPS, 2)] * len(detections), [bev.new_zeros(0, k)] * len(detections))
        boxes = bev.new_zeros(len(detections), n, 9)
        labels = torch.zeros(len(detections), n, dtype=torch.long, device=bev.device)
        for i, d in enumerate(detections):
            boxes[i, : len(d)], labels[i, : len(d)] = d.boxes, d.labels
        out = self._motion(bev, boxes, labels)
        probs = out["mode_logits"].softmax(-1)
        return ([out["trajectories"][i, : len(d)] for i, d in enumerate(detections)],
                [probs[i, : len(d)] for i, d in enumerate(detections)])

    def _instances(self, occupancy: torch.Tensor, detections: list[Detections], trajectories: list[torch.Tensor],
                   mode_probs: list[torch.Tensor]) -> torch.Tensor:
        """Instance maps (B, F, Y, X): occupied cells (p > 0.5) assigned to detected vehicles, placed at their
        centre now and along their most likely mode in the future frames."""
        frames = occupancy.shape[1]
        cell = 0.5 * math.hypot(self.grid.dx, self.grid.dy)
        maps = []
        for occ, det, traj, probs in zip(occupancy, detections, trajectories, mode_probs, strict=True):
            vehicle = is_vehicle(det.labels)
            traj, probs = traj[vehicle], probs[vehicle]
            best = traj[torch.arange(len(traj), device=traj.device), probs.argmax(-1)]  # (N, 6, 2)
            centres = torch.cat([det.boxes[vehicle, None, :2], best[:, : frames - 1]], 1)  # (N, F, 2)
            radii = 0.5 * torch.hypot(det.boxes[vehicle, 3], det.boxes[vehicle, 4]) + cell
            maps.append(assign_instances(occ > 0.5, centres, radii, self.grid))
        return torch.stack(maps)


def build_downstream(world_cfg: WorldModelConfig, cfg: DownstreamConfig) -> DownstreamModel:
    """The downstream model on ``world_cfg``'s encoder, grid and prompt settings; loads ``cfg.init`` unless
    it is "scratch"."""
    c, grid = world_cfg.encoder.channels, world_cfg.grid
    frames = 1 + world_cfg.imagine_steps
    if "occupancy" in cfg.tasks and frames - 1 > FUTURE_STEPS:
        raise ValueError(f"occupancy instances follow the {FUTURE_STEPS}-step forecasts: imagine_steps must be "
                         f"<= {FUTURE_STEPS}, got {world_cfg.imagine_steps}")
    heads: dict[str, nn.Module] = {}
    if "detection" in cfg.tasks:
        heads["detection"] = DetectionHead(c, grid, cfg.channels, cfg.min_radius, cfg.max_detections,
                                           cfg.score_threshold, task_groups=cfg.task_groups)
    if "mapping" in cfg.tasks:
        heads["mapping"] = MappingHead(c, cfg.channels, cfg.map_size or (grid.ny, grid.nx))
    if "motion" in cfg.tasks:
        heads["motion"] = MotionHead(c, grid, cfg.channels, cfg.hidden, cfg.num_modes, FUTURE_STEPS)
    if "occupancy" in cfg.tasks:
        heads["occupancy"] = FutureOccupancyHead(c, cfg.channels, frames)
    if "planning" in cfg.tasks:
        heads["planning"] = PlanningHead(c, cfg.channels, cfg.hidden, FUTURE_STEPS, cfg.use_ego_status)
    # The same arguments as the world model's prompt (models.build), so pre-trained prompt weights fit.
    prompt = (TaskPrompt(c, (grid.ny, grid.nx), world_cfg.decoder.channels, world_cfg.decoder.upsamples)
              if world_cfg.task_prompt else None)
    encoder = build_encoder(world_cfg.encoder, grid, world_cfg.num_cameras)
    history = min(cfg.history if cfg.history is not None else world_cfg.observe_steps - 1,
                  world_cfg.observe_steps - 1) if cfg.temporal else 0
    chained = getattr(encoder, "temporal", False)
    if chained and history < world_cfg.observe_steps - 1 and "tracking" in cfg.tasks:
        raise ValueError(f"downstream.history={cfg.history} with tracking on an encoder with temporal self-attention: "
                         "its recurrent BEV carries every earlier observed frame; leave history unset")
    # The fusion module is downstream-only and starts as the identity on the current BEV (models.temporal).
    fusion = TemporalFusion(c, history) if history > 0 and not chained else None
    model = DownstreamModel(encoder, prompt, heads, cfg.tasks, grid, cfg.loss, history, fusion)
    if cfg.init != "scratch":
        load_pretrained(model, cfg.init)
    return model


@dataclass
class LoadReport:
    """Tensor names: ``loaded`` into the model, ``missing`` (the model's, left at their initialisation) and
    ``unexpected`` (the file's, not used)."""

    loaded: list[str]
    missing: list[str]
    unexpected: list[str]


def _summary(names: list[str]) -> str:
    """'encoder.backbone: 60, heads.detection: 12' -- tensor counts per two-level module prefix."""
    counts: dict[str, int] = {}
    for name in names:
        prefix = ".".join(name.split(".")[:2])
        counts[prefix] = counts.get(prefix, 0) + 1
    return ", ".join(f"{k}: {v}" for k, v in counts.items()) or "none"


def load_pretrained(model: DownstreamModel, path: str | Path) -> LoadReport:
    """Initialise the encoder and the Task Prompt network from a pre-trained file.

    Accepted files: a DriveWorld state dict (``encoder.*``, ``prompt.*``, ``mssm.*``, decoders ...), the
    single-frame occupancy baseline's (``encoder.*``, ``occupancy_head.*``, ``prompt.*``), every format of
    ``driveworld export-encoder``: its safetensors (a bare ``BEVEncoder`` state dict, ``backbone.*``, ``neck.*``,
    ``view_transform.*``, ``bev_net.*``, with or without ``prompt.*``), its torchvision and mmdet files, and any
    torchvision / mmdet / mmdet3d ResNet checkpoint (``models.weights``; these transfer the backbone only). Only
    ``encoder.*`` and ``prompt.*`` tensors transfer; the world model's own decoders are reported as unexpected
    and the heads as missing. Loaded / missing / unexpected names are logged and returned. A transfer that
    loads no backbone tensor, or only part of it, and a transferable tensor of another shape (a checkpoint of
    another preset) raise ValueError, as does a tensor of an integer dtype or with NaN / Inf values
    (``weights.check_values``).
    """
    state, meta = weights.read_tensors(path)
    own = model.state_dict()
    if weights.is_backbone_only(state, meta):
        part = weights.load_backbone(model.encoder.backbone, path, state, meta)
        loaded = [f"encoder.backbone.{k}" for k in part.loaded]
        report = LoadReport(loaded, sorted(set(own) - set(loaded)), part.unexpected)
        log.info("loaded %d tensors from %s (%s); the rest of the encoder and the prompt start from their "
                 "initialisation", len(report.loaded), path, _summary(report.loaded))
        log.info("missing %d (initialised here: %s)", len(report.missing), _summary(report.missing))
        return report
    # A bare encoder's parts go under encoder. key by key, so an export with the task prompt transfers whole.
    state = {(f"encoder.{k}" if k.startswith(_ENCODER_PARTS) else k): v for k, v in state.items()}
    take = {k: v for k, v in state.items() if k.startswith(TRANSFERRED) and k in own}
    wrong = [f"{k} {tuple(v.shape)} vs {tuple(own[k].shape)}" for k, v in take.items() if v.shape != own[k].shape]
    if wrong:
        raise ValueError(f"{path}: {len(wrong)} tensors have other shapes than the model's (another preset?): "
                         f"{wrong[:5]}")
    backbone = [k for k in own if k.startswith("encoder.backbone.")]
    absent = [k for k in backbone if k not in take and ".conv_offset." not in k]
    if absent:
        found = sum(k in take for k in backbone)
        raise ValueError(f"{path}: {found} of the encoder's {len(backbone)} backbone tensors are in the file"
                         f" (missing {absent[:3]}): not a pre-trained DriveWorld encoder of this preset")
    weights.check_values(path, take, own)
    model.load_state_dict(take, strict=False)
    report = LoadReport(sorted(take), sorted(set(own) - set(take)), sorted(set(state) - set(take)))
    log.info("loaded %d tensors from %s (%s)", len(report.loaded), path, _summary(report.loaded))
    log.info("missing %d (initialised here: %s)", len(report.missing), _summary(report.missing))
    log.info("unexpected %d (not used: %s)", len(report.unexpected), _summary(report.unexpected))
    not_transferred = [k for k in report.missing if k.startswith(TRANSFERRED)]
    if not_transferred:
        log.warning("%d encoder / prompt tensors are not in %s and keep their initialisation: %s",
                    len(not_transferred), path, not_transferred[:5])
    return report
