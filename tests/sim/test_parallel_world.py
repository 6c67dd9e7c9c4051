"""`generate_world(..., workers=N)` and `driveworld sim --workers N`: the same scenes as the serial run, in order."""

from __future__ import annotations

import dataclasses
import multiprocessing
from pathlib import Path

import numpy as np
import pytest

from driveworld import cli
from driveworld.sim.world import WORLD_PRESETS, generate_world

# Two scenes per town, so that three scenes span two towns and a worker has to switch town; a short warm-up and
# one small keyframe keep a scene under a second.
CFG = dataclasses.replace(WORLD_PRESETS["tiny"], keyframes=1, scenes_per_location=2, image_size=(32, 88),
                          warmup_s=1.0)


def _differences(a: object, b: object, path: str = "scene") -> list[str]:
    """Where two records differ: every array (dtype, shape and values exactly), number and string, recursively
    through dataclasses, dicts and sequences."""
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        if type(a) is not type(b):
            return [f"{path}: {type(a).__name__} vs {type(b).__name__}"]
        return [d for f in dataclasses.fields(a)
                for d in _differences(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")]
    if isinstance(a, dict):
        if not isinstance(b, dict) or a.keys() != b.keys():
            return [f"{path}: keys differ"]
        return [d for k in a for d in _differences(a[k], b[k], f"{path}[{k!r}]")]
    if isinstance(a, list | tuple):
        if not isinstance(b, list | tuple) or len(a) != len(b):
            return [f"{path}: lengths differ"]
        return [d for k, (x, y) in enumerate(zip(a, b, strict=True)) for d in _differences(x, y, f"{path}[{k}]")]
    if isinstance(a, np.ndarray):
        same = isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
        return [] if same else [f"{path}: arrays differ"]
    return [] if type(a) is type(b) and a == b else [f"{path}: {a!r} vs {b!r}"]


def test_two_workers_give_the_serial_scenes_in_order() -> None:
    serial = list(generate_world(CFG, 3, seed=5))
    parallel = list(generate_world(CFG, 3, seed=5, workers=2))
    assert [s.name for s in parallel] == ["scene-0001", "scene-0002", "scene-0003"]
    assert [s.location for s in parallel] == ["town-00", "town-00", "town-01"]
    assert [s.split for s in parallel] == ["train", "train", "val"]
    for a, b in zip(serial, parallel, strict=True):
        # images, depth, lidar, occupancy, ego poses, annotation boxes, calibration, CAN, map: all exactly equal
        assert a.frames[0].annotations and a.frames[0].images
        assert _differences(a, b, a.name) == []
    assert _differences(serial[0], serial[1]) != []  # the comparison sees a different scene
    assert multiprocessing.active_children() == []


def test_stopping_early_ends_the_workers() -> None:
    scenes = generate_world(CFG, 4, seed=5, workers=2)
    assert next(scenes).name == "scene-0001"
    scenes.close()  # a consumer that stops (an export error, Ctrl-C) must not leave processes simulating
    assert multiprocessing.active_children() == []


def test_workers_below_one_are_refused() -> None:
    with pytest.raises(ValueError, match="workers"):
        next(generate_world(CFG, 3, seed=5, workers=0))


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_cli_roots_of_one_and_two_workers_are_byte_identical(tmp_path: Path) -> None:
    roots = {}
    for workers in (1, 2):
        roots[workers] = tmp_path / f"w{workers}"
        assert cli.main(["sim", "--scenes", "3", "--seed", "4", "--keyframes", "1", "--size", "32x88", "--workers",
                         str(workers), "--out", str(roots[workers]), "--quiet"]) == 0
    serial, parallel = _files(roots[1]), _files(roots[2])
    assert any(name.endswith(".jpg") for name in serial) and any(name.endswith(".json") for name in serial)
    assert serial.keys() == parallel.keys()
    assert [name for name in serial if serial[name] != parallel[name]] == []


def test_cli_refuses_negative_workers(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(cli, "generate_world", lambda *a, **k: pytest.fail("simulated despite a bad --workers"))
    assert cli.main(["sim", "--workers", "-1", "--out", str(tmp_path / "root")]) == 2
    err = capsys.readouterr().err.strip()
    assert "--workers -1" in err and len(err.splitlines()) == 1
    assert list(tmp_path.iterdir()) == []
