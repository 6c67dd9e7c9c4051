"""Bad inputs: each raises an error naming the file or field and what was expected (docs/reliability.md).

Classes already covered elsewhere (missing / undecodable image, truncated and wrong-shape occupancy, NaN ego pose,
a scene shorter than T + L, missing CAN data, a truncated index, unknown config keys and wrong types, pickles that
run code) are listed in the table of docs/reliability.md with their tests; this file holds the others. Tests that
corrupt files work on a private copy of the shared world's root (``world.copy_root``).
"""

from __future__ import annotations

import json
import logging
import os
import pickle
import shutil
import subprocess
import zipfile

import numpy as np
import pytest
from PIL import Image

from driveworld.config import ConfigError, load_config
from driveworld.core import OPENSCENE_GRID
from driveworld.data import DataError
from driveworld.data.dataset import ClipDataset
from driveworld.data.index import ClipIndex, write_index
from driveworld.data.occupancy import read_flow, read_openscene
from driveworld.data.openscene import UnsafePickleError, read_openscene_root, restricted_load
from driveworld.data.prepare import build_index

T, L = 4, 4
VERSION = "v1.0-trainval"


def _table(root, name):
    return json.loads((root / VERSION / f"{name}.json").read_text())


def _put(root, name, records):
    (root / VERSION / f"{name}.json").write_text(json.dumps(records))


def _lidar_pose_token(root, scene):
    sd = _table(root, "sample_data")
    return next(r for r in sd if r["filename"].startswith("samples/LIDAR_TOP/") and scene in r["filename"])[
        "ego_pose_token"]


def _edited_index(world, tmp_path, name, edit):
    """The nuScenes index with ``edit(meta, arrays)`` applied, written to ``tmp_path / name``."""
    index = ClipIndex.load(world.nus_index)
    edit(index.meta, index.arrays)
    return write_index(tmp_path / name, index.meta, index.arrays)


def _dataset(world, root, **kw):
    return ClipDataset(world.nus_index, dataroot=root, **{"T": T, "L": L, "occ_size": (25, 25, 2), "flow": False,
                                                          **kw})


def _openscene_copy(world, tmp_path):
    """An OpenScene root whose meta data are private copies (images and labels are links to the shared ones)."""
    root = tmp_path / "os"
    shutil.copytree(world.os_root / "meta_datas", root / "meta_datas")
    shutil.copy(world.os_root / "driveworld_meta.json", root / "driveworld_meta.json")
    for name in ("sensor_blobs", "occupancy"):
        (root / name).symlink_to(world.os_root / name, target_is_directory=True)
    return root, sorted((root / "meta_datas").glob("*/*.pkl"))


def _rewrite(pkl, edit):
    frames = restricted_load(pkl)
    edit(frames)
    pkl.write_bytes(pickle.dumps(frames))


# ------------------------------------------------------------------------------------------------ poses
def test_non_unit_ego_quaternion_is_not_a_rigid_pose(world, tmp_path):
    root = world.copy_root(tmp_path / "root")
    poses, token = _table(root, "ego_pose"), _lidar_pose_token(root, "scene-0002")
    next(p for p in poses if p["token"] == token)["rotation"] = [2.0, 0.0, 0.0, 0.0]  # |q| = 2
    _put(root, "ego_pose", poses)
    with pytest.raises(DataError, match=r"scene scene-0002 sample \w+: ego2global is not a rigid transform \("
                                        r"deviates by 63 .*must be unit quaternions \(w, x, y, z\)"):
        build_index(root, VERSION, "occ3d", tmp_path / "index.npz")
    index = ClipIndex.load(build_index(root, VERSION, "occ3d", tmp_path / "index.npz", on_error="skip"))
    assert [p for s in index.samples for p in s["problems"] if "ego2global is not a rigid" in p]


