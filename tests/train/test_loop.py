from __future__ import annotations

import json
import math
import os
import signal

import pytest
import torch
from torch.utils.data import Dataset, default_collate

from driveworld import keys
from driveworld.config import from_yaml
from driveworld.pretrain import build_model, run_pretrain
from driveworld.train.checkpoint import complete_checkpoints, load_checkpoint
from driveworld.train.logging import read_metrics
from driveworld.train.loop import TrainingDiverged, checkpoint_backbone_blocks, train
from driveworld.train.numerics import resolve_amp
from driveworld.train.optim import build_optimizer, build_scheduler, parameter_groups
from driveworld.train.sampler import SeededClips, ShardedBatchSampler
from driveworld.train.step import train_step
from tests.train.conftest import debug_config
from tests.train.synthetic import SyntheticClips, synthetic_factory

TIMING = {"clips_per_s"}


def _history(out) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in TIMING} for r in read_metrics(out)]


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    """30 debug steps through the command's entry point."""
    cfg = debug_config("train.steps=30", "train.eval_every=15", "train.ckpt_every=15")
    out = tmp_path_factory.mktemp("run")
    summary = run_pretrain(cfg, out, dataset_factory=synthetic_factory(4))
    return cfg, out, summary


def test_thirty_to_fifty_steps_lower_the_loss(full_run):
    records = read_metrics(full_run[1])
    assert len(records) == 30 and all(math.isfinite(r["loss"]) for r in records)
    # the total and the occupancy CE each fall by more than a tenth over the first 30 steps (the KL down to its
    # free-nats floor; the flow L2 and the imagined actions barely move this early, so the total falls less than
    # its learned parts)
    for key in ("loss", "occ"):
        values = [r[key] for r in records]
        first, last = sum(values[:5]) / 5, sum(values[-5:]) / 5
        assert last < 0.9 * first, (key, first, last)


def test_run_directory_contract(full_run):
    cfg, out, summary = full_run
    assert from_yaml((out / "config.yaml").read_text()) == cfg
    records = read_metrics(out)
    assert [r["step"] for r in records] == list(range(1, 31))
    for key in ("loss", "kl", "occ", "occ_future", "action", "lr", "grad_norm", "clips_per_s", "epoch", "position"):
        assert key in records[0], key
    assert records[4]["epoch"] == 1 and records[4]["position"] == 0  # 4 clips, batch 1: 4 steps per epoch
    assert "eval/occ_miou_t0" in records[14]
    assert complete_checkpoints(out / "checkpoints") == [15, 30]
    assert (out / "checkpoints" / "latest").read_text().strip() == "step_0000030"
    assert any(p.name.startswith("events.out.tfevents") for p in (out / "tensorboard").iterdir())
    metrics = json.loads((out / "eval.json").read_text())
    assert metrics["step"] == 30 and metrics["split"] == "val"
    assert summary["eval"] == {k: v for k, v in metrics.items() if k not in ("step", "split")}
    assert {"val_loss", "occ_miou_t0", "occ_iou_t0", "occ_miou_t+1", "occ_miou_t+2"} <= set(metrics)
    with pytest.raises(FileExistsError, match="--resume"):
        run_pretrain(cfg, out, dataset_factory=synthetic_factory(4))


class _SignalAt(Dataset):
    """Sends this process SIGTERM when the ``at``-th clip is loaded (as a scheduler's preemption would)."""

    def __init__(self, clips: Dataset, at: int) -> None:
        self.clips, self.at, self.loads = clips, at, 0

    def __len__(self) -> int:
        return len(self.clips)

    def __getitem__(self, index: int) -> dict:
        self.loads += 1
        if self.loads == self.at:
            os.kill(os.getpid(), signal.SIGTERM)
        return self.clips[index]


def test_resume_repeats_the_uninterrupted_run(tmp_path, clips):
    cfg = debug_config("train.steps=11", "train.ckpt_every=4")  # 8 clips: crosses an epoch boundary
    straight = train(build_model(cfg), clips, default_collate, cfg, tmp_path / "a")
    first = train(build_model(cfg), _SignalAt(clips, 6), default_collate, cfg, tmp_path / "b")
    assert first.status == "interrupted" and first.step == 6
    assert load_checkpoint(tmp_path / "b").step == 6  # saved on the signal, not at the next ckpt_every
    resumed = train(build_model(debug_config("train.steps=11", "train.ckpt_every=4", "train.seed=5")), clips,
                    default_collate, cfg, tmp_path / "b", resume=True)
    assert straight.status == resumed.status == "completed"
    assert _history(tmp_path / "b") == _history(tmp_path / "a")
    a, b = load_checkpoint(tmp_path / "a"), load_checkpoint(tmp_path / "b")
    assert a.weights.keys() == b.weights.keys()
    assert all(torch.equal(a.weights[k], b.weights[k]) for k in a.weights)


