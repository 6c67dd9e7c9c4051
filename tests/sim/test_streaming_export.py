"""Streaming export: each scene is written as it arrives, only a light record of it is kept until the end."""

from __future__ import annotations

import dataclasses
import gc
import hashlib
import json
import pickle
import weakref
from collections.abc import Callable, Iterable, Iterator
from copy import deepcopy
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from nuscenes.nuscenes import NuScenes

from driveworld import cli
from driveworld.sim.export import NuScenesStream, export_nuscenes, export_nuscenes_stream
from driveworld.sim.export_openscene import OpenSceneStream, export_openscene, export_openscene_stream
from driveworld.sim.export_tables import validate_scenes
from driveworld.sim.record import SceneRecord
from driveworld.sim.world import WORLD_FILE, WORLD_PRESETS, generate_world
from tests.sim.conftest import HEIGHT, N_FRAMES, WIDTH

VERSION = "v1.0-trainval"
# (list exporter, streaming exporter) per format, both called as f(scenes, out, overwrite=...).
EXPORTERS: dict[str, tuple[Callable[..., Path], Callable[..., Path]]] = {
    "nuscenes": (export_nuscenes, export_nuscenes_stream),
    "openscene": (export_openscene, export_openscene_stream),
}


@pytest.fixture(scope="module")
def tiny_world() -> list[SceneRecord]:
    """Two simulated scenes of one town (sharing one map raster object), 2 keyframes each."""
    return list(generate_world(dataclasses.replace(WORLD_PRESETS["tiny"], keyframes=2), 2, seed=3))


def _hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _heavy(scene: SceneRecord) -> list[np.ndarray]:
    """Every per-frame array the streaming export must not keep: images, lidar, labels, flow, maps."""
    arrays = []
    for f in scene.frames:
        arrays += [*f.images.values(), f.lidar, f.occ_semantics, f.mask_lidar, f.mask_camera, f.flow,
                   *f.depth.values(), *f.semantic.values(), *f.openscene.values()]
    return arrays


def _assert_released(refs: list[weakref.ref]) -> None:
    gc.collect()
    held = sum(ref() is not None for ref in refs)
    assert held == 0, f"{held} of {len(refs)} heavy arrays of the previous scene are still referenced"


def _tracked(scenes: Iterable[SceneRecord], refs: list[weakref.ref]) -> Iterator[SceneRecord]:
    """Yield a private deep copy of each scene, like a simulator; before producing the next one, check that
    the consumer let go of every heavy array of the last (``refs`` holds weak references to them)."""
    for scene in scenes:
        _assert_released(refs)
        fresh = deepcopy(scene)
        refs[:] = [weakref.ref(a) for a in _heavy(fresh)]
        yield fresh
        del fresh


def _failing(scenes: list[SceneRecord], error: BaseException) -> Iterator[SceneRecord]:
    yield scenes[0]
    raise error


def _bad_pose(scene: SceneRecord) -> SceneRecord:
    frames = list(scene.frames)
    pose = frames[2].ego2global.copy()
    pose[0, 3] = np.nan
    frames[2] = replace(frames[2], ego2global=pose)
    return replace(scene, frames=frames)


# --------------------------------------------------------------------------------------------------- identity
@pytest.mark.parametrize("kind", EXPORTERS)
@pytest.mark.parametrize("world", ["synthetic", "tiny"])
def test_streamed_export_is_byte_identical_and_drops_each_scene(kind: str, world: str, request: pytest.FixtureRequest,
                                                                tmp_path: Path) -> None:
    scenes = request.getfixturevalue("synthetic_scenes" if world == "synthetic" else "tiny_world")
    export_list, export_stream = EXPORTERS[kind]
    expected = _hashes(export_list(scenes, tmp_path / "list"))
    refs: list[weakref.ref] = []
    streamed = export_stream(_tracked(scenes, refs), tmp_path / "stream")
    _assert_released(refs)  # the last scene too, once the export is done
    assert _hashes(streamed) == expected  # same relative paths, same bytes
    assert sorted(p.name for p in tmp_path.iterdir()) == ["list", "stream"]
    if kind == "nuscenes" and world == "synthetic":
        # The synthetic raster starts at negative coordinates: the CAN poses and tables written at the end carry
        # a global offset that no per-scene file may depend on.
        meta = json.loads((streamed / "driveworld_meta.json").read_text())
        assert meta["global_offset"]["town-a"] == [20.0, 10.0]


