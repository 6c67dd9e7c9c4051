"""The pre-training loop: flat, from the first step (or the resumed one) to ``train.steps``.

    result = train(model, dataset, collate_fn, cfg, out_dir, resume=True, evaluate=hook)

Each iteration takes this rank's micro-batches of the step from the loader, runs ``step.train_step``, and,
at their intervals, logs (rank 0), evaluates (rank 0) and checkpoints (rank 0). SIGTERM / SIGINT finish the
current step, save a checkpoint and return with status "interrupted" (a second signal interrupts at once).

Determinism: the data of step s and the model's noise in it are functions of (seed, s) (``sampler``, ``rng``),
and a checkpoint holds everything else that evolves -- weights and buffers, AdamW moments, the scheduler, the
process RNG states -- so a resumed run repeats the uninterrupted run's losses exactly on CPU.
"""

from __future__ import annotations

import functools
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn
from torch.utils.checkpoint import checkpoint
from torch.utils.data import DataLoader, Dataset
from torchvision.models.resnet import BasicBlock, Bottleneck

from driveworld.config import ConfigError, RunConfig, config_hash, diff_keys, from_yaml, to_yaml
from driveworld.train import rng
from driveworld.train.checkpoint import (
    RESUME_SIDECAR,
    CheckpointError,
    check_state,
    check_weights,
    find_latest,
    load_checkpoint,
    save_checkpoint,
    state_path,
)
from driveworld.train.distributed import DistEnv, any_across_ranks, barrier, mean_across_ranks, pick_device, wrap
from driveworld.train.logging import RunLogger
from driveworld.train.numerics import autocast_factory, resolve_amp
from driveworld.train.optim import build_optimizer, build_scheduler, schedule_at
from driveworld.train.sampler import SeededClips, ShardedBatchSampler
from driveworld.train.schedule import resolve_steps
from driveworld.train.step import train_step

Evaluator = Callable[[nn.Module], dict[str, float]]

# Settings a resumed run may change without becoming a different run (grad_accum only with the world size,
# keeping the global batch: see ``_restore``).
RESUMABLE = frozenset({"train.steps", "train.log_every", "train.ckpt_every", "train.keep_last", "train.eval_every",
                       "train.eval_clips", "train.max_bad_steps", "train.compile", "train.device", "train.grad_accum",
                       "data.root", "data.num_workers", "train.epochs"})


class TrainingDiverged(RuntimeError):
    """``train.max_bad_steps`` consecutive steps had a non-finite loss or gradient."""


@dataclass
class TrainResult:
    step: int
    status: str  # "completed" or "interrupted"
    skipped_steps: int
    checkpoint: Path | None
    last: dict  # the last logged record


class StopSignal:
    """SIGTERM / SIGINT set ``requested`` (checked between steps); a second one raises KeyboardInterrupt."""

    def __init__(self) -> None:
        self.requested: int | None = None
        self._previous: dict[int, object] = {}

    def _handle(self, signum: int, frame: object) -> None:
        if self.requested is not None:
            raise KeyboardInterrupt
        self.requested = signum

    def __enter__(self) -> StopSignal:
        if threading.current_thread() is threading.main_thread():  # signals reach the main thread only
            for sig in (signal.SIGTERM, signal.SIGINT):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, signal.SIG_DFL if handler is None else handler)  # None: installed outside Python


def checkpoint_backbone_blocks(model: nn.Module) -> int:
    """Recompute every ResNet residual block in the backward pass instead of storing its activations (the
    bulk of the memory at 6 x T images of 900 x 1600). The forward is replaced per instance, so state-dict
    keys do not change. BatchNorm running statistics see each batch twice (forward and recomputation), as
    with mmcv's ``with_cp``. Every module with an ``activation_checkpointing`` switch (``BEVEncoder``: its view
    transform) gets it turned on. Returns the number of blocks (the backbone's and the BEV encoder's)."""
    blocks = [m for m in model.modules() if isinstance(m, BasicBlock | Bottleneck)]
    for block in blocks:
        block.forward = functools.partial(checkpoint, block.forward, use_reentrant=False)
    for module in model.modules():  # BEVEncoder: the view transform too, so one switch covers the encoder
        if hasattr(module, "activation_checkpointing"):
            module.activation_checkpointing = True
    return len(blocks)