def test_resume_refuses_a_different_run(tmp_path, clips):
    cfg = debug_config("train.steps=2")
    train(build_model(cfg), clips, default_collate, cfg, tmp_path)
    other = debug_config("train.steps=4", "train.lr=0.01")
    with pytest.raises(Exception, match="differs in train.lr"):
        train(build_model(other), clips, default_collate, other, tmp_path, resume=True)


def test_nonfinite_step_is_skipped_and_undone(clips):
    cfg = debug_config()
    model = build_model(cfg)
    model.train()
    optimizer = build_optimizer(model, cfg.train)
    scheduler = build_scheduler(optimizer, cfg.train)
    bad = default_collate([clips[0]])
    bad[keys.IMAGES] = torch.full_like(bad[keys.IMAGES], float("nan"))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    out = train_step(model, [bad], optimizer, scheduler, grad_clip=35.0)
    assert out.skipped and not optimizer.state
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())  # BN statistics too
    out = train_step(model, [default_collate([clips[0]])], optimizer, scheduler, grad_clip=35.0)
    assert not out.skipped and math.isfinite(float(out.metrics["loss"]))
    assert not torch.equal(before["encoder.backbone.conv1.weight"], model.encoder.backbone.conv1.weight)


def test_nan_clips_are_skipped_and_counted(tmp_path):
    cfg = debug_config("train.steps=8", "train.ckpt_every=0")
    result = train(build_model(cfg), SyntheticClips(cfg.model, 8, nan_clips=(3,)), default_collate, cfg, tmp_path)
    records = read_metrics(tmp_path)
    assert result.status == "completed" and result.skipped_steps == 1  # clip 3 is in one step of the epoch
    assert [r["skipped"] for r in records].count(True) == 1 and records[-1]["skipped_steps"] == 1
    assert math.isfinite(records[-1]["loss"])


def test_abort_after_max_bad_steps(tmp_path):
    cfg = debug_config("train.steps=10", "train.max_bad_steps=3")
    with pytest.raises(TrainingDiverged, match=r"NaN/Inf in 3 consecutive steps \(1..3\)"):
        train(build_model(cfg), SyntheticClips(cfg.model, 4, nan_clips=range(4)), default_collate, cfg, tmp_path)
    assert len(read_metrics(tmp_path)) == 3


def test_activation_checkpointing_and_bf16(tmp_path, clips):
    cfg = debug_config("train.steps=2", "train.ckpt_every=0")
    model = build_model(cfg)
    assert checkpoint_backbone_blocks(model) == 8 + 6  # ResNet-18: 2 blocks x 4 stages; BEV encoder: 2 x 3 levels
    train(model, clips, default_collate, cfg, tmp_path / "ckpt")
    train(build_model(cfg), clips, default_collate, cfg, tmp_path / "plain")
    assert [r["loss"] for r in read_metrics(tmp_path / "ckpt")] == [r["loss"] for r in read_metrics(tmp_path / "plain")]
    cpu = torch.device("cpu")
    assert resolve_amp("fp32", cpu) is None and resolve_amp("bf16", cpu) == torch.bfloat16
    bf16 = debug_config("train.steps=2", "train.amp=bf16")
    train(build_model(bf16), clips, default_collate, bf16, tmp_path / "bf16")
    assert all(math.isfinite(r["loss"]) for r in read_metrics(tmp_path / "bf16"))


def _closed_form_lr(step: int, warmup: int, total: int, start: float, min_ratio: float) -> float:
    """The schedule's definition: linear from ``start`` to 1 over ``warmup`` steps, then cosine to ``min_ratio``."""
    if step < warmup:
        return start + (1.0 - start) * step / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