def test_zero_camera_quaternion_is_not_a_rigid_cam2ego(world, tmp_path):
    root = world.copy_root(tmp_path / "root")
    calib = _table(root, "calibrated_sensor")
    next(c for c in calib if c["camera_intrinsic"])["rotation"] = [0.0, 0.0, 0.0, 0.0]
    _put(root, "calibrated_sensor", calib)
    with pytest.raises(DataError, match=r"sample \w+: cam2ego is not a rigid transform \(deviates by 1 "):
        build_index(root, VERSION, "occ3d", tmp_path / "index.npz")


def test_non_rigid_poses_in_an_index_refuse_their_clips(world, tmp_path):
    def shear(meta, arrays):
        arrays["ego2global"][3, 0, 1] += 0.5

    with pytest.raises(DataError, match=r"scene scene-0001 sample \w+: ego2global is not a rigid transform in "
                                        r".*sheared.npz \(deviates by [\d.]+ from an orthonormal rotation"):
        ClipDataset(_edited_index(world, tmp_path, "sheared.npz", shear), T=T, L=L)

    def scale_camera(meta, arrays):
        arrays["cam2ego"][11, 2, :3, :3] *= 1.1

    edited = _edited_index(world, tmp_path, "scaled.npz", scale_camera)
    with pytest.raises(DataError, match=r"scene scene-0002 sample \w+: cam2ego is not a rigid transform"):
        ClipDataset(edited, T=T, L=L)
    assert ClipDataset(edited, T=T, L=L, on_error="skip").skipped == 2  # the clips that observe sample 11


def test_non_rigid_openscene_pose_is_refused(world, tmp_path):
    root, pickles = _openscene_copy(world, tmp_path)
    _rewrite(pickles[0], lambda frames: frames[2]["ego2global"].__setitem__((0, 0), 3.0))
    with pytest.raises(DataError, match=r"scene \S+ sample \w+: ego2global is not a rigid transform \(deviates by"):
        build_index(root, VERSION, "openscene", tmp_path / "index.npz")


def test_wrong_shape_openscene_pose_names_the_field(world, tmp_path):
    root, pickles = _openscene_copy(world, tmp_path)
    _rewrite(pickles[1], lambda frames: frames[0].__setitem__("ego2global", np.eye(4)[:3]))
    with pytest.raises(DataError, match=r"\.pkl frame \w+: ego2global is of shape \(3, 4\), expected a 4 x 4 array"):
        build_index(root, VERSION, "openscene", tmp_path / "index.npz")


# ------------------------------------------------------------------------------------------- calibration
def test_missing_calibrated_sensor_record_names_the_referring_table(world, tmp_path):
    root = world.copy_root(tmp_path / "root")
    calib = _table(root, "calibrated_sensor")
    gone = next(c for c in calib if c["camera_intrinsic"])
    _put(root, "calibrated_sensor", [c for c in calib if c is not gone])
    with pytest.raises(DataError, match=rf"cannot open version 'v1.0-trainval': sample_data.json record \w+ has "
                                        rf"calibrated_sensor_token '{gone['token']}', but calibrated_sensor.json "
                                        "holds no record with that token"):
        build_index(root, VERSION, "occ3d", tmp_path / "index.npz")


@pytest.mark.parametrize("value, found", [(None, "no camera_intrinsic"), ([], r"camera_intrinsic \[\]"),
                                          ([[1.0, 0.0], [0.0, 1.0]], r"camera_intrinsic \[\[1.0")])
def test_missing_or_malformed_camera_intrinsics(world, tmp_path, value, found):
    root = world.copy_root(tmp_path / "root")
    calib = _table(root, "calibrated_sensor")
    cam = next(c for c in calib if c["camera_intrinsic"])
    if value is None:
        del cam["camera_intrinsic"]
    else:
        cam["camera_intrinsic"] = value
    _put(root, "calibrated_sensor", calib)
    with pytest.raises(DataError, match=rf"sample \w+: CAM_FRONT calibrated_sensor {cam['token']} has {found}.*"
                                        r"expected a 3 x 3 camera matrix \(calibrated_sensor.json\)"):
        build_index(root, VERSION, "occ3d", tmp_path / "index.npz")


