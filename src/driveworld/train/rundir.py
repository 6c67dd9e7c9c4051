"""A run directory at the start of a training command (DESIGN.md: ``config.yaml``, ``metrics.jsonl``,
``checkpoints/``, ``eval.json``), and its owner lock ``.lock``.

Opening a run takes the lock first (rank 0), then checks the directory (no checkpoints unless resuming; on
resume, a checkpoint this configuration may continue, ``loop.check_resumable``), and only then writes the
resolved ``config.yaml``: a refused ``--resume --set train.lr=...`` leaves the run as it was, so the plain
``--resume`` still continues it.
"""

from __future__ import annotations

import fcntl
import os
import time
from pathlib import Path

import torch.distributed as dist

from driveworld.config import RunConfig, apply_overrides, from_yaml, to_yaml
from driveworld.files import report_sweep
from driveworld.train.checkpoint import (
    RESUME_SIDECAR,
    atomic_write,
    check_state,
    find_latest,
    read_sidecar,
    safe_torch_load,
    state_path,
)
from driveworld.train.loop import check_compile, check_resumable

LOCK = ".lock"
# Resolved lock path -> the descriptor holding its flock. The lock lives as long as the process (the kernel drops
# it when the process dies, however it dies); a process may reopen a run it already holds (an in-process resume).
_held: dict[str, int] = {}


class RunDirLocked(FileExistsError):
    """Another process holds the run directory's lock."""


def _holder(fd: int) -> str:
    for _ in range(20):  # the holder writes its pid just after taking the lock
        text = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
        if text:
            return text
        time.sleep(0.01)
    return "unknown"


def lock_run_dir(out_dir: Path) -> None:
    """Take ``out_dir/.lock`` (``fcntl.flock``, exclusive, non-blocking) for the rest of this process's life;
    RunDirLocked naming the holder's pid if another process has it."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / LOCK
    key = str(path.resolve())
    fd = _held.pop(key, None)
    if fd is not None:
        try:
            here, held = os.stat(path), os.fstat(fd)
            if (here.st_dev, here.st_ino) == (held.st_dev, held.st_ino):
                _held[key] = fd
                return
        except FileNotFoundError:  # the directory was removed and made again: lock the new file
            pass
        os.close(fd)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = _holder(fd)
        os.close(fd)
        raise RunDirLocked(f"{out_dir} is in use by another driveworld process (pid {holder} holds {path}): wait "
                           f"for it to finish or stop it, or choose another --out") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    _held[key] = fd


def release_run_dir(out_dir: Path) -> None:
    """Drop this process's lock on ``out_dir`` (if it holds one)."""
    fd = _held.pop(str((Path(out_dir) / LOCK).resolve()), None)
    if fd is not None:
        os.close(fd)


def _sidecar(weights: Path) -> dict:
    return read_sidecar(weights.with_name(weights.name.split(".")[0]).with_suffix(".json"), RESUME_SIDECAR)


def _as_recorded(cfg: RunConfig, meta: dict) -> RunConfig:
    """``cfg`` with ``downstream.init`` as the checkpoint (sidecar ``meta``) recorded it, where that is the same
    initialisation: a checkpoint file inside the run directory ``cfg`` names (fine-tuning runs recorded the
    resolved file of ``--init RUN_DIR`` before resumes stopped reading it). Anything else is compared as given."""
    init = cfg.downstream.init
    if init == "scratch":
        return cfg
    recorded = from_yaml(meta["config"]).downstream.init
    run = Path(init).resolve()
    if recorded not in (init, "scratch") and Path(recorded).resolve().parent in (run, run / "checkpoints"):
        return apply_overrides(cfg, [f"downstream.init={recorded}"])
    return cfg


def open_run_dir(cfg: RunConfig, out_dir: Path, resume: bool, is_main: bool) -> RunConfig:
    """Lock the run directory (rank 0) and remove the temporaries a killed run left in it (``files.sweep_temps``),
    refuse to train over an existing run unless resuming, refuse a resume
    the latest checkpoint cannot continue; only then rank 0 writes the resolved config.yaml. Returns ``cfg`` as
    the run's checkpoints record it (``_as_recorded``), the config to train with."""
    out_dir = Path(out_dir)
    check_compile(cfg)
    if is_main:
        lock_run_dir(out_dir)
        for folder in (out_dir, out_dir / "checkpoints"):  # what a killed run left (config.yaml, checkpoints)
            report_sweep(folder, "run")
    latest = find_latest(out_dir / "checkpoints")
    if not resume and latest is not None:
        raise FileExistsError(f"{out_dir} already holds checkpoints: pass --resume to continue that run, "
                              f"or choose another --out")
    trained = cfg
    if latest is not None:
        world_size = dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1
        meta = _sidecar(latest)
        check_state(state_path(latest), safe_torch_load(state_path(latest)))  # before config.yaml is rewritten
        trained = _as_recorded(cfg, meta)
        check_resumable(latest, meta, trained, cfg.data.batch_size * cfg.train.grad_accum * world_size)
    if is_main:
        atomic_write(out_dir / "config.yaml", to_yaml(cfg).encode())
    return trained
