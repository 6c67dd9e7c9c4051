"""What ``driveworld experiment`` runs: budgets, pre-training variants and the rows of each table.

The paper's claims are relative (Sec. 4): 4D pre-training helps more than none and more than single-frame 3D
occupancy pre-training (Tabs. 3-8, "+ OccNet" vs "+ DriveWorld"); the ablation of Tab. 1 (RSSM, then MSSM with
SSP, + DMB, + MLN, + Task Prompt); and the data scales of Tab. 2 (pre-training 0 / 50 / 100 %, fine-tuning
75 / 100 %). ``probe`` compares main's initialisations with their encoders frozen; ``temporal`` is ours:
temporal fine-tuning against the single-frame baseline. Every row is a pre-training (or none) followed by the same
fine-tuning recipe -- steps, data, seeds, evaluation -- so rows differ only in the initialisation of the encoder and
the Task Prompt network (``temporal``: in the fine-tuning model).

Data, as the paper (pre-training on OpenScene's 120 h, fine-tuning on nuScenes' labelled train split): two
worlds from different seeds, hence different towns. The *pre-training world* (its "train" split) is used only to
pre-train; the *fine-tuning world* has a "train" split to fine-tune on and a "val" split of other scenes that
every row is scored on.
"""

from __future__ import annotations

from dataclasses import dataclass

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


BUDGETS: dict[str, Budget] = {
    # CI: checks the machinery only (a few minutes on 2 cores).
    "smoke": Budget("debug", "tiny", pretrain_scenes=2, finetune_scenes=3, pretrain_steps=3, finetune_steps=3,
                    eval_clips=2, keyframes=8, extra=("train.log_every=1",), drive_scenes=1, drive_horizon_s=1.0,
                    probe_steps=4),
    # 2 cores: the `cpu` model preset (0.7-1.5 s a step alone, 2-4 s beside other jobs), worlds of 12 + 8 `small`
    # scenes (20 keyframes each); main = 2 pre-trainings + 12 fine-tunings.
    "cpu": Budget("cpu", "small", pretrain_scenes=12, finetune_scenes=8, pretrain_steps=400, finetune_steps=100,
                  eval_clips=32, drive_scenes=2, drive_horizon_s=6.0, probe_steps=400),
}

WORLD_SEEDS = {"pretrain": 101, "finetune": 202}  # different seeds: different towns, traffic and routes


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
    # Tab. 1, top to bottom.
    "ablation": (
        Row("scratch", "No pre-training", None),
        Row("rssm", "RSSM", RSSM, flags=(True, False, False, False, False)),
        Row("mssm_ssp", "MSSM: SSP", SSP, flags=(False, True, False, False, False)),
        Row("mssm_ssp_dmb", "MSSM: SSP + DMB", SSP_DMB, flags=(False, True, True, False, False)),
        Row("mssm_ssp_dmb_mln", "MSSM: SSP + DMB + MLN", SSP_DMB_MLN, flags=(False, True, True, True, False)),
        Row("driveworld", "MSSM: SSP + DMB + MLN + Task Prompt", FULL, flags=(False, True, True, True, True)),
    ),
    # Tab. 2 (pre-train %, fine-tune %), plus 0 % / 75 % to read the "75 % matches 100 %" claim both ways.
    "scale": (
        Row("scratch", "0 / 100", None),
        Row("scratch_ft75", "0 / 75", None, finetune_fraction=0.75),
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


def resolve_budget(name: str, pretrain_steps: int | None = None, finetune_steps: int | None = None,
                   probe_steps: int | None = None) -> Budget:
    """The named budget with optional step overrides (a stated smaller budget for a long table)."""
    if name not in BUDGETS:
        raise ConfigError(f"unknown budget {name!r}; choose from {sorted(BUDGETS)}")
    b = BUDGETS[name]
    steps = {"pretrain_steps": pretrain_steps, "finetune_steps": finetune_steps, "probe_steps": probe_steps}
    for key, value in steps.items():
        if value is not None and value < 1:
            raise ConfigError(f"--{key.replace('_', '-')} must be >= 1, got {value}")
    return Budget(**{**b.__dict__, **{k: v for k, v in steps.items() if v}})


def pretrain_dir_name(p: Pretraining, budget: Budget) -> str:
    return f"{p.name}_p{budget.pretrain_steps}"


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
