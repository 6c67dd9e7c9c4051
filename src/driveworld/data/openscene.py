"""OpenScene meta data (``meta_datas/<split>/<log>.pkl``) -> scenes of index records, never running pickled code.

The frames are read as OpenScene's ``DriveEngine/process_data/create_openscene_metadata.py`` writes them (one
pickle per nuPlan log, a list of per-frame dicts; keys in ``driveworld.sim.export_openscene``), through
:func:`~driveworld.data.openscene_pickle.restricted_load` (builtins and numpy data only).

* Cameras: nuPlan's eight channels (:data:`NUPLAN_CAMERAS`) by default, or the set :func:`select_cameras`
  returns (``prepare --cameras``; ``nuscenes6`` is :data:`NUSCENES_LIKE_CAMERAS`). cam2ego = lidar2ego @
  sensor2lidar, in the OpenCV camera axes of the index; ``cam_intrinsic`` is the camera matrix; ``data_path``
  is relative to ``sensor_blobs/<split>`` (absolute paths are kept).
* Boxes: ``anns.gt_boxes`` is (x, y, z, l, w, h, yaw) already in the ego frame (the script takes
  R_ego^T (t - t_ego) and yaw - ego yaw), so it is only reordered to (x, y, z, w, l, h, yaw) and the yaw
  wrapped to (-pi, pi]. ``gt_velocity_3d`` is in the lidar frame (inv(R_l2e) inv(R_e2g) v) and is rotated into
  the ego frame with lidar2ego. Classes: vehicle -> car, bicycle, pedestrian, traffic_cone, barrier unchanged;
  generic_object and czone_sign have no detection class and are left out.
* Commands: the one-hot ``driving_command`` (left, forward, right, unknown); unknown leaves the frame to the
  trajectory rule of ``driveworld.data.prepare``.
* Actions: nuPlan logs no steering angle. Speed is ``ego_dynamic_state[0]`` (vx in the ego frame), the
  steering-wheel angle that of a kinematic bicycle at the logged yaw rate ``can_bus[15]``
  (``driveworld.data.actions``).
* Occupancy: OpenScene's pickles spell ``occ_gt_final_path`` relative to OpenScene's repository
  (``dataset/openscene-v1.0/occupancy/<split>/<scene>/occ_gt/<NNN>_occ_final.npy``), while the labels ship as
  OpenScene v1.0's ``occupancy/`` folder. A relative path P is looked for at ``root/P``, then at
  ``root/occupancy/<P after its occupancy/>`` (v1.0's folder inside or linked into the root), then at
  ``<root>/../openscene-v1.0/occupancy/...`` (the two versions side by side, as OpenScene's docs lay them out);
  where none exists the second is recorded and ``prepare`` reports it missing. A frame without a path has no
  labels (``prepare`` records that as a problem of the sample).
* Scenes: frames grouped by ``scene_name`` within each pickle, in time order. Split: the ``meta_datas/<split>``
  folder (OpenScene: mini, trainval, test), unless ``splits.json`` at the root ({"train": [...], "val": [...]})
  lists the scene's ``log_name`` or ``scene_name``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from driveworld.classes import NUPLAN_CAMERAS, NUSC_DETECTION_CLASSES, NUSCENES_LIKE_CAMERAS
from driveworld.core import NUPLAN_VEHICLE, Vehicle
from driveworld.data import DataError
from driveworld.data.actions import steering_from_yaw_rate
from driveworld.data.index import SampleRecord, SceneSamples
from driveworld.data.nuscenes_root import invert_splits
from driveworld.data.openscene_pickle import RestrictedUnpickler, UnsafePickleError, restricted_load

__all__ = ["BOX_CLASS", "CAMERA_SETS", "NUPLAN_CAMERAS", "NUSCENES_LIKE_CAMERAS", "RestrictedUnpickler",
           "UnsafePickleError", "read_openscene_root", "restricted_load", "select_cameras"]

BOX_CLASS = {"vehicle": "car", "bicycle": "bicycle", "pedestrian": "pedestrian", "traffic_cone": "traffic_cone",
             "barrier": "barrier"}
CAMERA_SETS: dict[str, tuple[str, ...]] = {"nuplan8": NUPLAN_CAMERAS, "nuscenes6": NUSCENES_LIKE_CAMERAS}
_COMMAND_OF_SLOT = (1, 2, 0)  # one-hot slot (left, forward, right) -> ours (0 right, 1 left, 2 straight)
_FRAME_KEYS = ("token", "timestamp", "ego2global", "lidar2ego", "cams", "scene_name")


def select_cameras(spec: str | Sequence[str] | None, meta: dict | None = None) -> tuple[str, ...]:
    """The camera channels to index, in order.

    spec: None (the ``cameras`` that ``driveworld_meta.json`` lists, as driveworld's exports do, else all eight),
    a name of :data:`CAMERA_SETS`, a comma-separated string or a sequence of nuPlan channels.
    """
    where = "--cameras"
    if spec is None:
        listed = (meta or {}).get("cameras")
        if listed is None:
            return NUPLAN_CAMERAS
        spec, where = listed, "driveworld_meta.json cameras"
    if isinstance(spec, str):
        spec = CAMERA_SETS.get(spec) or [c.strip() for c in spec.split(",") if c.strip()]
    cameras = tuple(str(c) for c in spec) if isinstance(spec, (list, tuple)) else ()
    bad = [c for c in cameras if c not in NUPLAN_CAMERAS]
    if not cameras or bad or len(set(cameras)) != len(cameras):
        raise DataError(f"{where} {spec!r}: expected {' or '.join(CAMERA_SETS)} or distinct nuPlan channels from "
                        f"{', '.join(NUPLAN_CAMERAS)}" + (f" (unknown: {bad})" if bad else ""))
    return cameras


def _rigid(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, translation
    return pose


def _array(owner: dict, key: str, width: int, where: str) -> np.ndarray:
    """``owner[key]`` as (N, width) float64 (N may be 0), or DataError naming the field."""
    value = owner.get(key)
    try:
        array = np.asarray([] if value is None else value, dtype=np.float64)
    except (TypeError, ValueError):
        array = None
    if array is not None and array.size == 0:
        return np.zeros((0, width))
    if array is None or array.ndim != 2 or array.shape[1] != width:
        raise DataError(f"{where}: anns.{key} of shape {np.shape(value)}, expected (N, {width}) numbers")
    return array


def _boxes(anns: dict, lidar2ego: np.ndarray, where: str) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """OpenScene ego-frame boxes (x, y, z, l, w, h, yaw) + lidar-frame velocities -> ego-frame index rows
    (x, y, z, w, l, h, yaw, vx, vy), detection-class labels and track tokens."""
    if not isinstance(anns, dict):
        raise DataError(f"{where}: anns is a {type(anns).__name__}, expected a dict of gt_boxes, gt_names, ...")
    names = [str(n) for n in anns.get("gt_names", [])]
    gt = _array(anns, "gt_boxes", 7, where)
    velocity = _array(anns, "gt_velocity_3d", 3, where)
    tracks = list(anns.get("track_tokens", []))
    if not len(gt) == len(names) == len(velocity) == len(tracks):
        raise DataError(f"{where}: anns hold {len(gt)} gt_boxes, {len(names)} gt_names, {len(velocity)} "
                        f"gt_velocity_3d and {len(tracks)} track_tokens, expected one of each per box")
    keep = [i for i, n in enumerate(names) if n in BOX_CLASS]
    gt, velocity = gt[keep], velocity[keep] @ lidar2ego[:3, :3].T
    yaw = np.arctan2(np.sin(gt[:, 6]), np.cos(gt[:, 6]))[:, None]
    rows = np.concatenate([gt[:, :3], gt[:, [4, 3, 5]], yaw, velocity[:, :2]], axis=1)
    labels = np.array([NUSC_DETECTION_CLASSES.index(BOX_CLASS[names[i]]) for i in keep], dtype=np.int64)
    return rows, labels, [str(tracks[i]) for i in keep]


def _matrix(owner: dict, key: str, shape: tuple[int, ...], where: str) -> np.ndarray:
    """``owner[key]`` as a float64 array of ``shape``, or DataError naming the field and the shape expected."""
    value = owner.get(key)
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        array = None
    if value is None or array is None or array.shape != shape:
        found = "missing" if value is None else f"of shape {getattr(array, 'shape', '?')}"
        raise DataError(f"{where}: {key} is {found}, expected a {' x '.join(map(str, shape))} array")
    return array


def _label_path(root: Path, path: object) -> str | None:
    """Where a frame's occupancy / flow file is (see the module docstring), relative to ``root`` if inside it."""
    if not path:
        return None
    rel = Path(str(path))
    if rel.is_absolute():
        return rel.as_posix()
    candidates = [root / rel]
    if "occupancy" in rel.parts:
        tail = Path(*rel.parts[len(rel.parts) - rel.parts[::-1].index("occupancy"):])
        candidates += [root / "occupancy" / tail, root.parent / "openscene-v1.0" / "occupancy" / tail]
    found = next((c for c in candidates if c.is_file()), candidates[min(1, len(candidates) - 1)])
    return found.relative_to(root).as_posix() if found.is_relative_to(root) else found.as_posix()


def _camera(split: str, cams: dict, ch: str, lidar2ego: np.ndarray, where: str
            ) -> tuple[str, np.ndarray, np.ndarray]:
    """(image path, 3 x 3 intrinsic, 4 x 4 cam2ego) of channel ``ch``; DataError naming what is wrong."""
    cam = cams.get(ch)
    if not isinstance(cam, dict):
        raise DataError(f"{where}: camera {ch} missing from the meta data (cams holds {sorted(cams)})")
    if "data_path" not in cam:
        raise DataError(f"{where}: camera {ch} lacks data_path, expected data_path, cam_intrinsic, "
                        "sensor2lidar_rotation and sensor2lidar_translation")
    data_path = Path(str(cam["data_path"]))
    image = data_path.as_posix() if data_path.is_absolute() else f"sensor_blobs/{split}/{data_path.as_posix()}"
    intrinsic = _matrix(cam, "cam_intrinsic", (3, 3), f"{where} camera {ch}")
    cam2lidar = _rigid(_matrix(cam, "sensor2lidar_rotation", (3, 3), f"{where} camera {ch}"),
                       _matrix(cam, "sensor2lidar_translation", (3,), f"{where} camera {ch}"))
    return image, intrinsic, lidar2ego @ cam2lidar


def _number(owner: dict, key: str, index: int) -> float:
    try:
        return float(np.asarray(owner[key], dtype=np.float64).reshape(-1)[index])
    except (KeyError, IndexError, TypeError, ValueError):
        return float("nan")


def _sample(root: Path, split: str, frame: dict, cameras: Sequence[str], vehicle: Vehicle, where: str
            ) -> SampleRecord:
    lidar2ego = _matrix(frame, "lidar2ego", (4, 4), where)
    ego2global = _matrix(frame, "ego2global", (4, 4), where)
    if not isinstance(frame["cams"], dict):
        raise DataError(f"{where}: cams is a {type(frame['cams']).__name__}, expected a dict of camera channels")
    camera_problems = []
    cams, intrinsics, cam2ego = [], [], []
    for ch in cameras:
        try:
            image, intrinsic, pose = _camera(split, frame["cams"], ch, lidar2ego, where)
        except DataError as err:  # a calibration problem spoils this camera only
            camera_problems.append(str(err))
            image, intrinsic, pose = "", np.full((3, 3), np.nan), np.full((4, 4), np.nan)
        cams.append(image)
        intrinsics.append(intrinsic)
        cam2ego.append(pose)
    boxes, labels, instances = _boxes(frame.get("anns", {}), lidar2ego, where)
    speed = _number(frame, "ego_dynamic_state", 0)
    speed = speed if np.isfinite(speed) else _number(frame, "can_bus", 10)
    yaw_rate = _number(frame, "can_bus", 15)
    one_hot = np.asarray(frame.get("driving_command", np.zeros(4))).reshape(-1)
    slot = int(np.argmax(one_hot)) if one_hot.size == 4 and one_hot.any() else 3
    return SampleRecord(
        token=str(frame["token"]), timestamp=int(frame["timestamp"]),
        ego2global=ego2global, cams=cams,
        intrinsics=np.stack(intrinsics), cam2ego=np.stack(cam2ego), boxes=boxes, labels=labels,
        instances=instances, occ=_label_path(root, frame.get("occ_gt_final_path")),
        flow=_label_path(root, frame.get("flow_gt_final_path")),
        command=_COMMAND_OF_SLOT[slot] if slot < 3 else None,
        can_action=(speed, float(steering_from_yaw_rate(np.array([speed]), np.array([yaw_rate]), vehicle)[0]))
        if np.isfinite([speed, yaw_rate]).all() else None,
        camera_problems=camera_problems)


def _split_table(root: Path) -> dict[str, str]:
    """log or scene name -> split, from ``splits.json`` if the root has one."""
    path = root / "splits.json"
    if not path.is_file():
        return {}
    try:
        table = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise DataError(f"{path}: not readable JSON ({type(err).__name__}: {err})") from None
    if not isinstance(table, dict) or not all(isinstance(v, list) for v in table.values()):
        raise DataError(f"{path}: expected an object of split name -> list of OpenScene log or scene names, e.g. "
                        '{"train": ["2021.05.12.22.00.38_veh-35_01008_01518"], "val": []}')
    return invert_splits(table, path)


def read_openscene_root(root: Path, cameras: Sequence[str] = NUPLAN_CAMERAS, vehicle: Vehicle = NUPLAN_VEHICLE
                        ) -> list[SceneSamples]:
    """Every scene of every ``meta_datas/<split>/*.pkl`` under ``root``, in (split, log, time) order, with the
    images, intrinsics (N, 3, 3) and cam2ego (N, 4, 4) of ``cameras`` (N channels, in that order)."""
    root = Path(root)
    pickles = sorted((root / "meta_datas").glob("*/*.pkl"))
    if not pickles:
        raise DataError(f"{root}: no OpenScene meta data (expected meta_datas/<split>/<log>.pkl)")
    splits = _split_table(root)
    scenes: list[SceneSamples] = []
    seen: dict[str, Path] = {}  # scene name -> the pickle it came from
    for path in pickles:
        frames = restricted_load(path)
        if not isinstance(frames, list) or not all(isinstance(f, dict) for f in frames):
            raise DataError(f"{path}: expected a list of per-frame dicts, got {type(frames).__name__}")
        by_scene: dict[str, list[dict]] = {}
        for frame in frames:
            missing = [k for k in _FRAME_KEYS if k not in frame]
            if missing:
                raise DataError(f"{path}: frame {frame.get('token', '?')} lacks fields {missing}")
            ts = frame["timestamp"]
            if not isinstance(ts, (int, np.integer)) or isinstance(ts, bool) or not 0 <= ts < 2**63:
                raise DataError(f"{path}: frame {frame['token']!r:.40} has timestamp {ts!r:.40}, expected "
                                "microseconds since the epoch (an integer)")
            by_scene.setdefault(str(frame["scene_name"]), []).append(frame)
        for name, members in by_scene.items():
            if seen.setdefault(name, path) != path:
                raise DataError(f"{path}: scene {name!r} is also in {seen[name]} (split {seen[name].parent.name!r}, "
                                f"here {path.parent.name!r}); a scene belongs to one log and one split")
            members.sort(key=lambda f: int(f["timestamp"]))
            log_name = str(members[0].get("log_name", path.stem))
            split = splits.get(name, splits.get(log_name, path.parent.name))
            samples = [_sample(root, path.parent.name, f, cameras, vehicle, f"{path} frame {f['token']}")
                       for f in members]
            scenes.append(SceneSamples(name, str(members[0].get("map_location", "")), split, samples))
    return scenes
