"""Bad inputs that were accepted silently (docs/reliability.md rows 56-59): an image of another size than its
table records, a scene in two splits, a copied index that read the original root, and index.json fields of
the wrong type or out of range."""

from __future__ import annotations

import io
import json
import pickle
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from driveworld.data import DataError
from driveworld.data.dataset import ClipDataset
from driveworld.data.index import ClipIndex
from driveworld.data.prepare import build_index
from tests.data.test_bad_inputs import _openscene_copy

VERSION = "v1.0-trainval"
KW = {"T": 2, "L": 1, "occ_size": (25, 25, 2), "flow": False}


def _rezip(src: Path, dst: Path, edit_meta=None, edit_arrays=None) -> Path:
    """A copy of index ``src`` with its index.json passed through ``edit_meta`` and its .npy members (name ->
    bytes) through ``edit_arrays``: a well-formed zip whose content is damaged."""
    with zipfile.ZipFile(src) as zf:
        members = {name: zf.read(name) for name in zf.namelist()}
    meta = json.loads(members["index.json"])
    if edit_meta:
        edit_meta(meta)
    members["index.json"] = json.dumps(meta).encode()
    if edit_arrays:
        edit_arrays(members)
    with zipfile.ZipFile(dst, "w") as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return dst


def test_image_of_another_size_than_its_table_is_refused(world, tmp_path):
    index = ClipIndex.load(world.nus_index)
    sample = index.samples[0]
    assert sample["sizes"] == [[176, 64]] * 6  # sample_data.json's width / height, recorded by prepare
    root = world.copy_root(tmp_path / "root")
    image = root / sample["cams"][2]
    # The same aspect ratio (half size) and another one: both would be scaled with intrinsics meant for 176x64.
    for size in ((88, 32), (176, 99)):
        Image.new("RGB", size).save(image)
        with pytest.raises(DataError, match=rf"{image}: image is {size[0]}x{size[1]} \(width x height\), but the "
                                            r"tables record 176x64 for it \(CAM_BACK_RIGHT of sample \w+; "
                                            "sample_data.json width / height"):
            ClipDataset(world.nus_index, dataroot=root, image_size=(32, 88), **KW)[0]


def test_resize_to_another_aspect_keeps_the_intrinsics_consistent(world):
    """image_size of another aspect than the images: the loader covers and crops, scaling fx and fy by the same
    factor, so the intrinsics are never distorted (a pixel is square before and after)."""
    ds = ClipDataset(world.nus_index, image_size=(64, 64), **KW)
    clip = ds[0]
    k = clip["intrinsics"][0, 0].numpy()
    k0 = ClipIndex.load(world.nus_index).arrays["intrinsics"][0, 0]
    assert tuple(clip["images"].shape[-2:]) == (64, 64)
    assert np.isclose(k[0, 0] / k[1, 1], k0[0, 0] / k0[1, 1])


def test_scene_in_two_splits_is_refused(world, tmp_path):
    root = world.copy_root(tmp_path / "root")
    (root / "splits.json").write_text(json.dumps({"train": ["scene-0001", "scene-0002"], "val": ["scene-0002"]}))
    with pytest.raises(DataError, match=r"splits.json: scene 'scene-0002' is listed in split 'train' and in split "
                                        r"'val'; a scene belongs to one split"):
        build_index(root, VERSION, "occ3d", tmp_path / "index.npz")


def test_openscene_scene_in_two_split_folders_is_refused(world, tmp_path):
    root, pickles = _openscene_copy(world, tmp_path)
    first = pickles[0]
    other = root / "meta_datas" / ("val" if first.parent.name != "val" else "train") / "copy.pkl"
    other.parent.mkdir(exist_ok=True)
    shutil.copy(first, other)
    with pytest.raises(DataError, match=r"scene '[\w-]+' is also in .*; a scene belongs to one log and one split"):
        build_index(root, VERSION, "openscene", tmp_path / "index.npz")
    (root / "splits.json").write_text(json.dumps({"train": ["x"], "val": ["x"]}))
    with pytest.raises(DataError, match=r"scene 'x' is listed in split 'train' and in split 'val'"):
        build_index(root, VERSION, "openscene", tmp_path / "index.npz")


