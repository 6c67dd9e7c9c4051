"""What ``driveworld experiment`` runs: budgets, pre-training variants and the rows of each table.

The paper's claims are relative (Sec. 4): 4D pre-training helps more than none and more than single-frame 3D
occupancy pre-training (Tabs. 3-8, "+ OccNet" vs "+ DriveWorld"); the ablation of Tab. 1 (RSSM, then MSSM with
SSP, + DMB, + MLN, + Task Prompt); and the data scales of Tab. 2 (pre-training 0 / 50 / 100 %, fine-tuning
75 / 100 %). ``probe`` compares main's initialisations with their encoders frozen; ``detection`` compares them on
3D detection alone where a detector generalises (more fine-tuning scenes and steps); ``temporal`` is ours:
temporal fine-tuning against the single-frame baseline. Every row is a pre-training (or none) followed by the same
fine-tuning recipe -- steps, data, seeds, evaluation -- so rows differ only in the initialisation of the encoder and
the Task Prompt network (``temporal``: in the fine-tuning model).

Data, as the paper (pre-training on OpenScene's 120 h, fine-tuning on nuScenes' labelled train split): two
worlds from different seeds, hence different towns. The *pre-training world* (its "train" split) is used only to
pre-train; the *fine-tuning world* has a "train" split to fine-tune on and a "val" split of other scenes that
every row is scored on.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from driveworld.config import ConfigError


@dataclass(frozen=True)
class Budget:
    """Sizes of one experiment. ``extra``: overrides applied to every pre-training and fine-tuning run."""

    model_preset: str
    world_preset: str
    pretrain_scenes: int
    finetune_scenes: int
    pretrain_steps: int
    finetune_steps: int
    eval_clips: int  # pre-training's occupancy evaluation (0 = all val clips); fine-tuning always scores all
    keyframes: int | None = None  # per scene; None = the world preset's
    extra: tuple[str, ...] = ()
    # `main`'s closed-loop column: each fine-tuned planner drives this many val scenes of the fine-tuning world for
    # drive_horizon_s (``driveworld drive``, non-reactive); 0 drives none
    drive_scenes: int = 0
    drive_horizon_s: float = 8.0
    # `probe`: optimiser steps of the task heads on a frozen encoder's cached features (``experiment.probe``). The
    # heads are not free at the cpu preset: tracking runs the detection head and the temporal fusion on every
    # observed frame, so a probe step costs about half a fine-tuning step.
    probe_steps: int = 0
    # `driveworld sim --workers`: processes generating the worlds' scenes (1: the command's default, not passed, so
    # the generation arguments a world.json records stay those of the budgets that predate it)
    workers: int = 1
    # `detection` (``for_experiment``): main's initialisations fine-tuned on 3D detection alone (single frame), on a
    # world of detection_scenes scenes of its own, for detection_steps. Sized from the detection data-size curve of
    # docs/results.md: from scratch, val mAP rises with the distinct training scenes and then with steps, and passes
    # 0.05 at 96 train scenes and 3000 steps, where the cpu budget's 6 train scenes and 100 steps memorise.
    # detection_visible: its pre-training and fine-tuning runs add VISIBLE (where ``extra`` lacks it), and their
    # pre-training runs are named `_vis`.
    detection_scenes: int = 0
    detection_steps: int = 0
    detection_visible: bool = False
    # appended to the pre-training runs' directory names (``pretrain_dir_name``): set by ``for_experiment`` where an
    # experiment pre-trains with other overrides than the budget's
    tag: str = ""
    # the experiment ``for_experiment`` has sized this budget for ("": none yet)
    sized_for: str = ""
    # a dry run (``dry_run``): the budget's code path at smoke sizes; its report says so and its numbers mean nothing
    dry_run: bool = False


# VISIBLE: the cpu preset with the objects visible to the network (at 64 x 176 and stride 16 the median car, 35-38 m
# away, covers half a feature pixel): the `small` world's native 128 x 352 images, stride-8 features, 0.8 m BEV
# cells (100 x 100 over the 80 m grid; the decoders' 3 upsamplings from a 13 x 13 seed and the 100 x 100 x 8
# occupancy need no other change). A fine-tuning step costs about 2.7x the cpu preset's on a CPU (docs/results.md,
# detection against fine-tuning data), so the cpu budget keeps the cpu preset and the gpu budget takes these,
# with 8 loading processes, since one loads a pre-training clip in 0.20 s (a fine-tuning clip in 0.07 s) and a GPU
# step is about 40 ms.
VISIBLE = ("model.image_size=[128,352]", "model.encoder.stride=8", "model.grid.nx=100", "model.grid.ny=100")
GPU_EXTRA = (*VISIBLE, "data.num_workers=8")
# The `gpu` budget's sizes: an ESTIMATE for one H100 with 16 cores, not yet checked on one (docs/results.md says when
# it is). Counted on a CPU at these settings (torch.utils.flop_counter; aten ops by a dispatch-mode counter), one
# clip a step:
#   pre-training (DriveWorld) 476 GFLOP forward + backward, 5,231 ops; single-frame occupancy 410 GFLOP;
#   fine-tuning (all tasks) 496 GFLOP, 3,095 ops, of which the encoder's forward over T = 4 frames is 132 GFLOP /
#   222 ops; a probe step (the heads on cached features: fine-tuning less 3x the encoder's forward) about 100 GFLOP
#   and 2,400 ops.
# Assuming 40 TFLOP/s sustained (bf16 autocast, train.amp=auto, or TF32: 4-8 % of the H100's dense peaks) the FLOPs
# take 10-12 ms, but eager PyTorch spends about 7 us of launch and dispatch per op, so these steps are launch-bound:
# pre-training 5,231 x 7 us = 37 ms -> 40 ms a step, fine-tuning 22 ms -> 25 ms, probe 17 ms -> 20 ms.
# World generation: a `small` scene took 18.8 s on one core (3 scenes of one town in 56.5 s), so 16 processes make
# the 48-scene pre-training world in 3 x 19 = 56 s and the 16-scene fine-tuning world in 19 s, plus 2 x 12 s of
# interpreter start-up and `prepare` (0.1 s a scene): 99 s. Fixed costs per run (loader start, model build, the
# val pass and the nuScenes metrics of 52 val clips, checkpoints): about 10 s; a 4 s drive of one val scene: about
# 10 s (3.4 s set-up, 5.3 s rendering and physics, 8 plans of about 0.1 s on 16 threads).
# main: 99 s worlds + 2 x (600 x 40 ms + 10 s) + 12 x (160 x 25 ms + 10 s) + 12 x 10 s drives + 10 s report
#   = 99 + 68 + 168 + 120 + 10 = 465 s (7.8 min).
# probe: 99 + 68 + 3 feature caches x 5 s (208 clips loaded at 0.07 s by 8 processes, encoded at about 5 ms, plus
#   their start) + 9 x (800 x 20 ms + 8 s) = 99 + 68 + 15 + 216 + 10 = 408 s.
# scale: 99 + 68 + 15 x 14 s + 10 = 387 s.  temporal: 31 s (the fine-tuning world alone) + 6 x 14 s + 10 = 125 s.
# ablation: 99 + 5 x 34 s + 18 x 14 s + 10 = 531 s (8.9 min, over) alone, 300 s more after main in the same --out
#   (the worlds, the DriveWorld pre-training and scratch's fine-tunings are shared).
# The probe's feature cache (probe.CACHE_MB) bounds the fine-tuning world: 4 frames x 64 x 100 x 100 fp32 = 10 MB a
# clip, 13 clips a 20-keyframe scene, so 16 scenes (208 clips) take 2.1 GB and 32 would exceed 4 GB.
# detection: the 128-scene world in 8 x 19 s + 2 x 12 s + 13 s = 189 s, main's two pre-trainings (shared in the same
#   --out) 68 s, 9 x (3000 x 10 ms + 10 s + 30 s to load and score 416 val clips) = 630 s: 887 s (14.8 min), over the
#   8 minutes (819 s with main's pre-trainings already there); fewer steps would not conclude (1800 steps scored
#   val mAP 0.05, 1200 steps 0.03; 3000 steps 0.08). A detection step (one frame through the encoder and the
#   detection head) is 1,266 aten ops forward + backward and 109 GFLOP on a CPU at these settings (main's all-task
#   temporal step 3,162 ops, counted the same way; scripts/count_finetune_ops.py): 8.9 ms at 7 us an op, hence 10 ms.
PRE_GPU, FT_GPU, PROBE_GPU, DET_GPU = 600, 160, 800, 3000

BUDGETS: dict[str, Budget] = {
    # CI: checks the machinery only (a few minutes on 2 cores).
    "smoke": Budget("debug", "tiny", pretrain_scenes=2, finetune_scenes=3, pretrain_steps=3, finetune_steps=3,
                    eval_clips=2, keyframes=8, extra=("train.log_every=1",), drive_scenes=1, drive_horizon_s=1.0,
                    probe_steps=4, detection_scenes=3, detection_steps=3),
    # 2 cores: the `cpu` model preset (0.7-1.5 s a step alone, 2-4 s beside other jobs), worlds of 12 + 8 `small`
    # scenes (20 keyframes each); main = 2 pre-trainings + 12 fine-tunings.
    # detection: its 128-scene world (about 30 min), 2 pre-trainings at VISIBLE side by side (4 s a step on 1 thread
    # each: 27 min) and 9 fine-tunings of 3000 steps two at a time (1.6 s a step, 80 min, + 5 min to score): about
    # 8 h on 2 cores.
    "cpu": Budget("cpu", "small", pretrain_scenes=12, finetune_scenes=8, pretrain_steps=400, finetune_steps=100,
                  eval_clips=32, drive_scenes=2, drive_horizon_s=6.0, probe_steps=400, detection_scenes=128,
                  detection_steps=3000, detection_visible=True),
    # One H100 + 16 cores, at most 8 minutes an experiment (main, scale, probe, temporal; see above for ablation),
    # on worlds 4x (pre-training) and 2x (fine-tuning) the cpu budget's; train.device stays auto (cuda).
    "gpu": Budget("cpu", "small", pretrain_scenes=48, finetune_scenes=16, pretrain_steps=PRE_GPU,
                  finetune_steps=FT_GPU, eval_clips=32, extra=GPU_EXTRA, drive_scenes=1,
                  drive_horizon_s=4.0, probe_steps=PROBE_GPU, workers=16, detection_scenes=128,
                  detection_steps=DET_GPU),
}

# The dry run of a budget (``--dry-run``): CI sizes, so that a CPU runs its path in a minute or two. The `tiny` world
# renders in half the time of a `small` one; the loader resizes its images to the model's image_size. 8 keyframes:
# one clip of the cpu preset's T + L = 8 a scene; 3 fine-tuning scenes: one of them val.
DRY_RUN = {"world_preset": "tiny", "pretrain_scenes": 2, "finetune_scenes": 3, "pretrain_steps": 1,
           "finetune_steps": 1, "probe_steps": 2, "eval_clips": 1, "keyframes": 8, "workers": 1,
           "detection_scenes": 3, "detection_steps": 1}

# Different seeds: different towns, traffic and routes. The detection world's seed is that of the data-size curve in
# docs/results.md (its 128-scene world: 96 train scenes, 32 val scenes in 11 towns no train scene visits).
WORLD_SEEDS = {"pretrain": 101, "finetune": 202, "detection": 900}


@dataclass(frozen=True)
class Pretraining:
    """One pre-training run. ``model``: ``model.*`` overrides (also used when fine-tuning, so the fine-tuned
    encoder and prompt network have the pre-trained architecture); ``fraction``: share of the pre-training
    world's train scenes (Tab. 2)."""

    name: str
    objective: str = "driveworld"  # or "occ_single_frame"
    model: tuple[str, ...] = ()
    fraction: float = 1.0


