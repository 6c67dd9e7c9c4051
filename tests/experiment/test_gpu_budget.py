"""The `gpu` budget (one H100, minutes) and ``--dry-run``, its code path at CI sizes on a CPU."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from driveworld.cli import main
from driveworld.config import ConfigError
from driveworld.experiment import plan, runner
from driveworld.experiment.plan import EXPERIMENTS, resolve_budget
from driveworld.train.compat import resolve_run

VISIBLE = {"model.image_size=[128,352]", "model.encoder.stride=8", "model.grid.nx=100", "model.grid.ny=100"}


def test_the_gpu_budget_is_the_cpu_preset_with_visible_objects_on_larger_worlds(tmp_path):
    gpu, cpu = resolve_budget("gpu"), resolve_budget("cpu")
    assert set(gpu.extra) >= VISIBLE and gpu.workers == 16 and not gpu.dry_run
    assert (gpu.model_preset, gpu.world_preset) == ("cpu", "small")
    for size in ("pretrain_scenes", "finetune_scenes", "pretrain_steps", "finetune_steps", "probe_steps"):
        assert getattr(gpu, size) > getattr(cpu, size), size
    # the pre-training world is several times the fine-tuning world, as in the paper
    assert gpu.pretrain_scenes >= 3 * gpu.finetune_scenes
    index = tmp_path / "index.npz"
    row = EXPERIMENTS["main"][2]
    for cfg in (runner.pretrain_config(row.pretraining, gpu, index),
                runner.finetune_config(row, gpu, index, "scratch", 0)):
        m = cfg.model
        assert m.image_size == (128, 352) and m.encoder.stride == 8 and (m.grid.nx, m.grid.ny) == (100, 100)
        assert cfg.train.device == "auto" and cfg.data.image_size == (128, 352)


def test_sim_workers_are_passed_only_where_a_budget_has_more_than_one(tmp_path):
    gpu = resolve_budget("gpu")
    args = runner.world_args(gpu, "pretrain", tmp_path)
    assert args[args.index("--workers") + 1] == "16"
    # the budgets that predate the field keep their worlds' recorded arguments
    for name in ("smoke", "cpu"):
        assert "--workers" not in runner.world_args(resolve_budget(name), "pretrain", tmp_path)
    dry = resolve_budget("gpu", dry=True)
    assert dry.workers == 1 and "--workers" not in runner.world_args(dry, "finetune", tmp_path)


def test_a_dry_run_keeps_the_model_and_shrinks_the_sizes():
    gpu, dry = resolve_budget("gpu"), resolve_budget("gpu", dry=True)
    assert dry.dry_run and dry.model_preset == gpu.model_preset and set(dry.extra) >= VISIBLE
    assert "data.num_workers=1" in dry.extra and "data.num_workers=8" in gpu.extra
    assert dry.finetune_scenes <= 3 and dry.pretrain_steps < gpu.pretrain_steps and dry.drive_scenes <= 1
    assert plan.pretrain_dir_name(plan.FULL, dry) != plan.pretrain_dir_name(plan.FULL, gpu)
    # step overrides apply on top of the dry-run sizes
    assert resolve_budget("gpu", finetune_steps=3, dry=True).finetune_steps == 3


def test_the_dry_run_writes_a_marked_report_and_a_real_run_refuses_its_world(tmp_path):
    out = tmp_path / "dry"
    assert main(["--threads", "1", "experiment", "temporal", "--budget", "gpu", "--dry-run", "--seeds", "1",
                 "--out", str(out)]) == 0
    result = json.loads((out / "temporal.json").read_text())
    assert result["budget"]["dry_run"] is True and "--dry-run" in result["command"]
    md = (out / "temporal.md").read_text()
    assert md.startswith("# Experiment `temporal` (DRY RUN)") and "numbers are no results" in md
    assert (out / "temporal.png").stat().st_size > 0
    for row in result["rows"]:
        (f,) = row["finetune"]
        assert {"mAP", "mAVE", "minADE", "L2_avg"} <= set(f), f
        cfg = yaml.safe_load((Path(f["run"]) / "config.yaml").read_text())  # the gpu budget's model, on CPU
        assert cfg["model"]["image_size"] == [128, 352] and cfg["model"]["encoder"]["stride"] == 8
        assert (cfg["model"]["grid"]["nx"], cfg["model"]["grid"]["ny"]) == (100, 100)
        assert cfg["train"]["steps"] == plan.DRY_RUN["finetune_steps"]
    # a real run in the same --out never takes the dry run's world for its own
    world = out / "worlds" / "finetune"
    stamp = (world / "world.json").read_text()
    with pytest.raises(ConfigError, match="other arguments"):
        runner.ensure_world(resolve_budget("gpu"), "finetune", out)
    assert (world / "world.json").read_text() == stamp
    real = resolve_run(runner.finetune_config(EXPERIMENTS["temporal"][0], resolve_budget("gpu"),
                                              world / "index.npz", "scratch", 0))
    assert real.train.steps != cfg["train"]["steps"]


def test_detection_is_sized_from_the_detection_curve_at_visible_objects(tmp_path):
    for name in ("cpu", "gpu"):
        b = resolve_budget(name, experiment="detection")
        assert (b.detection_scenes, b.finetune_steps, b.sized_for) == (128, 3000, "detection")
        assert set(b.extra) >= VISIBLE
        args = runner.world_args(b, "detection", tmp_path)
        assert args[args.index("--scenes") + 1] == "128" and args[args.index("--seed") + 1] == "900"
        row = EXPERIMENTS["detection"][2]
        cfg = runner.pretrain_config(row.pretraining, b, tmp_path / "index.npz")
        assert cfg.model.encoder.stride == 8 and (cfg.model.grid.nx, cfg.model.grid.ny) == (100, 100)
        cfg = runner.finetune_config(row, b, tmp_path / "index.npz", "scratch", 0)
        assert cfg.downstream.tasks == ("detection",) and not cfg.downstream.temporal and cfg.train.steps == 3000
    # the cpu budget's detection pre-trains at VISIBLE, main at the cpu preset: other runs, other names; the gpu
    # budget's main is already at VISIBLE, so its detection shares main's pre-training runs
    cpu_main, cpu_det = resolve_budget("cpu", experiment="main"), resolve_budget("cpu", experiment="detection")
    assert plan.pretrain_dir_name(plan.FULL, cpu_det) == plan.pretrain_dir_name(plan.FULL, cpu_main) + "_vis"
    assert not set(cpu_main.extra) & VISIBLE and cpu_main.finetune_steps == 100
    gpu_main, gpu_det = resolve_budget("gpu", experiment="main"), resolve_budget("gpu", experiment="detection")
    assert plan.pretrain_dir_name(plan.FULL, gpu_det) == plan.pretrain_dir_name(plan.FULL, gpu_main)
    # --finetune-steps sets detection's steps; sizing again keeps them, sizing for another experiment is refused
    short = resolve_budget("cpu", finetune_steps=7, experiment="detection")
    assert short.finetune_steps == 7 and plan.for_experiment("detection", short) == short
    with pytest.raises(ConfigError, match="sized for experiment 'detection', not 'main'"):
        plan.for_experiment("main", short)
    dry = resolve_budget("gpu", dry=True, experiment="detection")
    assert dry.dry_run and dry.finetune_steps == plan.DRY_RUN["detection_steps"] and dry.detection_scenes <= 3
