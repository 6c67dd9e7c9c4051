"""Checkpoints that describe themselves, are written atomically and are loaded without unpickling code.

A checkpoint of step s in ``<run>/checkpoints/`` is three files:

    step_000000s.safetensors  model weights (the unwrapped model's state dict, CPU tensors)
    step_000000s.state.pt     optimiser, scheduler, RNG and data-position state: tensors and plain containers,
                              read back only with ``torch.load(weights_only=True)``
    step_000000s.json         sidecar: step, config_hash, git_hash, time, the resolved config, file names

plus ``latest``, a text file naming the newest one. Each file is written to a temporary name in the same
directory, fsynced and renamed over its final name (``os.replace`` is atomic on POSIX); the sidecar is written
last and is what makes a checkpoint exist, so a crash mid-save leaves the previous checkpoint the latest
complete one. Older checkpoints beyond ``keep_last`` are removed sidecar first, for the same reason. A write
that fails (disk full, quota, I/O error) raises :class:`CheckpointWriteError` naming the file and the previous
checkpoint, which is still the latest; the failed step's own files are removed (its sidecar never existed).
"""

from __future__ import annotations

import contextlib
import datetime
import functools
import io
import json
import math
import pickle
import re
import subprocess
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save

from driveworld.files import atomic_write

FORMAT_VERSION = 1
LATEST = "latest"
_NAME = re.compile(r"^step_(\d{7,})\.json$")


class CheckpointError(RuntimeError):
    """A checkpoint is missing, incomplete, or not safe to load."""


class CheckpointWriteError(CheckpointError, OSError):
    """Writing a checkpoint failed (an OSError: ``errno`` is the cause's, e.g. ENOSPC); the previous one stands."""


@dataclass
class Checkpoint:
    step: int
    weights: dict[str, torch.Tensor]
    state: dict
    meta: dict
    path: Path  # the .safetensors file


def finite_json(obj: object) -> object:
    """``obj`` with every non-finite float (NaN, +-Inf: a score with nothing to score) replaced by None, so
    that it serialises as strict JSON (``null``), which every JSON reader accepts."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_json(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite_json(v) for v in obj]
    return obj


def atomic_write_json(path: Path, obj: object) -> None:
    """Write ``obj`` as strict JSON (non-finite floats as null) with ``atomic_write``."""
    text = json.dumps(finite_json(obj), indent=2, sort_keys=True, allow_nan=False)
    atomic_write(path, (text + "\n").encode())


@functools.lru_cache(maxsize=1)
def git_hash() -> str:
    """``git rev-parse HEAD`` of the source tree (``-dirty`` if tracked files changed), else "unknown"."""
    here = Path(__file__).resolve().parent

    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=here, capture_output=True, text=True, timeout=10,
                              check=True).stdout.strip()

    try:
        head = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head + ("-dirty" if dirty else "")


def _cpu_tensors(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    # safetensors stores each tensor's own storage: no views of a shared buffer, no device tensors.
    return {k: v.detach().to("cpu", copy=True).contiguous() for k, v in state.items()}


def save_checkpoint(directory: Path, step: int, weights: dict[str, torch.Tensor], state: dict, meta: dict,
                    keep_last: int) -> Path:
    """Write checkpoint ``step`` atomically, point ``latest`` at it, prune to ``keep_last``; returns the
    .safetensors path. ``meta`` (JSON-serialisable) goes into the sidecar with the step, time and git hash."""
    directory = Path(directory)
    stem = f"step_{step:07d}"
    weights_path, state_path = directory / f"{stem}.safetensors", directory / f"{stem}.state.pt"
    target = directory
    try:
        directory.mkdir(parents=True, exist_ok=True)
        target = weights_path
        atomic_write(weights_path, save(_cpu_tensors(weights), metadata={"step": str(step)}))
        buf = io.BytesIO()
        torch.save(state, buf)
        target = state_path
        atomic_write(state_path, buf.getvalue())
        sidecar = {**meta, "step": step, "format": FORMAT_VERSION, "git_hash": git_hash(),
                   "time": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                   "weights": weights_path.name, "state": state_path.name}
        target = directory / f"{stem}.json"
        atomic_write_json(target, sidecar)
        target = directory / LATEST
        atomic_write(target, f"{stem}\n".encode())
    except OSError as err:
        raise _write_failed(directory, step, target, err) from err
    for old in complete_checkpoints(directory)[:-keep_last]:
        for suffix in (".json", ".safetensors", ".state.pt"):  # sidecar first: never a half-visible checkpoint
            (directory / f"step_{old:07d}{suffix}").unlink(missing_ok=True)
    return weights_path


def _write_failed(directory: Path, step: int, target: Path, err: OSError) -> CheckpointWriteError:
    """The error of a failed save; removes the failed step's files unless its sidecar (written last) exists."""
    stem = directory / f"step_{step:07d}"
    if not stem.with_suffix(".json").exists():
        for suffix in (".safetensors", ".state.pt"):
            with contextlib.suppress(OSError):
                stem.with_suffix(suffix).unlink(missing_ok=True)
    try:
        previous = find_latest(directory)
    except OSError:
        previous = None
    cause = err.strerror or str(err) or type(err).__name__
    error = CheckpointWriteError(
        f"checkpoint of step {step} not saved: writing {target} failed ({type(err).__name__}"
        f"{f' errno {err.errno}' if err.errno else ''}: {cause}); "
        + (f"the previous checkpoint {previous} is still the latest complete one" if previous else
           "there is no earlier checkpoint") + " (free disk space, then resume)")
    error.errno = err.errno  # (strerror / filename stay unset: OSError.__str__ would replace the message)
    return error


