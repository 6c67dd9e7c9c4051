"""``driveworld prepare``: a nuScenes (+ Occ3D) or OpenScene root -> a clip index (``driveworld.data.index``).

nuScenes-format roots (``v1.0-trainval`` / ``v1.0-test`` / ``v1.0-mini``; ``--version`` may be left out where the
root has one version folder) are read with the official devkit through ``driveworld.data.nuscenes_root``
(``NuScenes``, ``NuScenesCanBus``, ``category_to_detection_name``, ``create_splits_scenes``), which also checks
the tables' references; OpenScene roots through ``driveworld.data.openscene``. ``occ="none"`` indexes a root
without occupancy labels (no ``gts/``): every sample's occ and flow are null. Per sample the index keeps: scene,
token, timestamp, the camera paths (nuScenes: the six of ``classes.CAMERAS``; OpenScene: the nuPlan channels
``--cameras`` picks, see ``driveworld.data.openscene``), intrinsics, cam2ego (OpenCV axes), ego2global, boxes in
the ego frame with detection-class indices and stable track ids, point counts and attributes, occupancy (+ flow)
paths, actions (``driveworld.data.actions``), the driving command and the split.

* Reference ego frame: the LIDAR_TOP sample_data's ego pose, as Occ3D and BEVFormer use. Cameras fire at
  slightly different times, so cam2ego = inv(ego2global_sample) @ ego2global_camera @ camera2ego folds the
  ego motion between the two captures in (BEVFormer's sensor2lidar does the same).
* Boxes: categories without a detection class (animals, debris, ...) are left out; the devkit's
  ``box_velocity`` is NaN for single-annotation tracks, stored as 0.
* Commands: ``driveworld_meta.json``'s expert commands where the root has them, else the source's own
  (OpenScene's one-hot), else the rule of ``core.driving_command`` on the ego trajectory up to
  3 s ahead; a scene's last keyframe, with no future, is "straight".
* Splits: ``splits.json`` ({"train": [...], "val": [...]}) where present, else the devkit's
  ``create_splits_scenes`` (``mini_train`` / ``mini_val`` for versions containing "mini"); OpenScene scenes
  take the name of their ``meta_datas/<split>`` folder unless ``splits.json`` lists their log or scene name.
  Scenes in no split are "unknown".
* Problems (a missing image or label file, a non-finite or non-rigid pose, missing, malformed or non-finite
  calibration, a non-finite box or action, an empty scene): with
  ``on_error="raise"`` the first one raises DataError; with "skip" every one is logged and recorded in the
  sample's ``problems`` (or ``image_problems`` for its cameras, which matter only where the sample is an
  observed frame), and ``ClipDataset`` refuses or skips the clips that need it. Inconsistent tables (a token
  naming no record, a ``next`` cycle, ...) are no sample's problem: they always raise.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

import numpy as np

from driveworld import __version__
from driveworld.classes import CAMERAS, NUSC_DETECTION_CLASSES
from driveworld.core import GRIDS, NUPLAN_VEHICLE, NUSCENES_VEHICLE, STRAIGHT, Vehicle, driving_command
from driveworld.data import DataError
from driveworld.data.actions import scene_actions
from driveworld.data.index import (
    OCC_KINDS,
    OCC_NONE,
    RIGID_TOL,
    SampleRecord,
    SceneSamples,
    is_index_file,
    rigid_deviation,
    write_index,
)
from driveworld.data.maps import map_source
from driveworld.data.nuscenes_root import read_json as _read_json
from driveworld.data.nuscenes_root import read_nuscenes_root, resolve_version
from driveworld.files import report_sweep

log = logging.getLogger(__name__)
COMMAND_HORIZON_US = 3_000_000


def _trajectory_commands(ego2global: np.ndarray, timestamps: np.ndarray) -> np.ndarray:
    out = np.full(len(timestamps), STRAIGHT, dtype=np.int64)
    for i in range(len(timestamps)):
        ahead = np.flatnonzero((timestamps > timestamps[i]) & (timestamps <= timestamps[i] + COMMAND_HORIZON_US))
        if len(ahead):
            out[i] = driving_command(ego2global[i], ego2global[ahead, :2, 3])
    return out


def _scene_commands(scene: SceneSamples, meta: dict, ego2global: np.ndarray, timestamps: np.ndarray
                    ) -> tuple[np.ndarray, str]:
    recorded = meta.get("scenes", {}).get(scene.name, {}).get("commands")
    if recorded is not None and len(recorded) == len(scene.samples):
        return np.asarray(recorded, dtype=np.int64), "driveworld_meta"
    trajectory = _trajectory_commands(ego2global, timestamps)
    own = [s.command for s in scene.samples]
    if all(c is None for c in own):
        return trajectory, "trajectory"
    return np.array([t if c is None else c for c, t in zip(own, trajectory, strict=True)], np.int64), "source"


def _check_sample(root: Path, sample: SampleRecord, where: str, labelled: bool) -> tuple[list[str], list[str]]:
    """(problems of the sample, problems of its camera images only: harmless where the sample is a future frame)."""
    problems, image_problems = [], list(sample.camera_problems)
    for name, value in (("ego2global", sample.ego2global), ("boxes", sample.boxes)):
        if not np.isfinite(value).all():
            problems.append(f"{where}: {name} is not finite")
    for name, value in (("intrinsics", sample.intrinsics), ("cam2ego", sample.cam2ego)):
        if not np.isfinite(value).all():
            image_problems.append(f"{where}: {name} is not finite")
    for name, value, out in (("ego2global", sample.ego2global, problems), ("cam2ego", sample.cam2ego, image_problems)):
        dev = float(np.nanmax(rigid_deviation(value), initial=0.0))
        if dev > RIGID_TOL:
            out.append(f"{where}: {name} is not a rigid transform (deviates by {dev:.3g} from an orthonormal "
                       f"rotation with det 1 and last row 0 0 0 1; tolerance {RIGID_TOL}): nuScenes rotations must be "
                       "unit quaternions (w, x, y, z), OpenScene ones rotation matrices")
    missing = [p for p in sample.cams if p and not (root / p).is_file()]
    image_problems += [f"{where}: file {root / p} is missing" for p in missing]
    if labelled and not sample.occ:  # OpenScene frames whose occ_gt_final_path is None
        problems.append(f"{where}: no occupancy label (the meta data give no occ_gt_final_path)")
    missing = [p for p in (sample.occ, sample.flow) if p and not (root / p).is_file()]
    problems += [f"{where}: file {root / p} is missing" for p in missing]
    return problems, image_problems


def _box_extras(sample: SampleRecord) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """(B,) lidar and radar point counts and B attribute names of a sample's boxes; -1 / '' where the source has
    none (OpenScene)."""
    n = len(sample.boxes)
    unknown = np.full(n, -1, dtype=np.int64)
    return (unknown if sample.num_lidar_pts is None else sample.num_lidar_pts,
            unknown if sample.num_radar_pts is None else sample.num_radar_pts, sample.attributes or [""] * n)


def _vehicle(fmt: str, meta_json: dict, where: Path) -> Vehicle:
    """The source's ego vehicle: what ``driveworld_meta.json`` records (driveworld's exports), else nuScenes'
    Renault Zoe or nuPlan's Chrysler Pacifica (OpenScene)."""
    if "vehicle" not in meta_json:
        return NUSCENES_VEHICLE if fmt == "nuscenes" else NUPLAN_VEHICLE
    try:
        return Vehicle.from_json(meta_json["vehicle"])
    except (KeyError, TypeError, ValueError) as err:
        raise DataError(f"{where}: vehicle {meta_json['vehicle']!r} is not a vehicle record (name, length, width, "
                        f"height, center_ahead, wheelbase, steer_ratio): {err}") from None