@pytest.mark.parametrize(("warmup", "total"), [(10, 100), (0, 20), (500, 30), (3, 3)])
def test_schedule_follows_its_closed_form(warmup, total):
    """torch's LinearLR + CosineAnnealingLR, stepped once per step, equal the closed-form warm-up + cosine (the
    hand-written schedule they replaced) to float rounding."""
    cfg = debug_config(f"train.steps={total}", f"train.warmup_steps={warmup}").train
    optimizer = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=cfg.lr)
    scheduler = build_scheduler(optimizer, cfg)
    for step in range(total):
        expected = cfg.lr * _closed_form_lr(step, warmup, total, cfg.warmup_start, cfg.min_lr_ratio)
        assert optimizer.param_groups[0]["lr"] == pytest.approx(expected, rel=1e-9)
        optimizer.step()
        scheduler.step()


def test_weight_decay_groups():
    decay, no_decay = parameter_groups(torch.nn.Sequential(torch.nn.Linear(2, 3), torch.nn.BatchNorm1d(3)), 0.01)
    assert [p.shape for p in decay["params"]] == [(3, 2)] and decay["weight_decay"] == 0.01
    assert len(no_decay["params"]) == 3 and no_decay["weight_decay"] == 0.0


def test_sampler_shards_one_global_order():
    single = iter(ShardedBatchSampler(10, batch_size=2, grad_accum=2, seed=3))
    ranks = [iter(ShardedBatchSampler(10, batch_size=2, rank=r, world_size=2, seed=3)) for r in range(2)]
    for _ in range(6):  # 2 steps per epoch: 3 epochs
        assert [next(single), next(single)] == [next(ranks[0]), next(ranks[1])]
    full = ShardedBatchSampler(10, batch_size=2, seed=3)
    it = iter(full)
    head = [next(it) for _ in range(12)]
    resumed = iter(ShardedBatchSampler(10, batch_size=2, seed=3, start_step=7))
    assert [next(resumed) for _ in range(5)] == head[7:]
    epoch0 = [i for batch in head[:5] for _, i, _ in batch]
    assert len(set(epoch0)) == 10 and full.position(7) == (1, 2)
    with pytest.raises(ValueError, match="fewer than one global batch"):
        ShardedBatchSampler(3, batch_size=2, world_size=2)


def test_seeded_clips_seed_the_load_and_pass_epoch_keys():
    class Keys(Dataset):
        def __len__(self) -> int:
            return 4

        def __getitem__(self, key):
            return {"key": key, "noise": torch.rand(())}

    a, b = SeededClips(Keys())[(2, 1, 99)], SeededClips(Keys(), epoch_keys=True)[(2, 1, 99)]
    assert a["key"] == 1 and b["key"] == (2, 1)
    assert torch.equal(a["noise"], b["noise"])  # the same clip seed, the same draws, in any process


def test_read_metrics_of_a_run_directory_not_yet_created(tmp_path):
    # kill_resume polls a run directory that a subprocess creates meanwhile: neither state may raise
    out = tmp_path / "run"
    assert read_metrics(out) == []
    out.mkdir()
    assert read_metrics(out) == []
    (out / "metrics.jsonl").write_text('{"step": 1}\n{"step": 2, "lo')
    assert read_metrics(out) == [{"step": 1}] == read_metrics(out / "metrics.jsonl")


def test_a_run_resumed_with_more_steps_follows_the_longer_schedule(tmp_path, clips):
    # The lr is a function of the step and the run's config: resumed with --steps 12, a 6-step run continues on
    # the 12-step cosine (a restored scheduler state kept T_max of 6, past which torch's cosine climbs again).
    long = debug_config("train.steps=12", "train.warmup_steps=2")
    train(build_model(long), clips, default_collate, long, tmp_path / "straight")
    short = debug_config("train.steps=6", "train.warmup_steps=2")
    train(build_model(short), clips, default_collate, short, tmp_path / "b")
    resumed = train(build_model(long), clips, default_collate, long, tmp_path / "b", resume=True)
    assert resumed.status == "completed" and resumed.step == 12
    lrs = {r["step"]: r["lr"] for r in read_metrics(tmp_path / "b")}
    straight = {r["step"]: r["lr"] for r in read_metrics(tmp_path / "straight")}
    assert [lrs[s] for s in range(7, 13)] == [straight[s] for s in range(7, 13)]
    assert all(lrs[s + 1] < lrs[s] for s in range(7, 12))  # still decaying to the end