def test_missing_openscene_intrinsics_spoil_that_camera(world, tmp_path):
    root, pickles = _openscene_copy(world, tmp_path)
    tokens = []

    def drop_intrinsics(frames):
        tokens.append(frames[4]["token"])
        del frames[4]["cams"]["CAM_B0"]["cam_intrinsic"]

    _rewrite(pickles[0], drop_intrinsics)
    with pytest.raises(DataError, match=rf"frame {tokens[0]} camera CAM_B0: cam_intrinsic is missing, expected a "
                                        "3 x 3 array"):
        build_index(root, VERSION, "openscene", tmp_path / "index.npz")
    index = ClipIndex.load(build_index(root, VERSION, "openscene", tmp_path / "index.npz", on_error="skip"))
    (sample,) = [s for s in index.samples if s["token"] == tokens[0]]
    assert "cam_intrinsic is missing" in sample["image_problems"][0]
    assert sample["cams"][index.cameras.index("CAM_B0")] == ""


# ------------------------------------------------------------------------------------------ camera count
def test_sample_without_a_camera_is_refused(world, tmp_path):
    root = world.copy_root(tmp_path / "root")
    sd = _table(root, "sample_data")
    index = ClipIndex.load(world.nus_index)
    token = index.samples[12]["token"]
    gone = next(r for r in sd if r["sample_token"] == token and r["filename"].startswith("samples/CAM_BACK/"))
    _put(root, "sample_data", [r for r in sd if r is not gone])
    with pytest.raises(DataError, match=rf"scene scene-0002 sample {token}: no CAM_BACK sample_data"):
        build_index(root, VERSION, "occ3d", tmp_path / "index.npz")
    skipped = build_index(root, VERSION, "occ3d", tmp_path / "index.npz", on_error="skip")
    with pytest.raises(DataError, match=rf"sample {token}: no CAM_BACK sample_data"):
        ClipDataset(skipped, T=T, L=L)  # sample 12 is observed by both clips of scene-0002


def test_index_with_the_wrong_camera_count_is_refused(world, tmp_path):
    def five_cameras(meta, arrays):
        meta["samples"][5]["cams"] = meta["samples"][5]["cams"][:5]

    with pytest.raises(DataError, match=r"five.npz: sample \w+ lists 5 camera images, expected 6 \(one per camera"):
        ClipIndex.load(_edited_index(world, tmp_path, "five.npz", five_cameras))

    def narrow_arrays(meta, arrays):
        arrays["intrinsics"] = arrays["intrinsics"][:, :5]

    with pytest.raises(DataError, match=r"narrow.npz: array intrinsics has shape \(18, 5, 3, 3\), expected "
                                        r"\(18, 6, 3, 3\) \(18 samples, 6 cameras"):
        ClipIndex.load(_edited_index(world, tmp_path, "narrow.npz", narrow_arrays))


def test_openscene_frame_without_a_camera_is_refused(world, tmp_path):
    root, pickles = _openscene_copy(world, tmp_path)
    _rewrite(pickles[0], lambda frames: frames[1]["cams"].pop("CAM_L0"))
    with pytest.raises(DataError, match=r"frame \w+: camera CAM_L0 missing from the meta data"):
        build_index(root, VERSION, "openscene", tmp_path / "index.npz")


def test_camera_images_of_different_sizes_need_image_size(world, tmp_path):
    # OpenScene's meta data record no image size (a nuScenes index does: an image of another size than
    # sample_data.json says is refused, tests/data/test_bad_inputs2.py), so only the clip's stacking notices.
    root = world.copy_root(tmp_path / "root", world.os_root)
    image = root / ClipIndex.load(world.os_index).samples[0]["cams"][1]
    Image.new("RGB", (88, 32)).save(image)
    kw = {"T": T, "L": L, "occ_size": (25, 25, 2), "flow": False}
    with pytest.raises(DataError, match=r"camera images differ in size; pass image_size=\(H, W\)"):
        ClipDataset(world.os_index, dataroot=root, **kw)[0]
    assert ClipDataset(world.os_index, dataroot=root, image_size=(32, 88), **kw)[0]  # resized: fine