@dataclass(frozen=True)
class Row:
    """A table row: ``pretraining`` (None: from scratch) then fine-tuning on ``finetune_fraction`` of the
    fine-tuning world's train scenes. ``flags``: the ablation's check marks (RSSM, SSP, DMB, MLN, Task Prompt)."""

    name: str
    label: str
    pretraining: Pretraining | None
    finetune_fraction: float = 1.0
    flags: tuple[bool, bool, bool, bool, bool] = (False, False, False, False, False)
    finetune: tuple[str, ...] = ()  # extra fine-tuning overrides (then ``tag`` names the variant in run names)
    tag: str = ""


_NO_PROMPT = "model.task_prompt=false"
FULL = Pretraining("driveworld")
OCC = Pretraining("occ_single_frame", objective="occ_single_frame")
RSSM = Pretraining("rssm", model=("model.latent=rssm", "model.ssp.enabled=false", "model.dmb=false",
                                  "model.mln=false", _NO_PROMPT))
SSP = Pretraining("mssm_ssp", model=("model.dmb=false", "model.mln=false", _NO_PROMPT))
SSP_DMB = Pretraining("mssm_ssp_dmb", model=("model.mln=false", _NO_PROMPT))
SSP_DMB_MLN = Pretraining("mssm_ssp_dmb_mln", model=(_NO_PROMPT,))
HALF = Pretraining("driveworld_half", fraction=0.5)
QUARTER = Pretraining("driveworld_quarter", fraction=0.25)
# `detection`'s fine-tuning: the detection head alone on the last observed frame, the recipe of docs/results.md's
# detection data-size curve
_DETECTION = ("downstream.tasks=[detection]", "downstream.temporal=false")