def complete_checkpoints(directory: Path) -> list[int]:
    """Steps of the checkpoints in ``directory`` whose three files all exist, ascending."""
    steps = []
    for p in Path(directory).glob("step_*.json"):
        m = _NAME.match(p.name)
        stem = p.with_suffix("")
        if m and stem.with_suffix(".safetensors").exists() and stem.with_suffix(".state.pt").exists():
            steps.append(int(m.group(1)))
    return sorted(steps)


def find_latest(directory: Path) -> Path | None:
    """The .safetensors of the checkpoint ``latest`` names, or of the newest complete one if ``latest`` is
    missing or stale; None if there is none. ``directory``: a run directory or its ``checkpoints/``."""
    directory = Path(directory)
    if (directory / "checkpoints").is_dir():
        directory = directory / "checkpoints"
    steps = complete_checkpoints(directory)
    pointer = directory / LATEST
    if pointer.exists():
        try:  # a torn or garbage pointer is as good as none
            name = pointer.read_bytes().decode("utf-8", "replace").strip()
        except OSError:
            name = ""
        m = re.fullmatch(r"step_(\d{7,})", name)
        if m and int(m.group(1)) in steps:
            return directory / f"{name}.safetensors"
    return directory / f"step_{steps[-1]:07d}.safetensors" if steps else None


def load_weights(path: str | Path) -> dict[str, torch.Tensor]:
    """A state dict from ``.safetensors``, or from a ``torch.save`` file read with ``weights_only=True``."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such file")
    if path.suffix == ".safetensors":
        try:
            return load_file(str(path))
        except (SafetensorError, OSError) as err:
            raise CheckpointError(f"{path}: not a readable safetensors file ({err})") from None
    state = safe_torch_load(path)
    if isinstance(state, dict) and isinstance(state.get("state_dict"), dict):
        state = state["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{path}: not a state dict of tensors")
    return state


def safe_torch_load(path: str | Path) -> object:
    """``torch.load(path, weights_only=True)``: tensors and plain containers only; a pickle that would build
    other objects (and could run code while doing so) is refused with ``CheckpointError``."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(f"refusing to load {path}: it is a pickle that holds more than tensors and plain "
                              f"containers, and unpickling it could execute code (torch.load weights_only=True "
                              f"rejected it: {first})") from None
    except (RuntimeError, EOFError, OSError) as err:
        raise CheckpointError(f"{path}: not a readable torch.save file ({err})") from None


# The sidecar fields driveworld reads, with their JSON types. Only "step" is always required: a resume needs
# "config" and "global_batch" (``RESUME_SIDECAR``), evaluate / visualize "config" (or the run's config.yaml).
SIDECAR_TYPES: dict[str, type] = {"step": int, "config": str, "global_batch": int, "world_size": int, "epoch": int,
                                  "position": int, "format": int, "config_hash": str}
RESUME_SIDECAR = ("config", "global_batch")
# What ``train`` restores from a state file, with its type; "rng" holds at least RNG_KEYS.
RESUME_STATE: dict[str, type] = {"optimizer": dict, "scheduler": dict, "rng": dict, "skipped_steps": int}
RNG_KEYS = ("python", "numpy", "torch")


def _kind(value: object) -> str:
    return {bool: "boolean", int: "integer", float: "number", str: "string", dict: "object", list: "list",
            type(None): "null"}.get(type(value), type(value).__name__)


def _expected(kind: type) -> str:
    return {int: "an integer", str: "a string", dict: "an object"}[kind]


def _typed(value: object, kind: type) -> bool:
    return isinstance(value, kind) and not (kind is int and isinstance(value, bool))