def _assemble(root: Path, scenes: list[SceneSamples], meta_json: dict, on_error: str, vehicle: Vehicle,
              labelled: bool) -> tuple[list[dict], list[dict], dict[str, np.ndarray], list[str]]:
    """(scene rows, sample rows, the index arrays, the attribute names ``box_attributes`` indexes)."""
    scene_rows, sample_rows, track_ids = [], [], {}
    cols: dict[str, list] = {k: [] for k in ("timestamps", "scene", "ego2global", "intrinsics", "cam2ego", "actions",
                                             "action_from_can", "command", "boxes", "box_labels", "box_ids",
                                             "box_num_lidar_pts", "box_num_radar_pts", "attributes")}
    offsets = [0]
    for scene in scenes:
        if not scene.samples:
            problem = (f"scene {scene.name}: no samples, expected at least one keyframe (nuScenes: scene.json's "
                       "first_sample_token names the first)")
            if on_error == "raise":
                raise DataError(problem)
            log.warning("%s (left out of the index)", problem)
            continue
        ego2global = np.stack([s.ego2global for s in scene.samples])
        timestamps = np.array([s.timestamp for s in scene.samples], dtype=np.int64)
        actions, from_can = scene_actions(ego2global, timestamps, *(scene.can or (None, None)), scene.name,
                                          vehicle)
        measured = np.array([s.can_action is not None for s in scene.samples])
        if measured.any():  # OpenScene: speed and yaw rate logged per frame
            actions = np.where(measured[:, None], [s.can_action or (0.0, 0.0) for s in scene.samples], actions)
            from_can = from_can | measured
        commands, source = _scene_commands(scene, meta_json, ego2global, timestamps)
        start = len(sample_rows)
        for i, sample in enumerate(scene.samples):
            where = f"scene {scene.name} sample {sample.token}"
            problems, image_problems = _check_sample(root, sample, where, labelled)
            if not np.isfinite(actions[i]).all():
                problems.append(f"{where}: action is not finite (from non-finite ego poses or CAN values)")
            for problem in problems + image_problems:
                if on_error == "raise":
                    raise DataError(problem)
                log.warning("%s (recorded; clips that need this sample are refused or skipped)", problem)
            sample_rows.append({"token": sample.token, "cams": sample.cams, "occ": sample.occ, "flow": sample.flow,
                                "problems": problems, "image_problems": image_problems}
                               | ({"sizes": sample.image_sizes} if sample.image_sizes is not None else {}))
            for name, value in (("timestamps", sample.timestamp), ("scene", len(scene_rows)),
                                ("ego2global", sample.ego2global), ("intrinsics", sample.intrinsics),
                                ("cam2ego", sample.cam2ego), ("actions", actions[i]),
                                ("action_from_can", from_can[i]), ("command", commands[i]),
                                ("boxes", sample.boxes), ("box_labels", sample.labels)):
                cols[name].append(value)
            cols["box_ids"].append([track_ids.setdefault(t, len(track_ids)) for t in sample.instances])
            for name, value in zip(("box_num_lidar_pts", "box_num_radar_pts", "attributes"), _box_extras(sample),
                                   strict=True):
                cols[name].append(value)
            offsets.append(offsets[-1] + len(sample.boxes))
        scene_rows.append({"name": scene.name, "location": scene.location, "split": scene.split, "start": start,
                           "stop": len(sample_rows), "commands": source})
    arrays = {name: np.asarray(cols[name]) for name in ("timestamps", "scene", "ego2global", "intrinsics",
                                                         "cam2ego", "actions", "action_from_can", "command")}
    arrays["boxes"] = np.concatenate(cols["boxes"]).reshape(-1, 9)
    arrays["box_labels"] = np.concatenate(cols["box_labels"]).astype(np.int64)
    arrays["box_ids"] = np.concatenate([np.asarray(b, np.int64) for b in cols["box_ids"]])
    arrays["box_offsets"] = np.asarray(offsets, dtype=np.int64)
    for name in ("box_num_lidar_pts", "box_num_radar_pts"):
        arrays[name] = np.concatenate([np.asarray(c, np.int64) for c in cols[name]])
    names = sorted({a for attrs in cols["attributes"] for a in attrs if a})
    code = {a: k for k, a in enumerate(names)}
    arrays["box_attributes"] = np.array([code.get(a, -1) for attrs in cols["attributes"] for a in attrs], np.int64)
    return scene_rows, sample_rows, arrays, names


