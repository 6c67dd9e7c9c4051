"""Fuzzing the files of a run (docs/reliability.md row 53): seeded byte flips and truncations of a checkpoint's
weights, sidecar and state, of metrics.jsonl and of config.yaml, read through the public commands (pretrain and
finetune --resume, evaluate, visualize, export-encoder, finetune --init). The only allowed outcomes are success
or exit 2 with one line: no traceback, no hang, and no file changed outside the command's own output."""

from __future__ import annotations

import hashlib
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest

from driveworld.cli import main
from driveworld.train.checkpoint import find_latest

FAST = ["model.task_prompt=false", "train.eval_every=0", "train.eval_clips=1"]
LIMIT_S = 120  # per command: a hang, not a slow machine


class Hung(BaseException):  # not an Exception: the CLI's handler must not turn it into an exit code
    pass


def _data(world: Path) -> list[str]:
    return ["--preset", "debug", "--data", str(world / "index.npz")]


@pytest.fixture(scope="module")
def runs(tiny_world, tmp_path_factory):
    """A two-step debug pre-training run and a one-step fine-tuning run from it, each with its checkpoint."""
    base = tmp_path_factory.mktemp("fuzz")
    pre, ft = base / "pre", base / "ft"
    assert main(["pretrain", *_data(tiny_world), "--out", str(pre), "--steps", "2", "--set", *FAST]) == 0
    assert main(["finetune", *_data(tiny_world), "--out", str(ft), "--init", str(pre), "--tasks", "detection",
                 "--steps", "1", "--set", *FAST]) == 0
    return pre, ft


def _file(run: Path, kind: str) -> Path:
    ckpt = find_latest(run)
    return {"weights": ckpt, "sidecar": ckpt.with_suffix(".json"),
            "state": ckpt.with_name(ckpt.name.split(".")[0] + ".state.pt"),
            "metrics": run / "metrics.jsonl", "config": run / "config.yaml"}[kind]


def _damage(path: Path, rng: np.random.Generator) -> str:
    """Flip 8 random bytes of ``path`` or truncate it at a random length; returns what was done."""
    data = bytearray(path.read_bytes())
    if rng.random() < 0.5:
        at = int(rng.integers(0, len(data)))
        path.write_bytes(bytes(data[:at]))
        return f"truncated to {at} of {len(data)} bytes"
    spots = rng.integers(0, len(data), 8)
    for i in spots:
        data[i] ^= int(rng.integers(1, 256))
    path.write_bytes(bytes(data))
    return f"flipped bytes {sorted(spots.tolist())}"


def _digest(root: Path, skip: Path | None = None) -> dict[str, str]:
    return {str(p): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != ".lock" and (skip is None or skip not in p.parents)}


def _commands(world: Path, pre: Path, ft: Path, out: Path) -> dict[str, tuple[Path, list[str], list[str]]]:
    """command -> (the run it reads, its argv, the file kinds it reads). Resumes continue to the checkpoint's
    own step (nothing left to train: only the files are exercised); evaluate and visualize write elsewhere."""
    every = ["weights", "sidecar", "state", "metrics", "config"]
    return {
        "pretrain --resume": (pre, ["pretrain", *_data(world), "--out", str(pre), "--steps", "2", "--resume"], every),
        "finetune --resume": (ft, ["finetune", *_data(world), "--out", str(ft), "--init", "PRE", "--tasks",
                                   "detection", "--steps", "1", "--resume", "--set", *FAST], every),
        "evaluate": (ft, ["evaluate", str(ft), "--out", str(out)], ["weights", "sidecar", "state"]),
        "visualize": (pre, ["visualize", str(pre), "--out", str(out)], ["weights", "sidecar", "metrics"]),
        "export-encoder": (pre, ["export-encoder", str(pre), str(out / "enc.safetensors")],
                           ["weights", "sidecar", "state"]),
        "finetune --init": (pre, ["finetune", *_data(world), "--out", str(out / "ft"), "--init", str(pre), "--tasks",
                                  "detection", "--steps", "1", "--set", *FAST], ["weights", "sidecar"]),
    }


CASES = [(c, k) for c, (_, _, kinds) in _commands(Path(), Path(), Path(), Path()).items() for k in kinds]


@pytest.mark.parametrize("command, kind", CASES, ids=[f"{c}-{k}" for c, k in CASES])
def test_a_damaged_run_file_gives_success_or_one_line(runs, tiny_world, tmp_path, capsys, command, kind):
    pre, ft = (shutil.copytree(run, tmp_path / run.name) for run in runs)
    out = tmp_path / "out"
    run, argv, _ = _commands(tiny_world, pre, ft, out)[command]
    argv = [str(pre) if a == "PRE" else a for a in argv]
    rng = np.random.default_rng(CASES.index((command, kind)))  # a fixed seed per case
    what = _damage(_file(run, kind), rng)
    resumes = "--resume" in argv
    before = {"world": _digest(tiny_world), "inputs": _digest(tmp_path, skip=out) if not resumes else
              _digest(pre if run is ft else ft)}

    def hung(signum, frame):
        raise Hung(f"{command} on a damaged {kind} ({what}) ran past {LIMIT_S} s")

    previous = signal.signal(signal.SIGALRM, hung)
    signal.alarm(LIMIT_S)
    try:
        capsys.readouterr()
        code = main(argv)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    err = capsys.readouterr().err
    assert code in (0, 2), (what, code, err)
    assert "Traceback" not in err, (what, err)
    if code == 2:
        lines = [line for line in err.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("driveworld: error: "), (what, lines)
    assert _digest(tiny_world) == before["world"]
    # only the command's own output changed: --out for evaluate / visualize / export / a new fine-tuning, the
    # resumed run itself for a resume
    after = _digest(tmp_path, skip=out) if not resumes else _digest(pre if run is ft else ft)
    assert after == before["inputs"], what
