"""``driveworld prepare``: the index agrees with the exported world; unsafe or broken input is refused."""

from __future__ import annotations

import argparse
import json
import os
import pickle

import numpy as np
import pytest

from driveworld.classes import CAMERAS, NUSC_DETECTION_CLASSES
from driveworld.data import DataError
from driveworld.data.index import ClipIndex
from driveworld.data.openscene import UnsafePickleError, restricted_load
from driveworld.data.prepare import build_index, register


def test_index_matches_the_world_it_was_exported_from(world):
    index = ClipIndex.load(world.nus_index)
    a = index.arrays
    assert [s["name"] for s in index.scenes] == [s.name for s in world.scenes] and index.cameras == list(CAMERAS)
    assert index.grid.shape == (200, 200, 16) and index.meta["maps"]["town-00"]["kind"] == "driveworld"
    for scene, record in zip(index.scenes, world.scenes, strict=True):
        assert scene["stop"] - scene["start"] == len(record.frames) and scene["split"] == "train"
        cams = [c for c in record.calibration if c.modality == "camera"]
        for i, frame in enumerate(record.frames):
            s = scene["start"] + i
            assert a["timestamps"][s] == frame.timestamp_us and np.allclose(a["ego2global"][s], frame.ego2global)
            assert a["command"][s] == frame.command
            assert [p.split("/")[1] for p in index.samples[s]["cams"]] == list(CAMERAS)
            assert np.allclose(a["intrinsics"][s], [c.intrinsic for c in cams])
            assert np.allclose(a["cam2ego"][s], [c.sensor2ego for c in cams], atol=1e-9)
            boxes, labels, _ = index.boxes(s)
            assert len(boxes) == len(frame.annotations)
            centers = (np.c_[[x.center for x in frame.annotations], np.ones(len(boxes))]
                       @ np.linalg.inv(frame.ego2global).T)[:, :3]
            assert np.allclose(boxes[:, :3], centers, atol=1e-6)
            assert np.allclose(boxes[:, 3:6], [x.size_wlh for x in frame.annotations], atol=1e-6)
            assert {NUSC_DETECTION_CLASSES[k] for k in labels} <= set(NUSC_DETECTION_CLASSES)
    # A track id follows one instance token through its scene.
    ids = a["box_ids"][a["box_offsets"][0]:a["box_offsets"][index.scenes[0]["stop"]]]
    assert len(np.unique(ids)) < len(ids)


def test_openscene_index_agrees_with_the_nuscenes_one(world):
    nus, oss = ClipIndex.load(world.nus_index), ClipIndex.load(world.os_index)
    assert oss.meta["format"] == "openscene" and oss.grid.name == "openscene"
    for name in ("timestamps", "ego2global", "intrinsics", "cam2ego", "box_ids"):
        assert np.allclose(nus.arrays[name], oss.arrays[name], atol=1e-6), name
    assert np.allclose(nus.arrays["boxes"][:, :6], oss.arrays["boxes"][:, :6], atol=1e-6)
    assert np.allclose(nus.arrays["actions"], oss.arrays["actions"], atol=1e-6)  # speed + yaw-rate steering
    assert [s["commands"] for s in oss.scenes] == ["source", "source"]
    assert np.array_equal(nus.arrays["command"], oss.arrays["command"])


class Exploit:
    def __reduce__(self):
        return os.system, ("echo pwned",)