def check_compile(cfg: RunConfig) -> None:
    """ConfigError for ``train.compile=true`` on a CPU device (``train.device`` cpu, or auto without CUDA).

    On CPU, inductor compiles the model for minutes (every new shape again) and the compiled cpu-preset step is
    slower than eager (docs/benchmarks.md, "torch.compile"), so a run asking for it is refused before anything
    is written. Called by ``rundir.open_run_dir`` and ``train``."""
    if cfg.train.compile and pick_device(cfg.train.device).type == "cpu":
        raise ConfigError("train.compile=true: torch.compile is for CUDA runs; on CPU compiling the model takes "
                          "minutes and the compiled step is slower than eager (docs/benchmarks.md): leave "
                          "train.compile=false on CPU")


def ready_for_compile(model: nn.Module) -> None:
    """Fill every Task Prompt's text embeddings eagerly (``TaskPrompt.text_embeddings``: the frozen
    all-MiniLM-L6-v2 encoder runs once, on first use) so that ``torch.compile``'s dynamo, which cannot trace
    the SentenceTransformer, never reaches it inside the compiled forward. The values are those the first
    forward pass would compute; a resumed run has them from its checkpoint already."""
    for module in model.modules():
        if callable(getattr(module, "text_embeddings", None)):
            module.text_embeddings()


def _ignore_stop_signals(worker_id: int) -> None:
    # A Ctrl-C or a scheduler's SIGTERM reaches the whole process group: data workers must not die of it
    # before the main process has finished its step and saved (they exit with it anyway).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def to_device(batch: dict, device: torch.device) -> dict:
    non_blocking = device.type == "cuda"
    return {k: v.to(device, non_blocking=non_blocking) if isinstance(v, torch.Tensor) else v
            for k, v in batch.items()}


def check_resumable(ckpt_path: Path, meta: dict, cfg: RunConfig, global_batch: int) -> None:
    """CheckpointError unless a run of ``cfg`` at ``global_batch`` clips a step may continue the checkpoint at
    ``ckpt_path`` (its sidecar ``meta``): the same config outside ``RESUMABLE``, the same global batch. Called
    by ``rundir.open_run_dir`` before config.yaml is rewritten, and again when the checkpoint is loaded."""
    changed = [k for k in diff_keys(from_yaml(meta["config"]), cfg) if k not in RESUMABLE]
    if changed:
        raise CheckpointError(f"cannot resume {ckpt_path}: the run's config differs in {', '.join(changed)} "
                              f"(only {', '.join(sorted(RESUMABLE))} may change on resume)")
    step = meta.get("step")
    if cfg.train.epochs == 0 and isinstance(step, int):  # with train.epochs, train() checks the resolved steps
        _check_steps(ckpt_path, step, cfg.train.steps)
    if meta["global_batch"] != global_batch:
        # Step s reads global batch s of the clip order: another global batch would read other clips.
        raise CheckpointError(f"cannot resume {ckpt_path}: its global batch (batch_size x grad_accum x world size) "
                              f"was {meta['global_batch']}, now {global_batch}; change train.grad_accum with "
                              f"the number of processes to keep it")


def _check_steps(ckpt_path: Path, step: int, steps: int) -> None:
    # Fewer steps than the checkpoint has taken would "complete" at once, dropping the logged records after
    # train.steps and relabelling the checkpoint; continuing to the same count is fine (nothing left to do).
    if steps < step:
        raise CheckpointError(f"cannot resume {ckpt_path}: it is at step {step}, past train.steps={steps} "
                              f"(--steps); pass --steps {step} or more to continue the run")


