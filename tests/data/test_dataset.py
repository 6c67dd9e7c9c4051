"""ClipDataset: the keys.py contract on both roots, geometry that matches the renders, and every bad input."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from PIL import Image

from driveworld import keys
from driveworld.classes import CAMERAS, NUSC_DETECTION_CLASSES, OCC
from driveworld.data import DataError
from driveworld.data.dataset import ClipDataset
from driveworld.data.index import ClipIndex, write_index
from driveworld.data.maps import MapMissing
from driveworld.data.prepare import build_index

T, L = 4, 4
OBSERVED = (keys.IMAGES, keys.INTRINSICS, keys.CAM2EGO, keys.MAP)
DTYPES = {
    keys.IMAGES: torch.float32, keys.INTRINSICS: torch.float32, keys.CAM2EGO: torch.float32,
    keys.EGO2GLOBAL: torch.float64, keys.TIMESTAMPS: torch.int64, keys.ACTIONS: torch.float32,
    keys.COMMAND: torch.int64, keys.OCC: torch.int64, keys.OCC_MASK_CAMERA: torch.bool,
    keys.OCC_MASK_LIDAR: torch.bool, keys.FLOW: torch.float32, keys.HAS_FLOW: torch.bool,
    keys.BOXES: torch.float32, keys.BOX_LABELS: torch.int64, keys.BOX_IDS: torch.int64,
    keys.BOX_COUNT: torch.int64, keys.BOX_NUM_PTS: torch.int64, keys.BOX_ATTRIBUTES: torch.int64,
    keys.EGO_FUTURE: torch.float32, keys.EGO_FUTURE_MASK: torch.bool,
    keys.AGENT_FUTURE: torch.float32, keys.AGENT_FUTURE_MASK: torch.bool, keys.MAP: torch.uint8,
}


@pytest.mark.parametrize("fmt", ["nuscenes", "openscene"])
def test_every_key_has_its_shape_and_dtype(world, fmt):
    index, map_size = (world.nus_index, (50, 40)) if fmt == "nuscenes" else (world.os_index, None)
    ds = ClipDataset(index, T=T, L=L, image_size=(32, 88), occ_size=(100, 100, 8), map_size=map_size,
                     max_boxes=64)
    assert len(ds) == 2 * (9 - T - L + 1) and ds.grid.shape == (100, 100, 8)
    clip = ds[1]
    shapes = {
        keys.IMAGES: (T, 6, 3, 32, 88), keys.INTRINSICS: (T, 6, 3, 3), keys.CAM2EGO: (T, 6, 4, 4),
        keys.EGO2GLOBAL: (T + L, 4, 4), keys.TIMESTAMPS: (T + L,), keys.ACTIONS: (T + L, 2), keys.COMMAND: (T + L,),
        keys.OCC: (T + L, 100, 100, 8), keys.OCC_MASK_CAMERA: (T + L, 100, 100, 8),
        keys.OCC_MASK_LIDAR: (T + L, 100, 100, 8), keys.FLOW: (T + L, 100, 100, 8, 2), keys.HAS_FLOW: (),
        keys.BOXES: (T + L, 64, 9), keys.BOX_LABELS: (T + L, 64), keys.BOX_IDS: (T + L, 64), keys.BOX_COUNT: (T + L,),
        keys.BOX_NUM_PTS: (T + L, 64), keys.BOX_ATTRIBUTES: (T + L, 64),
        keys.EGO_FUTURE: (6, 2), keys.EGO_FUTURE_MASK: (6,), keys.AGENT_FUTURE: (64, 6, 2),
        keys.AGENT_FUTURE_MASK: (64, 6), keys.MAP: (T, 4, 50, 40),
    }
    expected = set(shapes) | {keys.SCENE, keys.SAMPLE_TOKENS}
    assert set(clip) == (expected if map_size else expected - {keys.MAP})
    for key, value in clip.items():
        if key in shapes:
            assert tuple(value.shape) == shapes[key] and value.dtype == DTYPES[key], key
            assert not value.is_floating_point() or torch.isfinite(value).all(), key
    assert clip[keys.SCENE] == "scene-0001" and len(clip[keys.SAMPLE_TOKENS]) == T + L
    assert bool(clip[keys.HAS_FLOW]) and clip[keys.OCC].max() <= 17 and clip[keys.BOX_COUNT].min() > 0
    assert (clip[keys.TIMESTAMPS].diff() == 500_000).all()
    valid = clip[keys.BOX_LABELS] >= 0
    assert torch.equal(valid.sum(-1), clip[keys.BOX_COUNT]) and (clip[keys.BOX_IDS][valid] >= 0).all()
    # Ego waypoints of a car driving forward at ~6 m/s: 3 m per keyframe ahead, mostly along x.
    ego = clip[keys.EGO_FUTURE]
    assert clip[keys.EGO_FUTURE_MASK][:3].all() and 2.0 < ego[0, 0] < 4.5 and (ego[:, 0].diff()[:2] > 0).all()
    # Agent futures continue the current boxes: the next keyframe is close to the current centre.
    mask = clip[keys.AGENT_FUTURE_MASK][:, 0]
    step = clip[keys.AGENT_FUTURE][mask, 0] - clip[keys.BOXES][T - 1, mask, :2]
    assert mask.any() and step.norm(dim=-1).max() < 10.0


def test_images_are_the_camera_files_normalised(world):
    # Values, not just shapes: each camera slot holds its own file, (pixel / 255 - mean) / std, channel-first.
    ds = ClipDataset(world.nus_index, T=T, L=L, occupancy=False)
    clip, start = ds[1], ds.clips[1]
    mean, std = np.array(keys.IMAGE_MEAN)[:, None, None], np.array(keys.IMAGE_STD)[:, None, None]
    for t in (0, T - 1):
        sample = ds.index.samples[start + t]
        for n in (0, 3, 5):
            rgb = np.asarray(Image.open(ds.root / sample["cams"][n]).convert("RGB"), dtype=np.float64)
            ref = (rgb.transpose(2, 0, 1) / 255.0 - mean) / std
            assert np.abs(clip[keys.IMAGES][t, n].numpy() - ref).max() < 1e-5, (t, n)


def test_projected_box_centres_land_on_their_class_in_the_render(world):
    ds = ClipDataset(world.nus_index, T=T, L=L, occ_size=(25, 25, 2), flow=False)
    hits = total = 0
    for i in (0, 2):
        clip, scene = ds[i], world.scenes[i // 2]
        for t in range(T):
            frame = scene.frames[t]
            calib = [c for c in scene.calibration if c.modality == "camera"]
            assert np.allclose(clip[keys.INTRINSICS][t], np.stack([c.intrinsic for c in calib]), atol=1e-5)
            n = int(clip[keys.BOX_COUNT][t])
            centres = np.c_[clip[keys.BOXES][t, :n, :3].double().numpy(), np.ones(n)]
            for c, channel in enumerate(CAMERAS):
                cam = centres @ np.linalg.inv(clip[keys.CAM2EGO][t, c].double().numpy()).T
                uvw = cam[:, :3] @ clip[keys.INTRINSICS][t, c].double().numpy().T
                for m in np.flatnonzero((cam[:, 2] > 1.0) & (cam[:, 2] < 25.0)):
                    u, v = uvw[m, :2] / uvw[m, 2]
                    if 2 <= u < 174 and 2 <= v < 62:
                        name = NUSC_DETECTION_CLASSES[int(clip[keys.BOX_LABELS][t, m])]
                        total += 1
                        hits += int(frame.semantic[channel][int(v), int(u)]) == OCC[name]
    assert total >= 20 and hits / total > 0.7, (hits, total)


def test_clips_never_cross_scenes_and_respect_the_stride(world):
    ds = ClipDataset(world.nus_index, T=2, L=1, stride=2, occ_size=(25, 25, 2), flow=False)
    starts = [s - sc["start"] for s in ds.clips for sc in ds.index.scenes if sc["start"] <= s < sc["stop"]]
    assert starts == [0, 2, 4, 6, 0, 2, 4, 6]
    tokens = {s.name: json.loads((world.nus_root / "driveworld_meta.json").read_text())["scenes"][s.name]
              ["sample_tokens"] for s in world.scenes}
    for i in range(len(ds)):
        clip = ds[i]
        assert set(clip[keys.SAMPLE_TOKENS]) <= set(tokens[clip[keys.SCENE]])


def test_map_rasters_agree_with_the_drivable_occupancy(world):
    ds = ClipDataset(world.nus_index, T=T, L=L, occ_size=(100, 100, 8), map_size=(100, 100), flow=False)
    clip = ds[0]
    drivable = clip[keys.MAP][:, 0].bool()
    assert drivable[:, 50, 50].all()  # the ego stands on the road
    assert clip[keys.MAP][:, 2].sum() > 0 and clip[keys.MAP][:, 3].sum() >= 0
    # Map (Y, X) vs occupancy [x, y]: the ground layer's driveable surface, seen through the transpose.
    road = (clip[keys.OCC][:T] == OCC["driveable_surface"]).any(-1).transpose(1, 2)
    known = (clip[keys.OCC][:T] != 17).any(-1).transpose(1, 2)
    agree = (road == drivable)[known].float().mean()
    assert agree > 0.9, agree


def _dataset(world, root, **kw):
    kw = {"T": T, "L": L, "occ_size": (25, 25, 2), "flow": False, **kw}
    return ClipDataset(world.nus_index, dataroot=root, **kw)


def test_bad_files_raise_naming_the_file(world, tmp_path):
    root = world.copy_root(tmp_path / "root")
    ds = _dataset(world, root)
    sample = ds.index.samples[0]
    image = root / sample["cams"][2]
    image.unlink()
    with pytest.raises(DataError, match=f"{image}: image file missing \\(CAM_BACK_RIGHT of sample"):
        ds[0]
    image.write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    with pytest.raises(DataError, match=f"{image}: cannot decode the image"):
        ds[0]
    shutil.copy(world.nus_root / sample["cams"][2], image)
    labels = root / sample["occ"]
    labels.write_bytes(labels.read_bytes()[:300])
    with pytest.raises(DataError, match=f"{labels}: truncated or corrupt npz"):
        ds[0]
    np.savez(labels, semantics=np.zeros((200, 200, 8), np.uint8), mask_lidar=np.zeros((200, 200, 8), np.uint8),
             mask_camera=np.zeros((200, 200, 8), np.uint8))
    with pytest.raises(DataError, match=r"semantics has shape \(200, 200, 8\), expected \(200, 200, 16\)"):
        ds[0]


def test_on_error_skip_serves_the_next_clip_and_counts(world, tmp_path, caplog):
    root = world.copy_root(tmp_path / "root")
    ds = _dataset(world, root, on_error="skip")
    (root / ds.index.samples[0]["cams"][0]).unlink()  # breaks clip 0 only
    clip = ds[0]
    assert ds.skipped == 1 and clip[keys.SAMPLE_TOKENS][0] == ds.index.samples[1]["token"]
    assert "image file missing" in caplog.text
    ds[0]
    assert ds.skipped == 1  # a known-bad clip is not retried


def test_short_scenes_and_missing_can_are_refused_or_skipped(world, tmp_path):
    with pytest.raises(DataError, match=r"scene scene-0001 has 9 keyframes, a clip needs T \+ L = 10"):
        ClipDataset(world.nus_index, T=6, L=4)
    with pytest.raises(DataError, match=r"no clip of 6 \+ 4 keyframes \(2 skipped\)"):
        ClipDataset(world.nus_index, T=6, L=4, on_error="skip")
    root = world.copy_root(tmp_path / "root")
    for path in (root / "can_bus").glob("scene-0002_*"):
        path.unlink()
    index = build_index(root, "v1.0-trainval", "occ3d", tmp_path / "index.npz")
    assert ClipDataset(index, T=T, L=L).clips  # actions from poses are fine unless CAN is required
    with pytest.raises(DataError, match=r"scene scene-0002 sample \w+: no CAN message .*can_bus/scene-0002_pose"):
        ClipDataset(index, T=T, L=L, require_can=True)
    ds = ClipDataset(index, T=T, L=L, require_can=True, on_error="skip")
    assert len(ds) == 2 and ds.skipped == 2


def test_recorded_problems_and_non_finite_poses_refuse_clips(world, tmp_path):
    root = world.copy_root(tmp_path / "root")
    front = sorted((root / "samples" / "CAM_FRONT").glob("scene-0002__*"))
    front[8].unlink()  # the last keyframe: only ever a future frame, whose images no clip needs
    index = build_index(root, "v1.0-trainval", "occ3d", tmp_path / "index.npz", on_error="skip")
    assert len(ClipDataset(index, T=T, L=L)) == 4
    front[3].unlink()  # observed by both clips of scene-0002
    index = build_index(root, "v1.0-trainval", "occ3d", tmp_path / "index.npz", on_error="skip")
    with pytest.raises(DataError, match=f"{front[3]} is missing"):
        ClipDataset(index, T=T, L=L)
    assert ClipDataset(index, T=T, L=L, on_error="skip").skipped == 2
    loaded = ClipIndex.load(world.nus_index)
    loaded.arrays["ego2global"][3, 0, 3] = np.nan
    edited = write_index(tmp_path / "nan.npz", loaded.meta, loaded.arrays)
    with pytest.raises(DataError, match=r"scene scene-0001 sample \w+: ego2global is not finite"):
        ClipDataset(edited, T=T, L=L)
    assert len(ClipDataset(edited, T=T, L=L, on_error="skip")) == 2
    loaded = ClipIndex.load(world.nus_index)
    loaded.arrays["actions"][12, 1] = np.inf
    edited = write_index(tmp_path / "inf.npz", loaded.meta, loaded.arrays)
    with pytest.raises(DataError, match=r"scene scene-0002 sample \w+: actions is not finite"):
        ClipDataset(edited, T=T, L=L)
    assert ClipDataset(edited, T=T, L=L, on_error="skip").skipped == 2
    loaded = ClipIndex.load(world.nus_index)
    loaded.meta["samples"][1]["occ"] = None
    edited = write_index(tmp_path / "no_occ.npz", loaded.meta, loaded.arrays)
    with pytest.raises(DataError, match=f"sample {loaded.samples[1]['token']}: no occupancy label path"):
        ClipDataset(edited, T=T, L=L, occ_size=(25, 25, 2), flow=False)[0]


def test_openscene_index_without_a_map_refuses_map_size(world):
    with pytest.raises(MapMissing, match=r"no map for location 'town-00': expected maps/expansion/town-00.json \(the "
                                         r"nuScenes map expansion\) or maps/driveworld/town-00.json"):
        ClipDataset(world.os_index, map_size=(50, 50))
    assert ClipDataset(world.os_index, T=2, L=1).clips  # maps are read only when asked for


@pytest.mark.parametrize("visibility", ["mask_camera", "ignore"])
def test_class_frequencies_count_the_visible_labels_of_the_covered_keyframes(world, visibility):
    ds = ClipDataset(world.nus_index, T=2, L=1, occ_size=(100, 100, 8))
    counts = ds.class_frequencies(18, every=1, visibility=visibility)
    expected = torch.zeros(18, dtype=torch.long)
    frames = sorted({f for s in ds.clips for f in range(s, s + 3)})
    for f in frames:
        lab = ds._occupancy(f)
        sem = torch.from_numpy(lab.semantics)
        if visibility == "mask_camera":
            sem = sem[torch.from_numpy(lab.mask_camera)]
        expected += torch.bincount(sem.flatten().long(), minlength=18)
    assert counts.tolist() == expected.tolist()
    assert counts.sum() == (100 * 100 * 8 * len(frames) if visibility == "ignore" else expected.sum())
    with pytest.raises(ValueError, match="visibility"):
        ds.class_frequencies(18, visibility="mask_radar")


def test_enet_class_weighting_derives_the_weights_from_the_training_labels(world):
    from driveworld.config import ConfigError, apply_overrides, run_preset
    from driveworld.pretrain import with_class_weights

    cfg = apply_overrides(run_preset("debug"), ["model.loss.class_weighting=enet"])
    ds = ClipDataset(world.nus_index, T=2, L=2, occ_size=cfg.model.occ_size)
    out = with_class_weights(cfg, ds)
    assert cfg.model.loss.class_weights is None  # the input config is not modified
    w = out.model.loss.class_weights
    assert len(w) == 18 and w[OCC["free"]] == min(w)
    assert with_class_weights(out, ds) is out  # weights already set (a resumed run's config.yaml): kept
    with pytest.raises(ConfigError, match="class_weights explicitly"):
        with_class_weights(cfg, [{}])


def test_clip_concat_reads_its_parts_in_order_and_refuses_mismatched_clips(world):
    from driveworld.data.dataset import ClipConcat

    a = ClipDataset(world.nus_index, T=2, L=1, occ_size=(25, 25, 2))
    b = ClipDataset(world.nus_index, T=2, L=1, occ_size=(25, 25, 2), stride=3)
    both = ClipConcat([a, b])
    assert len(both) == len(a) + len(b) and both.index is a.index
    for key, part, j in ((0, a, 0), (len(a) - 1, a, len(a) - 1), (len(a), b, 0), ((2, len(a) + 1), b, 1)):
        got, want = both[key], part[(key[0], j) if isinstance(key, tuple) else j]
        assert got[keys.SAMPLE_TOKENS] == want[keys.SAMPLE_TOKENS]
        torch.testing.assert_close(got[keys.IMAGES], want[keys.IMAGES])
    with pytest.raises(IndexError):
        both[len(both)]
    assert both.class_frequencies(18, every=2).tolist() == (a.class_frequencies(18, every=2)
                                                            + b.class_frequencies(18, every=2)).tolist()
    with pytest.raises(DataError, match="window"):
        ClipConcat([a, ClipDataset(world.nus_index, T=3, L=1, occ_size=(25, 25, 2))])
    with pytest.raises(DataError, match="occupancy grid"):
        ClipConcat([a, ClipDataset(world.nus_index, T=2, L=1, occ_size=(50, 50, 4))])


def test_extra_train_indices_join_the_training_split_only(world):
    from driveworld.config import apply_overrides, run_preset
    from driveworld.data.dataset import ClipConcat
    from driveworld.pretrain import default_dataset_factory

    base = apply_overrides(run_preset("debug"), [f"data.root={world.nus_index}", "data.augment=false"])
    more = apply_overrides(base, [f"data.extra_train=[{world.nus_index}]"])
    single, double = default_dataset_factory(base, "train"), default_dataset_factory(more, "train")
    assert isinstance(double, ClipConcat) and len(single) > 0 and len(double) == 2 * len(single)
    with pytest.raises(DataError, match="split 'val'"):  # val stays the root's (this world has none)
        default_dataset_factory(more, "val")
    assert more.data.extra_train == (str(world.nus_index),)