def test_light_records_keep_only_what_the_end_of_export_reads(synthetic_scenes: list[SceneRecord],
                                                              tmp_path: Path) -> None:
    with NuScenesStream(tmp_path / "root") as export:
        for scene in synthetic_scenes:
            export.add(deepcopy(scene))  # raster contents equal, objects distinct: stored once all the same
        kept = export.scenes
        assert [s.name for s in kept] == [s.name for s in synthetic_scenes]
        for light in kept:
            assert len(light.frames) == N_FRAMES and light.map_raster is None
            assert sum(a.nbytes for a in _heavy(light)) == 0
            for frame in light.frames:
                assert {a.shape for a in frame.images.values()} == {(HEIGHT, WIDTH, 0)}  # H, W for sample_data
                assert not frame.depth and not frame.semantic and not frame.openscene
                assert frame.annotations and frame.ego2global.shape == (4, 4)
            assert light.can and light.calibration
        assert len(export._masks["town-a"]) == 1
        full = len(pickle.dumps(synthetic_scenes))
        assert len(pickle.dumps(kept)) < 0.02 * full, "light records should be a tiny fraction of the scenes"
    assert (tmp_path / "root" / VERSION / "sample.json").exists()
    # The exporter never strips the caller's own records.
    assert all(a.size for a in _heavy(synthetic_scenes[0]))

    with OpenSceneStream(tmp_path / "os") as os_export:
        for scene in synthetic_scenes:
            os_export.add(scene)
        assert os_export.logs == {"train": ["driveworld-town-a-scene-0001"],
                                  "val": ["driveworld-town-a-scene-0002"]}


# ------------------------------------------------------------------------------------------------------ errors
@pytest.mark.parametrize("kind", EXPORTERS)
@pytest.mark.parametrize("error", [RuntimeError("simulator crashed"), KeyboardInterrupt()])
def test_failing_generator_leaves_nothing(kind: str, error: BaseException, synthetic_scenes: list[SceneRecord],
                                          tmp_path: Path) -> None:
    _, export_stream = EXPORTERS[kind]
    with pytest.raises(type(error)):
        export_stream(_failing(synthetic_scenes, error), tmp_path / "root")
    assert list(tmp_path.iterdir()) == []  # no root, no temporary sibling

    out = tmp_path / "root"
    out.mkdir()
    (out / "keep.txt").write_text("user data")
    with pytest.raises(type(error)):
        export_stream(_failing(synthetic_scenes, error), out, overwrite=True)
    assert _hashes(out) == {"keep.txt": hashlib.sha256(b"user data").hexdigest()}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["root"]


@pytest.mark.parametrize("kind", EXPORTERS)
def test_invalid_second_scene_raises_todays_error(kind: str, synthetic_scenes: list[SceneRecord],
                                                  tmp_path: Path) -> None:
    export_list, export_stream = EXPORTERS[kind]
    scenes = [synthetic_scenes[0], _bad_pose(synthetic_scenes[1])]
    with pytest.raises(ValueError, match="scene-0002 frame 2 ego2global") as todays:
        validate_scenes(scenes)  # the validation the exporters have always run
    for export in (export_stream, export_list):
        with pytest.raises(ValueError) as raised:
            export(iter(scenes) if export is export_stream else scenes, tmp_path / "root")
        assert str(raised.value) == str(todays.value)
        assert list(tmp_path.iterdir()) == []

    twice = [synthetic_scenes[0], synthetic_scenes[0]]
    for export in (export_stream, export_list):
        with pytest.raises(ValueError, match=r"^duplicate scene names: \['scene-0001'\]$"):
            export(iter(twice) if export is export_stream else twice, tmp_path / "root")
    with pytest.raises(ValueError, match="no scenes to export"):
        export_stream(iter([]), tmp_path / "root")
    assert list(tmp_path.iterdir()) == []