def _restore(ckpt_path: Path, cfg: RunConfig, global_batch: int, model: nn.Module,
             optimizer: torch.optim.Optimizer) -> tuple[int, int]:
    """Load a checkpoint into the run; returns (step, skipped steps so far). Every file is checked before use
    (``checkpoint.read_sidecar`` / ``check_weights`` / ``check_state``): a damaged one is a CheckpointError
    naming the file and the field, never a KeyError or a shape error from torch."""
    ckpt = load_checkpoint(ckpt_path, RESUME_SIDECAR)
    check_resumable(ckpt.path, ckpt.meta, cfg, global_batch)
    check_weights(ckpt, model.state_dict(), "the model of the run's config")
    state_file = state_path(ckpt.path)
    check_state(state_file, ckpt.state)
    model.load_state_dict(ckpt.weights)
    # The scheduler is not restored from its state but replayed to the step (``optim.schedule_at``, in ``train``).
    for field, restore in (("optimizer", optimizer.load_state_dict),
                           ("rng", lambda s: rng.restore(s, getattr(model, "frame_generator", None)))):
        try:
            restore(ckpt.state[field])
        except (KeyError, ValueError, TypeError, RuntimeError, IndexError) as err:
            raise CheckpointError(f"{state_file}: '{field}' of the training state does not fit this run "
                                  f"({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})") from None
    return ckpt.step, ckpt.state["skipped_steps"]


