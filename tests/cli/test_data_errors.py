"""Reliability, round two: temporaries and interrupted or failed writes (docs/reliability.md rows 54-55). A
temporary carries driveworld's name and the writer's pid, so the next command writing beside it removes it once
its process is gone and says so in one line; SIGTERM and Ctrl-C clean up and exit 143 / 130 with one line; a
full disk in sim, prepare or export-encoder is one line, exit 2, with nothing half-written."""

from __future__ import annotations

import errno
import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from driveworld import files
from driveworld.cli import main

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("errors3") / "world"
    assert main(["sim", "--preset", "tiny", "--scenes", "1", "--keyframes", "3", "--seed", "2", "--out", str(root),
                 "--quiet"]) == 0
    return root


def _prepare(root: Path, out: Path) -> list[str]:
    return ["prepare", "--dataroot", str(root), "--version", "v1.0-trainval", "--occ", "occ3d", "--out", str(out)]


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def _hash(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _err_lines(capsys) -> list[str]:
    return capsys.readouterr().err.strip().splitlines()


def test_the_next_run_sweeps_stale_temporaries_and_says_so(world, tmp_path, capsys):
    dead = _dead_pid()
    stale_file = tmp_path / f".driveworld-tmp-{dead}-0123abcd-index.npz"
    stale_file.write_bytes(b"")  # what a kill -9 mid-write leaves
    stale_dir = tmp_path / f".driveworld-tmp-{dead}-89abcdef-world"
    (stale_dir / "samples").mkdir(parents=True)
    moved_aside = tmp_path / f".driveworld-tmp-old-{dead}-00000000-kept"  # killed between a replacement's renames
    moved_aside.mkdir()
    live = tmp_path / f".driveworld-tmp-{os.getpid()}-11111111-index.npz"  # a live writer's: not ours to remove
    live.write_bytes(b"x")
    other = tmp_path / ".index.npz.abc.tmp"  # not driveworld's name: never touched
    other.write_bytes(b"y")
    assert main(_prepare(world, tmp_path / "index.npz")) == 0
    lines = [line for line in _err_lines(capsys) if "temporary" in line]
    assert len(lines) == 1 and lines[0].startswith(f"driveworld prepare: 3 temporary file(s) left in {tmp_path} by "
                                                   "an interrupted driveworld process: ")
    assert f"removed {stale_file.name}" in lines[0] and f"restored kept from {moved_aside.name}" in lines[0]
    assert not stale_file.exists() and not stale_dir.exists() and (tmp_path / "kept").is_dir()
    assert live.exists() and other.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(files.TEMP_PREFIX) and p != live]
    assert main(_prepare(world, tmp_path / "index.npz")) == 0  # clean now: no line
    assert not [line for line in _err_lines(capsys) if "temporary" in line]


def _sim(out: Path, *extra: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO / "src"), "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "driveworld", "sim", "--preset", "tiny", "--scenes", "40",
                             "--keyframes", "4", "--out", str(out), "--quiet", *extra], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_temp(folder: Path, proc: subprocess.Popen) -> Path:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        found = [p for p in folder.iterdir() if p.name.startswith(f"{files.TEMP_PREFIX}{proc.pid}-")]
        if found and any(found[0].rglob("*.jpg")):
            return found[0]
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.2)
    proc.kill()
    raise AssertionError("sim wrote no temporary root in 60 s")


def test_sigkill_leaves_a_temporary_that_a_sigterm_run_sweeps_and_cleans_up_after(tmp_path):
    killed = _sim(tmp_path / "world")
    temp = _wait_for_temp(tmp_path, killed)
    killed.send_signal(signal.SIGKILL)
    killed.communicate(timeout=30)
    assert temp.is_dir()  # nothing can clean up after SIGKILL
    termed = _sim(tmp_path / "world")
    temp2 = _wait_for_temp(tmp_path, termed)
    termed.send_signal(signal.SIGTERM)
    _, err = termed.communicate(timeout=60)
    assert termed.returncode == 143, err
    lines = err.strip().splitlines()
    assert "Traceback" not in err and len(lines) == 2, lines
    assert lines[0].startswith(f"driveworld sim: 1 temporary file(s) left in {tmp_path}") and temp.name in lines[0]
    assert lines[1] == "driveworld sim: terminated"
    assert not temp.exists() and not temp2.exists() and not (tmp_path / "world").exists()