_ABLATION = (  # Tab. 1, top to bottom
    Row("scratch", "No pre-training", None),
    Row("rssm", "RSSM", RSSM, flags=(True, False, False, False, False)),
    Row("mssm_ssp", "MSSM: SSP", SSP, flags=(False, True, False, False, False)),
    Row("mssm_ssp_dmb", "MSSM: SSP + DMB", SSP_DMB, flags=(False, True, True, False, False)),
    Row("mssm_ssp_dmb_mln", "MSSM: SSP + DMB + MLN", SSP_DMB_MLN, flags=(False, True, True, True, False)),
    Row("driveworld", "MSSM: SSP + DMB + MLN + Task Prompt", FULL, flags=(False, True, True, True, True)),
)
# The experiments whose rows are probed with frozen encoders (``experiment.probe``) instead of fine-tuned.
PROBES = ("probe", "probe_ablation")

EXPERIMENTS: dict[str, tuple[Row, ...]] = {
    # Tabs. 3-8: no pre-training, single-frame 3D occupancy pre-training (OccNet-style), DriveWorld; and
    # DriveWorld with the planner fed the ego status (the AD-MLP critique: open-loop L2 is won from it).
    "main": (
        Row("scratch", "No pre-training", None),
        Row("occ_single_frame", "+ 3D occupancy (single frame)", OCC),
        Row("driveworld", "+ DriveWorld", FULL, flags=(False, True, True, True, True)),
        Row("driveworld_ego", "+ DriveWorld, planner with ego status", FULL, flags=(False, True, True, True, True),
            finetune=("downstream.use_ego_status=true",), tag="ego"),
    ),
    "ablation": _ABLATION,
    # Tab. 2 (pre-train %, fine-tune %), plus 0 % / 75 % to read the "75 % matches 100 %" claim both ways, and 25 % so
    # that the pre-training data is an axis of three points (the report gives each row's scene counts).
    "scale": (
        Row("scratch", "0 / 100", None),
        Row("scratch_ft75", "0 / 75", None, finetune_fraction=0.75),
        Row("driveworld_quarter", "25 / 100", QUARTER),
        Row("driveworld_half", "50 / 100", HALF),
        Row("driveworld_ft75", "100 / 75", FULL, finetune_fraction=0.75),
        Row("driveworld", "100 / 100", FULL),
    ),
    # The frozen-encoder probe (``experiment.probe``): the task heads trained on each initialisation's frozen,
    # cached BEV features, where fine-tuning at our budget cannot separate the initialisations.
    "probe": (
        Row("scratch", "Random frozen encoder", None),
        Row("occ_single_frame", "3D occupancy (single frame)", OCC),
        Row("driveworld", "DriveWorld", FULL, flags=(False, True, True, True, True)),
    ),
    # Tab. 1's rows through the probe: each ablated pre-training's frozen features (the random and DriveWorld
    # rows' probe runs are `probe`'s, shared in the same --out; the pre-trainings are `ablation`'s).
    "probe_ablation": (
        Row("scratch", "Random frozen encoder", None),
        *(row for row in _ABLATION if row.pretraining is not None),
    ),
    # main's initialisations on 3D detection alone, where a detector from scratch generalises to unseen towns (the
    # budget's detection_* sizes, ``for_experiment``): the detection column that main's small fine-tuning world
    # cannot fill.
    "detection": (
        Row("scratch", "No pre-training", None, finetune=_DETECTION, tag="det"),
        Row("occ_single_frame", "+ 3D occupancy (single frame)", OCC, finetune=_DETECTION, tag="det"),
        Row("driveworld", "+ DriveWorld", FULL, flags=(False, True, True, True, True), finetune=_DETECTION,
            tag="det"),
    ),
    # Temporal fine-tuning (BEVDet4D-style fusion of the previous observed frames' BEV with LSS; BEVFormer's temporal
    # self-attention with its encoder) against the single-frame baseline, from scratch: what the T observed frames
    # buy box velocities (mAVE), motion forecasting and planning. No pre-training run, so no pre-training world.
    "temporal": (
        Row("single_frame", "Single frame (last observed frame)", None, finetune=("downstream.temporal=false",),
            tag="single"),
        Row("temporal", "Temporal (T observed frames)", None, finetune=("downstream.temporal=true",),
            tag="temporal"),
    ),
}