def train(model: nn.Module, dataset: Dataset, collate_fn: Callable[[list[dict]], dict], cfg: RunConfig,
          out_dir: Path, *, env: DistEnv | None = None, resume: bool = False, evaluate: Evaluator | None = None,
          epoch_keys: bool = False, name: str = "pretrain") -> TrainResult:
    """Train ``model`` (``model(batch) -> (loss, metrics)``) on ``dataset`` (a map-style dataset of clip
    dicts, collated by ``collate_fn``) as ``cfg`` says, writing logs and checkpoints under ``out_dir``.

    ``resume``: continue from the latest complete checkpoint in ``out_dir/checkpoints`` (a fresh start if
    there is none). ``evaluate``: called on rank 0 with the unwrapped model in eval mode every
    ``train.eval_every`` steps; its metrics join that step's record as ``eval/<name>``. ``epoch_keys``: index
    the dataset with ``(epoch, index)`` (``driveworld.data.ClipDataset`` seeds its augmentation from it).
    ``name``: the progress bar's label ("pretrain", "finetune"). ``train.epochs`` > 0 sets ``train.steps`` from
    ``len(dataset)`` and the global batch first (``train.schedule.resolve_steps``; the caller resolves it too,
    before writing config.yaml) and the log says the count.
    """
    env = env or DistEnv()
    cfg, length = resolve_steps(cfg, len(dataset), env.world_size)  # train.epochs -> train.steps, before the scheduler
    t = cfg.train
    raw = model.to(env.device)
    if t.activation_checkpointing:
        checkpoint_backbone_blocks(raw)
    optimizer = build_optimizer(raw, t)
    scheduler = build_scheduler(optimizer, t)
    ckpt_dir = out_dir / "checkpoints"
    global_batch = cfg.data.batch_size * t.grad_accum * env.world_size
    start, skipped_total = 0, 0
    latest = find_latest(ckpt_dir) if resume else None
    if latest is not None:
        start, skipped_total = _restore(latest, cfg, global_batch, raw, optimizer)
        _check_steps(latest, start, t.steps)
        scheduler = schedule_at(optimizer, t, start)
    model = wrap(raw, env)
    if t.compile:
        check_compile(cfg)
        ready_for_compile(raw)
        model = torch.compile(model)
    model.train()

    sampler = ShardedBatchSampler(len(dataset), cfg.data.batch_size, t.grad_accum, env.rank, env.world_size,
                                  t.seed, start)
    loader = DataLoader(SeededClips(dataset, epoch_keys), batch_sampler=sampler, collate_fn=collate_fn,
                        num_workers=cfg.data.num_workers, pin_memory=env.device.type == "cuda",
                        worker_init_fn=_ignore_stop_signals)
    logger = RunLogger(out_dir, env.is_main, t.steps, start, start if resume else None, name=name)
    if length is not None:
        logger.message(length)
    if latest is not None:
        logger.message(f"resumed from {latest} at step {start}")
    autocast = autocast_factory(env.device, resolve_amp(t.amp, env.device))
    frame_generator = getattr(raw, "frame_generator", None)
    meta = {"config_hash": config_hash(cfg), "config": to_yaml(cfg), "world_size": env.world_size,
            "global_batch": global_batch}
    status, saved, record, bad_run, step = "completed", None, {}, 0, start
    timer, timed_steps = time.perf_counter(), 0
    data = iter(loader)
    with StopSignal() as stop:
        try:
            for step in range(start + 1, t.steps + 1):
                batches = [to_device(next(data), env.device) for _ in range(t.grad_accum)]
                seeds = [rng.fold_seed(t.seed, "step", step, env.rank * t.grad_accum + a)
                         for a in range(t.grad_accum)]
                out = train_step(model, batches, optimizer, scheduler, autocast=autocast, grad_clip=t.grad_clip,
                                 seeds=seeds, frame_generator=frame_generator,
                                 any_rank=functools.partial(any_across_ranks, env=env))
                timed_steps += 1
                bad_run = bad_run + 1 if out.skipped else 0
                skipped_total += out.skipped

                evaluated = {}
                if evaluate is not None and t.eval_every and step % t.eval_every == 0:
                    started = time.perf_counter()
                    if env.is_main:
                        raw.eval()
                        with torch.no_grad():
                            evaluated = {f"eval/{k}": float(v) for k, v in evaluate(raw).items()}
                        raw.train()
                    barrier(env)
                    timer += time.perf_counter() - started  # clips/s measures training alone

                if step % t.log_every == 0 or step == t.steps or out.skipped:
                    names = list(out.metrics)
                    values = torch.stack([out.metrics[k] for k in names] + [out.grad_norm.float()])
                    values = mean_across_ranks(values, env).tolist()
                    elapsed = time.perf_counter() - timer
                    epoch, position = sampler.position(step - 1)
                    record = {"step": step, **dict(zip(names, values[:-1], strict=True)), "grad_norm": values[-1],
                              "lr": out.lr, "clips_per_s": global_batch * timed_steps / max(elapsed, 1e-9),
                              "epoch": epoch, "position": position, "skipped": out.skipped,
                              "skipped_steps": skipped_total, **evaluated}
                    logger.log(record)
                    logger.progress(step, {"loss": record["loss"], "clips/s": record["clips_per_s"],
                                           **{k: record[k] for k in names[1:4]}})
                    timer, timed_steps = time.perf_counter(), 0
                if bad_run >= t.max_bad_steps:
                    raise TrainingDiverged(
                        f"the loss or a gradient was NaN/Inf in {bad_run} consecutive steps "
                        f"({step - bad_run + 1}..{step}); each was skipped, so the weights are those after step "
                        f"{step - bad_run}. Last checkpoint: {saved or find_latest(ckpt_dir) or 'none'}. "
                        f"Try a lower train.lr, train.amp=fp32, or check the data of those steps.")

                stopping = any_across_ranks(stop.requested is not None, env)
                due = stopping or step == t.steps or (t.ckpt_every and step % t.ckpt_every == 0)
                if due and env.is_main:
                    epoch, position = sampler.position(step)
                    state = {"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                             "rng": rng.capture(frame_generator), "skipped_steps": skipped_total,
                             "data": {"step": step, "epoch": epoch, "position": position}}
                    saved = save_checkpoint(ckpt_dir, step, raw.state_dict(), state,
                                            {**meta, "epoch": epoch, "position": position}, t.keep_last)
                if stopping:
                    status = "interrupted"
                    logger.message(f"stopped by signal at step {step}; checkpoint {saved or '(rank 0)'}")
                    break
        finally:
            logger.close()
    return TrainResult(step, status, skipped_total, saved, record)