def test_ctrl_c_in_sim_and_prepare_is_one_line_and_removes_the_temporary(world, tmp_path, monkeypatch, capsys):
    from driveworld.data import index as index_mod
    from driveworld.sim import export

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(export, "write_jpg", interrupt)
    assert main(["sim", "--preset", "tiny", "--scenes", "1", "--keyframes", "2", "--out", str(tmp_path / "w"),
                 "--quiet"]) == 130
    assert _err_lines(capsys) == ["driveworld sim: interrupted"]
    monkeypatch.setattr(index_mod.np.lib.format, "write_array", interrupt)
    assert main(_prepare(world, tmp_path / "index.npz")) == 130
    assert _err_lines(capsys) == ["driveworld prepare: interrupted"]
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def _enospc(*args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(args[0]) if args else None)


def test_disk_full_in_sim_and_prepare_is_one_line_and_writes_nothing(world, tmp_path, monkeypatch, capsys):
    from driveworld.data import index as index_mod
    from driveworld.sim import export

    assert main(_prepare(world, tmp_path / "index.npz")) == 0
    before = _hash(tmp_path / "index.npz")
    capsys.readouterr()
    with monkeypatch.context() as m:
        m.setattr(export, "write_jpg", _enospc)
        assert main(["sim", "--preset", "tiny", "--scenes", "1", "--keyframes", "2", "--out", str(tmp_path / "w"),
                     "--quiet"]) == 2
    (line,) = _err_lines(capsys)
    assert line.startswith(f"driveworld: error: [Errno 28] {tmp_path / 'w'}: the export failed writing samples/")
    assert line.endswith(f"(No space left on device); the partial export was removed and {tmp_path / 'w'} is as it "
                         "was")
    with monkeypatch.context() as m:
        m.setattr(index_mod.os, "fsync", _enospc)
        assert main([*_prepare(world, tmp_path / "index.npz"), "--overwrite"]) == 2
    (line,) = _err_lines(capsys)
    assert line == (f"driveworld: error: [Errno 28] {tmp_path / 'index.npz'}: writing the index failed (No space "
                    f"left on device); the temporary was removed and {tmp_path / 'index.npz'} is as it was")
    assert _hash(tmp_path / "index.npz") == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["index.npz"]


def test_disk_full_in_export_encoder_keeps_the_old_export_and_its_sidecar(tmp_path, monkeypatch, capsys):
    weights = tmp_path / "weights.safetensors"
    save_file({"encoder.backbone.conv1.weight": torch.ones(2, 3, 1, 1)}, weights)
    out = tmp_path / "out" / "encoder.safetensors"
    assert main(["export-encoder", str(weights), str(out)]) == 0
    old = (_hash(out), _hash(out.with_suffix(".json")))
    save_file({"encoder.backbone.conv1.weight": torch.zeros(2, 3, 1, 1)}, weights)
    capsys.readouterr()
    calls = []

    def second_fsync_fails(fd):  # the encoder's temporary is written, the sidecar's is not
        calls.append(fd)
        if len(calls) == 2:
            _enospc()

    monkeypatch.setattr(files.os, "fsync", second_fsync_fails)
    assert main(["export-encoder", str(weights), str(out)]) == 2
    (line,) = _err_lines(capsys)
    assert line == (f"driveworld: error: [Errno 28] {out}: export-encoder failed writing it (No space left on "
                    f"device); {out} and its sidecar are as they were")
    assert (_hash(out), _hash(out.with_suffix(".json"))) == old
    assert sorted(p.name for p in out.parent.iterdir()) == ["encoder.json", "encoder.safetensors"]