def dry_run(b: Budget) -> Budget:
    """``b``'s code path -- its model preset, ``extra`` overrides (one loading process) and report -- at the sizes
    of ``DRY_RUN`` (one drive of 1 s where ``b`` drives), marked ``dry_run``. Its worlds' generation arguments and its
    runs' step counts differ from ``b``'s, so a real run in the same ``--out`` refuses its worlds (``runner.
    ensure_world``) rather than reusing them."""
    extra = tuple("data.num_workers=1" if e.startswith("data.num_workers=") else e for e in b.extra)
    return replace(b, **DRY_RUN, extra=extra, drive_scenes=min(b.drive_scenes, 1), drive_horizon_s=1.0, dry_run=True)


def for_experiment(experiment: str, b: Budget) -> Budget:
    """``b`` as experiment ``experiment`` runs it. ``detection`` fine-tunes for ``detection_steps`` (on its own world,
    ``runner.FINETUNE_WORLD``) and, where ``detection_visible`` and ``extra`` lacks them, adds VISIBLE's overrides
    to every run, its pre-trainings then named `_vis`; every other experiment runs ``b`` as it is. A budget already
    sized for ``experiment`` is returned as it is, so step overrides made after sizing stay."""
    if b.sized_for == experiment:
        return b
    if b.sized_for:
        raise ConfigError(f"this budget is sized for experiment {b.sized_for!r}, not {experiment!r}")
    b = replace(b, sized_for=experiment)
    if experiment != "detection":
        return b
    if b.detection_scenes < 2 or b.detection_steps < 1:
        raise ConfigError("experiment detection needs a budget with detection_scenes >= 2 and detection_steps >= 1")
    b = replace(b, finetune_steps=b.detection_steps)
    if b.detection_visible and not set(VISIBLE) <= set(b.extra):
        b = replace(b, extra=(*VISIBLE, *b.extra), tag="vis")
    return b