# ----------------------------------------------------------------------------------------------- scenes
def test_empty_scene_is_refused_or_left_out(world, tmp_path, caplog):
    root = world.copy_root(tmp_path / "root")
    scenes = _table(root, "scene")
    scenes[1]["first_sample_token"], scenes[1]["nbr_samples"] = "", 0
    _put(root, "scene", scenes)
    with pytest.raises(DataError, match=r"scene scene-0002: no samples, expected at least one keyframe "
                                        r"\(nuScenes: scene.json's first_sample_token"):
        build_index(root, VERSION, "occ3d", tmp_path / "index.npz")
    with caplog.at_level(logging.WARNING):
        index = ClipIndex.load(build_index(root, VERSION, "occ3d", tmp_path / "index.npz", on_error="skip"))
    assert [s["name"] for s in index.scenes] == ["scene-0001"] and "left out of the index" in caplog.text
    scenes[0]["first_sample_token"], scenes[0]["nbr_samples"] = "", 0
    _put(root, "scene", scenes)
    with pytest.raises(DataError, match=f"{root}: no samples"):
        build_index(root, VERSION, "occ3d", tmp_path / "index.npz", on_error="skip")


def test_empty_scene_in_an_index_has_no_clip(world, tmp_path):
    def add_empty(meta, arrays):
        meta["scenes"].append({"name": "scene-empty", "location": "town-00", "split": "train", "start": 18,
                               "stop": 18, "commands": "trajectory"})

    edited = _edited_index(world, tmp_path, "empty.npz", add_empty)
    with pytest.raises(DataError, match=r"scene scene-empty has 0 keyframes, a clip needs T \+ L = 8"):
        ClipDataset(edited, T=T, L=L)
    assert ClipDataset(edited, T=T, L=L, on_error="skip").skipped == 1


# ------------------------------------------------------------------------------------------------ CAN bus
def test_corrupt_can_bus_file_falls_back_and_require_can_names_it(world, tmp_path, caplog):
    root = world.copy_root(tmp_path / "root")
    pose = root / "can_bus" / "scene-0001_pose.json"
    pose.write_text(pose.read_text()[:50])  # truncated JSON
    with caplog.at_level(logging.WARNING):
        index = build_index(root, VERSION, "occ3d", tmp_path / "index.npz")
    assert "scene scene-0001: " in caplog.text and "actions come from the ego poses" in caplog.text
    with pytest.raises(DataError, match=r"scene scene-0001 sample \w+: no CAN message at or before the sample .*"
                                        r"require_can needs .*can_bus/scene-0001_pose.json"):
        ClipDataset(index, T=T, L=L, require_can=True)


# ------------------------------------------------------------------------------------------------ occupancy
def test_occ3d_class_ids_out_of_range(world, tmp_path):
    root = world.copy_root(tmp_path / "root")
    ds = _dataset(world, root)
    labels = root / ds.index.samples[0]["occ"]
    grid = np.zeros((200, 200, 16), np.uint8)
    bad = grid.copy()
    bad[10, 10, 3] = 18
    np.savez(labels, semantics=bad, mask_lidar=grid, mask_camera=grid)
    with pytest.raises(DataError, match=f"{labels}: semantics holds values 0..18, expected Occ3D class ids 0..17"):
        ds[0]


def test_openscene_labels_out_of_range_or_malformed(tmp_path):
    x, y, z = OPENSCENE_GRID.shape
    cases = {
        "class.npy": (np.array([[5, 3], [6, 12]], np.int64), r"classes 3..12 outside OpenScene's 0..11"),
        "index.npy": (np.array([[x * y * z, 3]], np.int64), rf"flat voxel indices {x * y * z}..{x * y * z} outside"),
        "float.npy": (np.zeros((4, 2), np.float32), r"array of shape \(4, 2\) and dtype float32, expected \(N, 2\)"),
        "rows.npy": (np.zeros((4, 3), np.int64), r"array of shape \(4, 3\) and dtype int64, expected \(N, 2\)"),
    }
    for name, (array, message) in cases.items():
        np.save(tmp_path / name, array)
        with pytest.raises(DataError, match=f"{name}: {message}"):
            read_openscene(tmp_path / name)
    cut = tmp_path / "cut.npy"
    np.save(cut, np.zeros((100, 2), np.int64))
    cut.write_bytes(cut.read_bytes()[:90])
    with pytest.raises(DataError, match="cut.npy: truncated or corrupt npy file"):
        read_openscene(cut)
    with pytest.raises(DataError, match="gone.npy: occupancy file not found"):
        read_openscene(tmp_path / "gone.npy")