def read_sidecar(sidecar: str | Path, require: tuple[str, ...] = ()) -> dict:
    """A checkpoint's sidecar, checked: a JSON object whose ``step`` is a non-negative integer equal to the step
    of the file name, every field of ``SIDECAR_TYPES`` it holds of that type (``config`` a run config), and the
    fields ``require`` present. CheckpointError naming the file and the field otherwise."""
    sidecar = Path(sidecar)
    what = "a JSON object with an integer 'step'"
    try:
        meta = json.loads(sidecar.read_bytes().decode("utf-8"))
        if not isinstance(meta, dict):
            raise TypeError(f"a JSON {_kind(meta)}")
        step = meta["step"]
    except (OSError, ValueError, TypeError, KeyError) as err:  # JSONDecodeError / UnicodeDecodeError: ValueErrors
        raise CheckpointError(f"{sidecar}: not a checkpoint sidecar (expected {what}; {type(err).__name__}: {err})"
                              ) from None
    for field in ("step", *require):
        if field not in meta:
            raise CheckpointError(f"{sidecar}: the sidecar lacks the field '{field}' (driveworld writes "
                                  f"{', '.join(sorted(SIDECAR_TYPES))}); the checkpoint cannot be used here")
    for field, kind in SIDECAR_TYPES.items():
        if field in meta and not _typed(meta[field], kind):
            raise CheckpointError(f"{sidecar}: field '{field}' is a {_kind(meta[field])} ({str(meta[field])[:40]!r}),"
                                  f" expected {_expected(kind)}")
    m = _NAME.match(sidecar.name)
    if step < 0 or (m and int(m.group(1)) != step):
        raise CheckpointError(f"{sidecar}: field 'step' is {step}, but the file is the checkpoint of step "
                              f"{int(m.group(1)) if m else '?'}: a renamed or edited sidecar (resuming would restart "
                              "at the wrong step and rewrite metrics.jsonl)")
    if "config" in meta:
        from driveworld.config import ConfigError, from_yaml  # driveworld.config imports the models

        try:
            from_yaml(meta["config"])
        except (ConfigError, ValueError, TypeError) as err:
            raise CheckpointError(f"{sidecar}: field 'config' is not a run config ({_one_line(err)})") from None
    return meta


def _one_line(err: BaseException) -> str:
    return "; ".join(line.strip() for line in str(err).splitlines() if line.strip()) or type(err).__name__


def state_path(weights: Path) -> Path:
    """The state file of the checkpoint whose weights are ``weights``."""
    return weights.with_name(weights.name.split(".")[0] + ".state.pt")


def check_state(path: Path, state: object) -> dict:
    """``state`` (read from the state file ``path``) if it holds what a resume restores (``RESUME_STATE``);
    CheckpointError naming the file and the field otherwise."""
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: expected a dict of training state, got {_kind(state)}")
    for field, kind in RESUME_STATE.items():
        if field not in state:
            raise CheckpointError(f"{path}: the training state lacks '{field}' (expected {', '.join(RESUME_STATE)})")
        if not _typed(state[field], kind):
            raise CheckpointError(f"{path}: '{field}' of the training state is a {_kind(state[field])}, "
                                  f"expected {_expected(kind)}")
    absent = [k for k in RNG_KEYS if k not in state["rng"]]
    if absent:
        raise CheckpointError(f"{path}: 'rng' of the training state lacks {absent} (expected {list(RNG_KEYS)})")
    return state


def check_weights(ckpt: Checkpoint, own: dict[str, torch.Tensor], what: str = "this model",
                  ignore: tuple[str, ...] = ()) -> None:
    """CheckpointError unless the checkpoint's weights are ``own`` (a model's state dict) by name, shape and
    dtype kind: none missing, none extra (but those starting with ``ignore``), none of another shape."""
    weights = {k: v for k, v in ckpt.weights.items() if not k.startswith(ignore)} if ignore else ckpt.weights
    missing = sorted(set(own) - set(weights))
    extra = sorted(set(weights) - set(own))
    wrong = [f"{k} {tuple(v.shape)} vs {tuple(own[k].shape)}" for k, v in weights.items()
             if k in own and v.shape != own[k].shape]
    kinds = [f"{k} {str(v.dtype).removeprefix('torch.')}" for k, v in weights.items()
             if k in own and v.is_floating_point() != own[k].is_floating_point()]
    if missing or extra or wrong or kinds:
        parts = [f"{len(v)} {n} (e.g. {v[:3]})" for n, v in (("missing", missing), ("unexpected", extra),
                                                               ("of another shape", wrong), ("of another dtype", kinds))
                 if v]
        raise CheckpointError(f"{ckpt.path}: the weights do not fit {what}: {', '.join(parts)}")


def load_checkpoint(path: str | Path, require: tuple[str, ...] = ()) -> Checkpoint:
    """Load a checkpoint from its .safetensors / .json path, its ``checkpoints/`` directory or its run
    directory (the latest complete checkpoint). The sidecar is checked by ``read_sidecar`` (``require``: the
    fields the caller needs), the weights must be tensors, the state a dict; what a use needs of them is checked
    by ``check_weights`` / ``check_state``."""
    path = Path(path)
    if path.is_dir():
        found = find_latest(path)
        if found is None:
            raise CheckpointError(f"{path}: no complete checkpoint")
        path = found
    stem = path.with_name(path.name.split(".")[0])
    sidecar = stem.with_suffix(".json")
    if not sidecar.exists():
        raise CheckpointError(f"{path}: no sidecar {sidecar.name}; the checkpoint is incomplete")
    meta = read_sidecar(sidecar, require)
    weights = load_weights(stem.with_suffix(".safetensors"))
    state = safe_torch_load(stem.with_suffix(".state.pt"))
    if not isinstance(state, dict):
        raise CheckpointError(f"{stem}.state.pt: expected a dict of training state, got {_kind(state)}")
    return Checkpoint(meta["step"], weights, state, meta, stem.with_suffix(".safetensors"))