def test_openscene_label_error_names_scene_frame_and_field(synthetic_scenes: list[SceneRecord],
                                                           tmp_path: Path) -> None:
    frames = list(synthetic_scenes[1].frames)
    frames[1] = replace(frames[1], openscene={**frames[1].openscene, "semantics": np.zeros((10, 10, 10), np.uint8)})
    scenes = [synthetic_scenes[0], replace(synthetic_scenes[1], frames=frames)]
    with pytest.raises(ValueError, match=r"scene scene-0002 frame 1 openscene\['semantics'\]: shape"):
        export_openscene_stream(iter(scenes), tmp_path / "root")
    assert list(tmp_path.iterdir()) == []


def test_a_caught_add_error_still_abandons_the_export(synthetic_scenes: list[SceneRecord], tmp_path: Path) -> None:
    with pytest.raises(RuntimeError, match="earlier add"), NuScenesStream(tmp_path / "root") as export:
        export.add(synthetic_scenes[0])
        with pytest.raises(ValueError):
            export.add(_bad_pose(synthetic_scenes[1]))
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(RuntimeError, match="open export"):
        export.add(synthetic_scenes[0])


# --------------------------------------------------------------------------------------------------------- CLI
@pytest.mark.parametrize("kind", EXPORTERS)
def test_cli_sim_streams_scenes_into_a_readable_root(kind: str, synthetic_scenes: list[SceneRecord],
                                                     tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    refs: list[weakref.ref] = []
    monkeypatch.setattr(cli, "generate_world", lambda cfg, n, seed, workers=1: _tracked(synthetic_scenes[:n], refs))
    out, preview = tmp_path / "root", tmp_path / "preview.png"
    assert cli.main(["sim", "--scenes", "2", "--format", kind, "--out", str(out), "--preview", str(preview),
                     "--quiet"]) == 0
    _assert_released(refs)
    stdout = capsys.readouterr().out
    assert f"preview written to {preview}" in stdout and "2 scenes, 8 keyframes in" in stdout
    assert preview.stat().st_size > 0
    export_list, _ = EXPORTERS[kind]
    written = _hashes(out)
    record = json.loads((out / WORLD_FILE).read_text())  # the command also records how the scenes were made
    assert record["scenes"] == 2 and record["seed"] == 0 and record["config"]["image_size"]
    del written[WORLD_FILE]
    assert written == _hashes(export_list(synthetic_scenes, tmp_path / "reference"))
    if kind == "nuscenes":
        nusc = NuScenes(VERSION, str(out), verbose=False)
        assert len(nusc.scene) == 2 and len(nusc.sample) == 2 * N_FRAMES


def test_cli_preview_alone_keeps_no_scene(synthetic_scenes: list[SceneRecord], tmp_path: Path,
                                          monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    refs: list[weakref.ref] = []
    monkeypatch.setattr(cli, "generate_world", lambda cfg, n, seed, workers=1: _tracked(synthetic_scenes[:n], refs))
    assert cli.main(["sim", "--scenes", "2", "--preview", str(tmp_path / "p.png"), "--quiet"]) == 0
    _assert_released(refs)
    assert "2 scenes, 8 keyframes in" in capsys.readouterr().out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.png"]


def test_cli_rejects_a_bad_version_before_simulating(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    def no_simulation(*_args):
        raise AssertionError("simulated although the export could not be written")

    monkeypatch.setattr(cli, "generate_world", no_simulation)
    assert cli.main(["sim", "--out", str(tmp_path / "root"), "--version", "../up"]) == 2
    assert "plain directory name" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