def test_flow_with_the_wrong_shape_or_non_finite_values(tmp_path):
    grid = OPENSCENE_GRID
    np.savez(tmp_path / "short.npz", flow=np.zeros((*grid.shape, 3), np.float32))
    with pytest.raises(DataError, match=r"short.npz: flow has shape \(200, 200, 16, 3\), expected \(200, 200, 16, 2\)"):
        read_flow(tmp_path / "short.npz", grid)
    flow = np.zeros((*grid.shape, 2), np.float32)
    flow[1, 2, 3, 0] = np.nan
    np.savez(tmp_path / "nan.npz", flow=flow)
    with pytest.raises(DataError, match="nan.npz: flow holds non-finite values"):
        read_flow(tmp_path / "nan.npz", grid)
    np.savez(tmp_path / "other.npz", velocity=flow)
    with pytest.raises(DataError, match=r"other.npz: missing arrays \['flow'\], expected \['flow'\]"):
        read_flow(tmp_path / "other.npz", grid)


# --------------------------------------------------------------------------------------------------- index
def test_unreadable_index_files(world, tmp_path):
    with pytest.raises(DataError, match="absent.npz: index file not found"):
        ClipIndex.load(tmp_path / "absent.npz")
    (tmp_path / "text.npz").write_text("not a zip archive")
    with pytest.raises(DataError, match=r"text.npz: not a driveworld index or truncated \(BadZipFile"):
        ClipIndex.load(tmp_path / "text.npz")
    with zipfile.ZipFile(world.nus_index) as src, zipfile.ZipFile(tmp_path / "old.npz", "w") as dst:
        for item in src.namelist():
            data = src.read(item)
            if item == "index.json":
                data = json.dumps({**json.loads(data), "schema_version": 0}).encode()
            dst.writestr(item, data)
    with pytest.raises(DataError, match=r"old.npz: index schema version 0, this driveworld reads versions \[1, 2\]: "
                                        "rebuild it with `driveworld prepare`"):
        ClipIndex.load(tmp_path / "old.npz")
    with zipfile.ZipFile(world.nus_index) as src, zipfile.ZipFile(tmp_path / "nojson.npz", "w") as dst:
        for item in src.namelist():
            if item != "index.json":
                dst.writestr(item, src.read(item))
    with pytest.raises(DataError, match=r"nojson.npz: not a driveworld index or truncated \(KeyError"):
        ClipIndex.load(tmp_path / "nojson.npz")


def test_index_with_wrong_arrays_or_meta(world, tmp_path):
    with zipfile.ZipFile(world.nus_index) as src, zipfile.ZipFile(tmp_path / "dtype.npz", "w") as dst:
        for item in src.namelist():
            if item != "timestamps.npy":
                dst.writestr(item, src.read(item))
        with dst.open("timestamps.npy", "w") as f:
            np.lib.format.write_array(f, np.zeros(18, np.float32))
    with pytest.raises(DataError, match="dtype.npz: array timestamps is float32 with 1 dims, expected int64 with 1"):
        ClipIndex.load(tmp_path / "dtype.npz")
    with pytest.raises(DataError, match=r"nocams.npz: index.json lacks \['cameras'\], expected the keys"):
        ClipIndex.load(_edited_index(world, tmp_path, "nocams.npz", lambda meta, arrays: meta.pop("cameras")))
    with pytest.raises(DataError, match="badocc.npz: occ 'kitti', expected one of"):
        ClipIndex.load(_edited_index(world, tmp_path, "badocc.npz", lambda m, a: m.__setitem__("occ", "kitti")))

    def scene_out_of_range(meta, arrays):
        arrays["scene"][-1] = 7

    with pytest.raises(DataError, match=r"scene7.npz: array scene holds 0..7, expected indices into the 2 scenes"):
        ClipIndex.load(_edited_index(world, tmp_path, "scene7.npz", scene_out_of_range))