def resolve_budget(name: str, pretrain_steps: int | None = None, finetune_steps: int | None = None,
                   probe_steps: int | None = None, dry: bool = False, experiment: str | None = None) -> Budget:
    """The named budget (``dry``: its dry run), as ``experiment`` runs it (``for_experiment``), with optional step
    overrides on top (a stated smaller budget for a long table; for ``detection``, ``finetune_steps`` are its
    detection steps)."""
    if name not in BUDGETS:
        raise ConfigError(f"unknown budget {name!r}; choose from {sorted(BUDGETS)}")
    b = dry_run(BUDGETS[name]) if dry else BUDGETS[name]
    b = for_experiment(experiment, b) if experiment is not None else b
    steps = {"pretrain_steps": pretrain_steps, "finetune_steps": finetune_steps, "probe_steps": probe_steps}
    for key, value in steps.items():
        if value is not None and value < 1:
            raise ConfigError(f"--{key.replace('_', '-')} must be >= 1, got {value}")
    return Budget(**{**b.__dict__, **{k: v for k, v in steps.items() if v}})


def pretrain_dir_name(p: Pretraining, budget: Budget) -> str:
    return f"{p.name}_p{budget.pretrain_steps}{'_' + budget.tag if budget.tag else ''}"


def probe_dir_name(row: Row, budget: Budget, seed: int) -> str:
    pre = "scratch" if row.pretraining is None else pretrain_dir_name(row.pretraining, budget)
    return f"{pre}_h{budget.probe_steps}_s{seed}"


def finetune_dir_name(row: Row, budget: Budget, seed: int) -> str:
    """Runs are named by what determines them, so tables sharing a row (main, ablation and scale all have
    "scratch" and "driveworld") share its runs."""
    pre = "scratch" if row.pretraining is None else pretrain_dir_name(row.pretraining, budget)
    if row.finetune and not row.tag:
        raise ValueError(f"row {row.name!r} has fine-tuning overrides but no tag to name its runs")
    return f"{pre}_f{budget.finetune_steps}_fr{row.finetune_fraction:g}{'_' + row.tag if row.tag else ''}_s{seed}"