def test_an_index_copied_with_its_root_reads_the_copy(world, tmp_path):
    root = world.copy_root(tmp_path / "root")
    build_index(root, VERSION, "occ3d", root / "index.npz")
    assert ClipIndex.load(root / "index.npz").meta["dataroot_from_index"] == "."
    copy = Path(shutil.copytree(root, tmp_path / "copy"))
    moved = ClipIndex.load(copy / "index.npz")
    assert moved.dataroot == copy.resolve() and moved.meta["dataroot_built"] == str(root.resolve())
    assert ClipDataset(copy / "index.npz", **KW).root == copy.resolve()
    # The index alone, copied out of its root: no dataset beside it, so it reads the root it was built from.
    alone = tmp_path / "elsewhere" / "deeper"
    alone.mkdir(parents=True)
    shutil.copy(root / "index.npz", alone / "index.npz")
    assert ClipIndex.load(alone / "index.npz").dataroot == root.resolve()
    shutil.rmtree(root)
    with pytest.raises(DataError, match=r"index.npz: no dataset root at .* nor at .*root \(where it was built\); "
                                        "copy the index together with its root"):
        ClipIndex.load(alone / "index.npz")
    # An index written outside its root keeps reading the absolute root (as before).
    assert ClipIndex.load(world.nus_index).meta["dataroot_from_index"] is None


def _edit_scene(meta):
    meta["scenes"][0]["stop"] = 10_000


def _edit_cams(meta):
    meta["samples"][3]["cams"] = "CAM_FRONT.jpg"


def _edit_sizes(meta):
    meta["samples"][0]["sizes"] = [[176, 64]] * 5


def _edit_grid(meta):
    meta["occ_grid"]["shape"] = [200, 200, 17]


def _edit_occ(meta):
    meta["occ"] = ["occ3d"]


def _edit_problems(meta):
    meta["samples"][1]["problems"] = [1]


def _npy(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, array, allow_pickle=False)
    return buf.getvalue()


def _huge_header(members):
    """boxes.npy with its own data but a header declaring 99999999999 rows (7 TiB, what numpy would allocate)."""
    good = np.lib.format.read_array(io.BytesIO(members["boxes.npy"]))
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False, "shape": (99999999999, 9)})
    members["boxes.npy"] = buf.getvalue() + good.tobytes()


def _labels_out_of_range(members):
    labels = np.lib.format.read_array(io.BytesIO(members["box_labels.npy"]))
    members["box_labels.npy"] = _npy(labels + 40)


def _missing_member(members):
    del members["box_ids.npy"]


@pytest.mark.parametrize("edit_meta, edit_arrays, says", [
    (_edit_scene, None, r"index.json scenes\[0\]: samples 0:10000 are not rows of the 18 samples"),
    (_edit_cams, None, r"index.json samples\[3\].cams: 'CAM_FRONT.jpg', expected a list of image paths"),
    (_edit_sizes, None, r"index.json samples\[0\].sizes: .*, expected one \[width, height\] \(or null\) per camera"),
    (_edit_grid, None, r"index.json occ_grid .*, expected the occ3d grid"),
    (_edit_occ, None, r"index.json occ: \['occ3d'\], expected a label kind"),
    (_edit_problems, None, r"index.json samples\[1\].problems: \[1\], expected a list of strings"),
    (None, _huge_header, r"array boxes declares shape \(99999999999, 9\) .* truncated or corrupt"),
    (None, _labels_out_of_range, r"array box_labels holds \d+..\d+, expected detection class indices 0..9"),
    (None, _missing_member, r"array box_ids is missing \(no member box_ids.npy\), expected int64 with 1 dims"),
])
def test_index_fields_are_checked_against_the_schema(world, tmp_path, edit_meta, edit_arrays, says):
    bad = _rezip(world.nus_index, tmp_path / "index.npz", edit_meta, edit_arrays)
    with pytest.raises(DataError, match=rf"^{bad}: {says}"):
        ClipIndex.load(bad)


def test_a_pickle_declaring_2_45_bytes_is_refused(tmp_path):
    """An OpenScene pickle whose BYTEARRAY8 / BINBYTES8 declares 2^45 bytes (32 TiB) is a DataError, not an
    allocation (openscene_pickle.restricted_load)."""
    import struct

    from driveworld.data.openscene_pickle import restricted_load

    for opcode in (pickle.BINBYTES8, pickle.BYTEARRAY8, pickle.BINUNICODE8):
        path = tmp_path / "meta.pkl"
        path.write_bytes(b"\x80\x05" + opcode + struct.pack("<Q", 2**45) + b"abc.")
        with pytest.raises(DataError, match=rf"{path}: (corrupt|truncated or corrupt) pickle"):
            restricted_load(path)