# -------------------------------------------------------------------------------------------- root files
@pytest.mark.parametrize("name", ["splits.json", "driveworld_meta.json"])
def test_corrupt_json_beside_the_tables_names_the_file(world, tmp_path, name):
    root = world.copy_root(tmp_path / "root")
    (root / name).write_text('{"train": ["scene-0001", ')
    with pytest.raises(DataError, match=f"{root / name}: not readable JSON \\(JSONDecodeError"):
        build_index(root, VERSION, "occ3d", tmp_path / "index.npz")


def test_splits_json_of_the_wrong_layout(world, tmp_path):
    root = world.copy_root(tmp_path / "root")
    (root / "splits.json").write_text('["scene-0001"]')
    with pytest.raises(DataError, match=r"splits.json: expected an object of split name -> list of scene names"):
        build_index(root, VERSION, "occ3d", tmp_path / "index.npz")


def test_openscene_meta_data_of_the_wrong_layout(world, tmp_path):
    root, pickles = _openscene_copy(world, tmp_path)
    _rewrite(pickles[0], lambda frames: frames[3].pop("timestamp"))
    with pytest.raises(DataError, match=rf"{pickles[0].name}: frame \w+ lacks fields \['timestamp'\]"):
        read_openscene_root(root)
    pickles[0].write_bytes(pickle.dumps({"frames": []}))
    with pytest.raises(DataError, match=rf"{pickles[0].name}: expected a list of per-frame dicts, got dict"):
        read_openscene_root(root)


# ---------------------------------------------------------------------------------------- unsafe pickles
class _Spawns:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return subprocess.call, (["touch", str(self.marker)],)


def test_openscene_pickles_that_would_run_code_are_refused(world, tmp_path):
    marker = tmp_path / "PWNED"
    root, pickles = _openscene_copy(world, tmp_path)
    frames = restricted_load(pickles[0])
    frames[0]["anns"] = _Spawns(marker)
    pickles[0].write_bytes(pickle.dumps(frames))
    with pytest.raises(UnsafePickleError, match=rf"{pickles[0].name}: refused to unpickle the global "
                                                r"subprocess\.call; OpenScene meta data may only hold builtins"):
        build_index(root, VERSION, "openscene", tmp_path / "index.npz")
    pickles[0].write_bytes(b"cbuiltins\nexec\n(Vimport os; os.system('touch " + str(marker).encode() + b"')\ntR.")
    with pytest.raises(UnsafePickleError, match=r"refused to unpickle the global builtins\.exec"):
        read_openscene_root(root)
    pickles[0].write_bytes(pickle.dumps([{"x": os.getcwd}]))  # any callable outside the allow-list
    with pytest.raises(UnsafePickleError, match=r"global (posix|os|nt)\.getcwd"):
        restricted_load(pickles[0])
    assert not marker.exists() and not (tmp_path / "index.npz").exists()


# ---------------------------------------------------------------------------------------------- config files
def test_config_file_that_is_not_yaml_or_missing(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text("train:\n  lr: [1e-4, 2e-4\nmodel: {}\n")
    with pytest.raises(ConfigError, match=rf"{path}: not valid YAML: line 3 column \d+: expected ',' or ']'"):
        load_config(path)
    with pytest.raises(ConfigError, match=rf"{tmp_path / 'absent.yaml'}: cannot read the config file "
                                          r"\(FileNotFoundError"):
        load_config(tmp_path / "absent.yaml")
    path.write_text("- train\n- model\n")
    with pytest.raises(ConfigError, match=rf"{path}: a run config is a YAML mapping, got list"):
        load_config(path)
