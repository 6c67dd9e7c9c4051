"""Checkpoints under bad conditions: a full disk mid-save, corrupt or tampered files, pickles that would run code.

A full disk is simulated at the file level: the checkpoint module's ``open`` returns, for the temporary of one
chosen file, a file whose first ``write`` lands half the bytes and then raises ``OSError(ENOSPC)``, as a write
to a full file system does. Every other file is written for real.
"""

from __future__ import annotations

import errno
import json
import os
import pickle
from pathlib import Path

import pytest
import torch
from torch.utils.data import default_collate

from driveworld import files as files_mod
from driveworld.pretrain import build_model
from driveworld.train.checkpoint import (
    CheckpointError,
    CheckpointWriteError,
    complete_checkpoints,
    find_latest,
    load_checkpoint,
    load_weights,
    save_checkpoint,
)
from driveworld.train.logging import read_metrics
from driveworld.train.loop import train
from tests.train.conftest import debug_config

NO_SPACE = os.strerror(errno.ENOSPC)


def _save(directory: Path, step: int, keep_last: int = 3) -> Path:
    return save_checkpoint(directory, step, {"w": torch.full((3,), float(step))}, {"t": torch.arange(step)},
                           {"config_hash": "h"}, keep_last)


class _FullDisk:
    """A file whose first write lands half its bytes, then fails with ENOSPC."""

    def __init__(self, f) -> None:
        self._f = f

    def write(self, data) -> int:
        self._f.write(bytes(data[: len(data) // 2]))
        raise OSError(errno.ENOSPC, NO_SPACE)

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __enter__(self) -> _FullDisk:
        return self

    def __exit__(self, *exc) -> None:
        self._f.close()


def fill_disk_at(monkeypatch, name: str) -> None:
    """Writing the checkpoint file ``name`` (through its temporary sibling) fails with ENOSPC."""
    real_open = open

    def fake_open(file, mode="r", *args, **kwargs):
        f = real_open(file, mode, *args, **kwargs)
        temp = Path(file).name.startswith(".driveworld-tmp-") and Path(file).name.endswith(f"-{name}")
        return _FullDisk(f) if ("w" in mode or "x" in mode) and temp else f

    monkeypatch.setattr(files_mod, "open", fake_open, raising=False)  # checkpoints write through files.atomic_write


@pytest.mark.parametrize("name", ["step_0000004.safetensors", "step_0000004.state.pt", "step_0000004.json",
                                  "latest"])
def test_disk_full_mid_save_keeps_the_previous_checkpoint(tmp_path, monkeypatch, name):
    _save(tmp_path, 2)
    pointer = (tmp_path / "latest").read_bytes()
    fill_disk_at(monkeypatch, name)
    with pytest.raises(CheckpointWriteError) as err:
        _save(tmp_path, 4)
    monkeypatch.undo()
    # a CheckpointError (the CLI reports it in one line) and an OSError with the cause's errno
    assert isinstance(err.value, CheckpointError) and isinstance(err.value, OSError)
    assert err.value.errno == errno.ENOSPC
    assert str(err.value) == (
        f"checkpoint of step 4 not saved: writing {tmp_path / name} failed (OSError errno {errno.ENOSPC}: "
        f"{NO_SPACE}); the previous checkpoint {tmp_path / 'step_0000002.safetensors'} is still the latest "
        "complete one (free disk space, then resume)")
    assert (tmp_path / "latest").read_bytes() == pointer
    assert find_latest(tmp_path) == tmp_path / "step_0000002.safetensors"
    ckpt = load_checkpoint(tmp_path)
    assert ckpt.step == 2 and ckpt.weights["w"].tolist() == [2.0] * 3 and ckpt.state["t"].tolist() == [0, 1]
    assert not [p for p in tmp_path.iterdir() if ".tmp" in p.name]  # the half-written temporary is gone
    step4 = sorted(p.name for p in tmp_path.iterdir() if "0000004" in p.name)
    # before its sidecar exists the failed step's files are removed; a complete step 4 stays (latest is not it)
    assert step4 == ([] if name != "latest" else ["step_0000004.json", "step_0000004.safetensors",
                                                  "step_0000004.state.pt"])
    _save(tmp_path, 4)  # space freed: the next save goes through
    assert load_checkpoint(tmp_path).step == 4 and complete_checkpoints(tmp_path) == [2, 4]


def test_disk_full_on_the_first_save_says_there_is_no_checkpoint(tmp_path, monkeypatch):
    fill_disk_at(monkeypatch, "step_0000001.safetensors")
    with pytest.raises(CheckpointWriteError, match=r"step_0000001.safetensors failed \(OSError errno \d+: "
                                                   rf"{NO_SPACE}\); there is no earlier checkpoint"):
        _save(tmp_path, 1)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(CheckpointError, match="no complete checkpoint"):
        load_checkpoint(tmp_path)


def test_disk_full_during_training_stops_clearly_and_resumes_identically(tmp_path, monkeypatch, clips):
    cfg = debug_config("train.steps=4", "train.ckpt_every=2")
    straight = train(build_model(cfg), clips, default_collate, cfg, tmp_path / "a")
    fill_disk_at(monkeypatch, "step_0000004.state.pt")
    with pytest.raises(CheckpointWriteError, match=r"checkpoint of step 4 not saved: writing .*step_0000004.state.pt "
                                                   rf"failed .*{NO_SPACE}.*step_0000002.safetensors is still the "
                                                   "latest complete one"):
        train(build_model(cfg), clips, default_collate, cfg, tmp_path / "b")
    monkeypatch.undo()
    assert complete_checkpoints(tmp_path / "b" / "checkpoints") == [2]
    resumed = train(build_model(cfg), clips, default_collate, cfg, tmp_path / "b", resume=True)
    assert straight.status == resumed.status == "completed" and resumed.step == 4

    def losses(run):
        return [(r["step"], r["loss"]) for r in read_metrics(run)]

    assert losses(tmp_path / "b") == losses(tmp_path / "a")


# ------------------------------------------------------------------------------------------ corrupt files
def test_corrupt_sidecar_names_the_file(tmp_path):
    _save(tmp_path, 3)
    sidecar = tmp_path / "step_0000003.json"
    sidecar.write_text(sidecar.read_text()[:40])
    with pytest.raises(CheckpointError, match=rf"{sidecar}: not a checkpoint sidecar \(expected a JSON object with "
                                              r"an integer 'step'; JSONDecodeError"):
        load_checkpoint(tmp_path)
    sidecar.write_text(json.dumps({"weights": "step_0000003.safetensors"}))
    with pytest.raises(CheckpointError, match=r"not a checkpoint sidecar .*KeyError: 'step'"):
        load_checkpoint(tmp_path)


def test_truncated_weights_or_state_name_the_file(tmp_path):
    _save(tmp_path, 3)
    weights, state = tmp_path / "step_0000003.safetensors", tmp_path / "step_0000003.state.pt"
    good = weights.read_bytes()
    weights.write_bytes(good[:20])
    with pytest.raises(CheckpointError, match=rf"{weights}: not a readable safetensors file"):
        load_checkpoint(tmp_path)
    weights.write_bytes(good)
    state.write_bytes(state.read_bytes()[:30])
    with pytest.raises(CheckpointError, match=rf"{state}: not a readable torch.save file"):
        load_checkpoint(tmp_path)
    with pytest.raises(CheckpointError, match=rf"{tmp_path / 'absent.pt'}: no such file"):
        load_weights(tmp_path / "absent.pt")


def test_stale_or_garbage_latest_pointer_falls_back_to_the_newest_complete(tmp_path):
    for step in (1, 2):
        _save(tmp_path, step)
    (tmp_path / "latest").write_text("step_0000009\n")  # names a checkpoint that does not exist
    assert load_checkpoint(tmp_path).step == 2
    (tmp_path / "latest").write_bytes(b"\x00\xff garbage")
    assert load_checkpoint(tmp_path).step == 2
    (tmp_path / "step_0000002.state.pt").unlink()  # an incomplete newest one is not a candidate
    assert load_checkpoint(tmp_path).step == 1


def test_state_dict_of_non_tensors_is_refused(tmp_path):
    path = tmp_path / "weights.pt"
    torch.save({"w": [1.0, 2.0]}, path)
    with pytest.raises(CheckpointError, match=rf"{path}: not a state dict of tensors"):
        load_weights(path)


# ---------------------------------------------------------------------------------------- unsafe pickles
class _Touch:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def test_malicious_state_file_in_a_checkpoint_is_refused(tmp_path):
    marker = tmp_path / "PWNED"
    _save(tmp_path, 1)
    state = tmp_path / "step_0000001.state.pt"
    torch.save({"optimizer": {}, "rng": _Touch(marker)}, state)  # a tampered checkpoint
    with pytest.raises(CheckpointError, match=rf"refusing to load {state}: it is a pickle that holds more than "
                                              r"tensors and plain containers, and unpickling it could execute code"):
        load_checkpoint(tmp_path)
    raw = tmp_path / "raw.pt"  # a bare pickle (not a torch.save zip) that calls builtins.exec
    raw.write_bytes(b"cbuiltins\nexec\n(Vopen('" + str(marker).encode() + b"', 'w')\ntR.")
    with pytest.raises(CheckpointError, match=rf"refusing to load {raw}"):
        load_weights(raw)
    raw.write_bytes(pickle.dumps({"w": _Touch(marker)}, protocol=2))
    with pytest.raises(CheckpointError, match=rf"refusing to load {raw}"):
        load_weights(raw)
    assert not marker.exists()