def _root_format(root: Path, version: str | None) -> tuple[str, str | None]:
    """("nuscenes", the version folder) or ("openscene", ``version``); DataError naming what was looked for."""
    found = resolve_version(root, version)
    if found is not None:
        return "nuscenes", found
    if (root / "meta_datas").is_dir():
        return "openscene", version
    there = sorted(p.name + "/" for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
    looked = (f"{version}/ folder" if version else
              "version folder holding scene.json, e.g. v1.0-trainval/, v1.0-test/ or v1.0-mini/")
    raise DataError(f"{root}: neither a nuScenes root (no {looked}) nor an OpenScene root (no meta_datas/ folder); "
                    + (f"it holds {', '.join(there[:20])}{' ...' if len(there) > 20 else ''}" if there else
                       ("it holds no folders" if root.is_dir() else "it does not exist")))


def _check_out(out: Path, root: Path, fmt: str, version: str | None, overwrite: bool) -> None:
    """DataError unless ``out`` may be written: never a directory (the dataset root, say); without
    ``overwrite``, not inside the root's tables (``<version>/`` or ``meta_datas/``) and not an existing file
    other than an index `driveworld prepare` wrote."""
    out = out.resolve()
    if out.is_dir():
        raise DataError(f"{out}: --out is a directory; it names the index file to write, e.g. {out / 'index.npz'}")
    if overwrite:
        return
    tables = root / (version if fmt == "nuscenes" and version else "meta_datas")
    if out.is_relative_to(tables.resolve()):
        raise DataError(f"{out}: --out lies inside the dataset's {tables.name}/ folder, beside its tables; write the "
                        f"index elsewhere (e.g. {root / 'index.npz'}), or pass --overwrite")
    if out.exists() and not is_index_file(out):
        raise DataError(f"{out}: exists and is not an index written by `driveworld prepare`; refusing to replace "
                        "it: choose another --out, or pass --overwrite")


def build_index(dataroot: Path, version: str | None, occ: str, out: Path, split: str | None = None,
                on_error: str = "raise", cameras: str | list[str] | None = None, overwrite: bool = False) -> Path:
    """Index every scene of ``dataroot`` (or only those of ``split``) into ``out``; returns ``out``.

    dataroot: a nuScenes-format root holding ``<version>/`` (None: its only folder holding ``scene.json``;
    occ="occ3d", labels under ``gts/``) or an OpenScene root holding ``meta_datas/`` (occ="openscene"); occ
    "none" indexes either without occupancy labels. cameras (OpenScene only): which nuPlan channels to index, see
    ``driveworld.data.openscene.select_cameras`` (default: all eight, or those an export's
    ``driveworld_meta.json`` lists). Raises DataError for a root that is neither, a mismatched ``occ``, no scenes
    left, or (on_error="raise") the first bad sample. ``out`` is checked before anything is read
    (``_check_out``): without ``overwrite`` it may replace only an earlier index.
    """
    try:
        root = Path(dataroot).resolve()
    except (RuntimeError, OSError) as err:  # a symlink loop: RuntimeError up to Python 3.12, OSError (ELOOP) after
        raise DataError(f"{dataroot}: cannot resolve the dataset root ({err})") from None
    if occ not in OCC_KINDS:
        raise DataError(f"occ {occ!r} must be one of {list(OCC_KINDS)}")
    if on_error not in ("raise", "skip"):
        raise DataError(f"on_error {on_error!r} must be 'raise' or 'skip'")
    fmt, version = _root_format(root, version)
    _check_out(Path(out), root, fmt, version, overwrite)
    labels = "occ3d" if fmt == "nuscenes" else "openscene"
    if occ not in (labels, OCC_NONE):
        raise DataError(f"{root}: a {fmt} root goes with --occ {labels} (or none, without occupancy), not {occ!r}")
    if occ == "occ3d" and not (root / "gts").is_dir():
        raise DataError(f"{root}: no gts/ folder: --occ occ3d reads Occ3D-nuScenes labels from "
                        "gts/<scene>/<sample token>/labels.npz (docs/data.md says where to get them); pass --occ none "
                        "to index the root without occupancy (fine-tuning works, pre-training needs the labels)")
    meta_path = root / "driveworld_meta.json"
    meta_json = _read_json(meta_path) if meta_path.is_file() else {}
    if not isinstance(meta_json, dict):
        raise DataError(f"{meta_path}: expected a JSON object, got {type(meta_json).__name__}")
    vehicle = _vehicle(fmt, meta_json, meta_path)
    if fmt == "nuscenes":
        if cameras is not None:
            raise DataError(f"{root}: --cameras picks nuPlan channels of an OpenScene root; a nuScenes root is "
                            f"indexed with its six cameras {list(CAMERAS)}")
        channels = CAMERAS
        scenes = read_nuscenes_root(root, version, occ)
    else:
        from driveworld.data.openscene import read_openscene_root, select_cameras

        channels = select_cameras(cameras, meta_json)
        scenes = read_openscene_root(root, channels, vehicle)
    if occ == OCC_NONE:
        for sample in (s for scene in scenes for s in scene.samples):
            sample.occ = sample.flow = None
    if split is not None:
        scenes = [s for s in scenes if s.split == split]
    if not any(s.samples for s in scenes):
        raise DataError(f"{root}: no samples{f' in split {split!r}' if split else ''}")
    scene_rows, sample_rows, arrays, attribute_names = _assemble(root, scenes, meta_json, on_error, vehicle,
                                                                 labelled=occ != OCC_NONE)
    # An index inside its root records the way there too: copied or moved with the root, it reads the copy.
    index_dir = Path(out).resolve().parent
    inside = index_dir == root or root in index_dir.parents
    meta = {
        "format": fmt, "dataroot": str(root), "version": version, "occ": occ,
        "dataroot_from_index": os.path.relpath(root, index_dir) if inside else None,
        "occ_grid": GRIDS[occ].to_json() if occ in GRIDS else None, "cameras": list(channels),
        "detection_classes": list(NUSC_DETECTION_CLASSES), "attribute_names": attribute_names,
        "vehicle": vehicle.to_json(), "generator": __version__,
        "maps": {s["location"]: map_source(root, s["location"]) for s in scene_rows},
        "scenes": scene_rows, "samples": sample_rows,
    }
    return write_index(Path(out), meta, arrays)


def cmd_prepare(args: argparse.Namespace) -> int:
    """``driveworld prepare``: build the index; a data problem prints one line on stderr and returns 2."""
    report_sweep(Path(args.out).parent, "prepare")  # what a killed prepare left beside --out
    try:
        path = build_index(Path(args.dataroot), args.version, args.occ, Path(args.out), split=args.split,
                           on_error=args.on_error, cameras=getattr(args, "cameras", None),
                           overwrite=getattr(args, "overwrite", False))
    except DataError as err:
        print(f"driveworld: error: {err}", file=sys.stderr)
        return 2
    from driveworld.data.index import ClipIndex

    index = ClipIndex.load(path)
    bad = sum(bool(s["problems"] or s["image_problems"]) for s in index.samples)
    print(f"index of {len(index.samples)} samples in {len(index.scenes)} scenes written to {path}"
          + (f" ({bad} samples with problems recorded)" if bad else ""))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``prepare`` to the ``driveworld`` command line."""
    p = subparsers.add_parser(
        "prepare", help="build a clip index from a nuScenes (+ Occ3D) or OpenScene root",
        description="Build the clip index the data loader reads.\n\nexamples:\n  driveworld prepare --dataroot "
                    "data/tiny --occ occ3d --out data/tiny/index.npz\n  driveworld prepare --dataroot "
                    "/data/nuscenes --version v1.0-trainval --occ none --out nusc_index.npz",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataroot", required=True, help="nuScenes-format or OpenScene root")
    p.add_argument("--version", default=None,
                   help="nuScenes version folder, e.g. v1.0-mini (default: the root's only folder holding scene.json)")
    p.add_argument("--occ", choices=list(OCC_KINDS), default="occ3d",
                   help="occupancy labels: Occ3D (gts/), OpenScene, or none (fine-tuning only)")
    p.add_argument("--out", required=True, help="index file to write (atomically)")
    p.add_argument("--overwrite", action="store_true",
                   help="let --out replace any file (default: only an earlier index, never inside the tables)")
    p.add_argument("--split", default=None, help="only the scenes of this split (default: all)")
    p.add_argument("--on-error", choices=["raise", "skip"], default="raise",
                   help="raise on the first bad sample, or record it and let the loader skip its clips")
    p.add_argument("--cameras", default=None,
                   help="OpenScene only: nuplan8 (all eight nuPlan cameras, the default), nuscenes6 (CAM_F0, CAM_R0, "
                        "CAM_R2, CAM_B0, CAM_L2, CAM_L0 in nuScenes' camera order) or a comma-separated channel list")
    p.set_defaults(func=cmd_prepare)
