"""Fuzzing the data files through the public commands (issue 29, "Reliability, round two"): random byte flips
and truncations, with a fixed seed, of each data file kind: the index (.npz), the Occ3D labels.npz, the nuScenes
JSON tables and an OpenScene meta-data pickle. ``prepare`` reads the tables and the pickle, ``bench-data`` (the
cheapest command that loads clips) the index and the labels. The only allowed outcomes are success or exit 2
with one line: no traceback, no hang, and no input file changed."""

from __future__ import annotations

import hashlib
import io
import json
import shutil
import signal
import zipfile
from pathlib import Path

import numpy as np
import pytest

from driveworld.cli import main

SEED = 29
HANG_S = 60


@pytest.fixture(scope="module")
def roots(tmp_path_factory):
    """A one-scene nuScenes root (its index inside it, so that a copy of the root reads the copy) and an
    OpenScene root."""
    base = tmp_path_factory.mktemp("fuzz")
    sim = ["sim", "--preset", "tiny", "--scenes", "1", "--keyframes", "3", "--seed", "3", "--quiet", "--size",
           "32x88"]
    assert main([*sim, "--out", str(base / "nus")]) == 0
    assert main(["prepare", "--dataroot", str(base / "nus"), "--version", "v1.0-trainval", "--occ", "occ3d",
                 "--out", str(base / "nus" / "index.npz")]) == 0
    assert main([*sim, "--format", "openscene", "--out", str(base / "os")]) == 0
    return base


def _flip(data: bytes, rng: np.random.Generator, n: int) -> bytes:
    out = bytearray(data)
    for i in rng.integers(0, len(out), size=n):
        out[i] ^= 1 << int(rng.integers(0, 8))
    return bytes(out)


def _damage(path: Path, how: str, rng: np.random.Generator) -> None:
    """Damage ``path`` in place: "flip" a few bits anywhere, "truncate" it, or for a zip, "member": flip bits of
    its members' content and re-zip (the CRCs then match: the damage reaches the parsers, not just zipfile)."""
    data = path.read_bytes()
    if how == "value" and path.suffix == ".npz":  # the index: its index.json so, re-zipped
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            members = {name: zf.read(name) for name in zf.namelist()}
        members["index.json"] = json.dumps(_replace_leaf(json.loads(members["index.json"]), rng)).encode()
        with zipfile.ZipFile(path, "w") as zf:
            for name, content in members.items():
                zf.writestr(name, content)
    elif how == "value":  # well-formed JSON, one leaf of one record replaced by a value of another kind
        path.write_text(json.dumps(_replace_leaf(json.loads(data), rng)))
    elif how == "flip":
        path.write_bytes(_flip(data, rng, 4))
    elif how == "truncate":
        path.write_bytes(data[:int(rng.integers(0, len(data)))])
    else:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            members = {name: zf.read(name) for name in zf.namelist()}
        with zipfile.ZipFile(path, "w") as zf:
            for name, content in members.items():
                zf.writestr(name, _flip(content, rng, 2) if content else content)


_ODD_VALUES = (None, "x", -1, 1e300, [], {}, True, "../../etc/passwd")


def _replace_leaf(obj, rng: np.random.Generator):
    """``obj`` with one leaf, reached by random keys / indices, replaced by one of :data:`_ODD_VALUES`."""
    node = obj
    while True:
        keys = list(node) if isinstance(node, dict) else list(range(len(node)))
        if not keys:
            return obj
        key = keys[int(rng.integers(0, len(keys)))]
        if isinstance(node[key], (dict, list)) and node[key] and rng.uniform() < 0.85:
            node = node[key]
            continue
        node[key] = _ODD_VALUES[int(rng.integers(0, len(_ODD_VALUES)))]
        return obj


def _hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


class _Hang(Exception):
    pass


def _alarm(signum, frame):
    raise _Hang(f"no answer in {HANG_S} s")


def _run(argv: list[str], capsys) -> tuple[int, str]:
    previous = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(HANG_S)
    try:
        code = main(argv)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    return code, capsys.readouterr().err


def _check_outcome(code: int, err: str, what: str) -> None:
    assert code in (0, 2), f"{what}: exit {code}: {err}"
    assert "Traceback" not in err, f"{what}: {err}"
    if code == 2:
        lines = [line for line in err.strip().splitlines() if line.startswith("driveworld: error: ")]
        assert len(lines) == 1 and err.strip().splitlines()[-1] == lines[0], f"{what}: {err}"


def _tables(root: Path) -> list[str]:
    return sorted(p.name for p in (root / "v1.0-trainval").glob("*.json"))


# One damaged variant per file kind (and damage kind) and command; the RNG of each case is seeded by its name.
CASES = [("index", how) for how in ("flip", "truncate", "member", "value")] + [
    ("labels", how) for how in ("flip", "truncate", "member")] + [
    ("pickle", how) for how in ("flip", "truncate")] + [
    ("table:" + name, how) for name in ("calibrated_sensor.json", "ego_pose.json", "sample.json",
                                        "sample_annotation.json", "sample_data.json", "scene.json")
    for how in ("flip", "truncate", "value")]


@pytest.mark.parametrize("kind, how", CASES, ids=[f"{k}-{h}" for k, h in CASES])
def test_damaged_data_files_give_success_or_one_line(roots, tmp_path, capsys, kind, how):
    rng = np.random.default_rng([SEED, *(ord(c) for c in f"{kind}-{how}")])
    if kind == "pickle":
        root = Path(shutil.copytree(roots / "os", tmp_path / "os"))
        target = sorted((root / "meta_datas").rglob("*.pkl"))[0]
        argv = ["prepare", "--dataroot", str(root), "--occ", "openscene", "--out", str(tmp_path / "index.npz")]
    else:
        root = Path(shutil.copytree(roots / "nus", tmp_path / "nus"))
        if kind == "index":
            target = root / "index.npz"
        elif kind == "labels":
            target = sorted(root.glob("gts/*/*/labels.npz"))[int(rng.integers(0, 3))]
        else:
            target = root / "v1.0-trainval" / kind.split(":")[1]
        if kind in ("index", "labels"):
            argv = ["bench-data", "--index", str(root / "index.npz"), "--workers", "0", "--batches", "1", "-T", "1",
                    "-L", "1", "--label-cache-mb", "0"]
        else:
            argv = ["prepare", "--dataroot", str(root), "--version", "v1.0-trainval", "--occ", "occ3d", "--out",
                    str(tmp_path / "index.npz")]
    _damage(target, how, rng)
    before = _hashes(root)
    code, err = _run(argv, capsys)
    _check_outcome(code, err, f"{kind} {how}")
    assert _hashes(root) == before, f"{kind} {how}: an input changed"
    if code == 2 and kind != "table:" + "scene.json":
        assert str(target.name) in err or str(root) in err, err  # the message names the file (or its root)