def test_restricted_unpickler_refuses_code_and_names_the_global(tmp_path):
    good = tmp_path / "good.pkl"
    good.write_bytes(pickle.dumps([{"a": np.arange(3), "b": ("x", 1.5, None)}], protocol=2))
    assert np.array_equal(restricted_load(good)[0]["a"], np.arange(3))
    evil = tmp_path / "evil.pkl"
    evil.write_bytes(pickle.dumps([{"token": Exploit()}]))
    with pytest.raises(UnsafePickleError, match=r"evil.pkl: refused to unpickle the global (posix|os)\.system"):
        restricted_load(evil)
    sneaky = tmp_path / "eval.pkl"
    sneaky.write_bytes(b"cbuiltins\neval\n(S'1+1'\ntR.")
    with pytest.raises(UnsafePickleError, match="builtins.eval"):
        restricted_load(sneaky)
    cut = tmp_path / "cut.pkl"
    cut.write_bytes(good.read_bytes()[:20])
    with pytest.raises(DataError, match="cut.pkl: truncated or corrupt pickle"):
        restricted_load(cut)


def test_malicious_openscene_root_is_refused_by_prepare(world, tmp_path):
    root = world.copy_root(tmp_path / "os", world.os_root)
    victim = sorted((root / "meta_datas").glob("*/*.pkl"))[0]
    victim.write_bytes(pickle.dumps([{"token": Exploit()}]))
    with pytest.raises(UnsafePickleError, match=f"{victim.name}: refused to unpickle"):
        build_index(root, "v1.0", "openscene", tmp_path / "index.npz")
    assert not (tmp_path / "index.npz").exists()


def test_non_finite_pose_raises_or_is_recorded(world, tmp_path):
    root = world.copy_root(tmp_path / "nan")
    table = root / "v1.0-trainval" / "ego_pose.json"
    poses = json.loads(table.read_text())
    sd = json.loads((root / "v1.0-trainval" / "sample_data.json").read_text())
    lidar = next(r for r in sd if "LIDAR_TOP" in r["filename"] and "scene-0002" in r["filename"])
    next(p for p in poses if p["token"] == lidar["ego_pose_token"])["translation"][0] = float("nan")
    table.write_text(json.dumps(poses))
    with pytest.raises(DataError, match=r"scene scene-0002 sample \w+: ego2global is not finite"):
        build_index(root, "v1.0-trainval", "occ3d", tmp_path / "index.npz")
    path = build_index(root, "v1.0-trainval", "occ3d", tmp_path / "index.npz", on_error="skip")
    bad = [s for s in ClipIndex.load(path).samples if s["problems"]]
    assert bad and all("scene-0002" in p for s in bad for p in s["problems"])


def test_prepare_rejects_mismatched_roots_and_writes_atomically(world, tmp_path, monkeypatch):
    with pytest.raises(DataError, match="goes with --occ occ3d"):
        build_index(world.nus_root, "v1.0-trainval", "openscene", tmp_path / "x.npz")
    with pytest.raises(DataError, match="neither a nuScenes root"):
        build_index(tmp_path, "v1.0-trainval", "occ3d", tmp_path / "x.npz")
    out = build_index(world.nus_root, "v1.0-trainval", "occ3d", tmp_path / "index.npz", split="train")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["index.npz"]  # no temporary left behind
    before = out.read_bytes()

    def disk_full(*args, **kwargs):
        raise OSError("No space left on device")

    monkeypatch.setattr(np.lib.format, "write_array", disk_full)
    with pytest.raises(OSError, match="No space"):
        build_index(world.nus_root, "v1.0-trainval", "occ3d", out)
    monkeypatch.undo()
    assert out.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["index.npz"]
    out.write_bytes(out.read_bytes()[:100])
    with pytest.raises(DataError, match="not a driveworld index or truncated"):
        ClipIndex.load(out)


def test_prepare_command_line(world, tmp_path, capsys):
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["prepare", "--dataroot", str(world.nus_root), "--occ", "occ3d", "--out",
                              str(tmp_path / "i.npz")])
    assert args.func(args) == 0 and "18 samples in 2 scenes" in capsys.readouterr().out
    args = parser.parse_args(["prepare", "--dataroot", str(tmp_path), "--occ", "occ3d", "--out", str(tmp_path / "j")])
    assert args.func(args) == 2 and "neither a nuScenes root" in capsys.readouterr().err
