"""OpenScene meta data (``meta_datas/<split>/<log>.pkl``) -> scenes of index records, never running pickled code.

OpenScene ships its per-frame meta data as pickles. A pickle can name any importable callable, so they are read
with :class:`RestrictedUnpickler`, which resolves only the builtin container / scalar types and numpy's array
reconstruction globals; any other global (``os.system``, ``subprocess.Popen``, ``builtins.eval``, ...) raises
:class:`UnsafePickleError` naming the file and the refused global, before anything is called.

Per frame (OpenScene's ``create_openscene_metadata.py`` layout, as ``driveworld.sim.export_openscene`` writes
it): boxes, velocities and camera extrinsics are in the lidar frame and are moved to the ego frame with
``lidar2ego``; ``cam_intrinsic`` is the camera matrix; image paths are relative to ``sensor_blobs/<split>``;
occupancy paths are relative to the root (absolute paths are kept). nuPlan logs no steering angle, so the
action is the logged speed (``can_bus[10]``, ego-frame vx) and the steering-wheel angle of a kinematic bicycle
at the logged yaw rate (``can_bus[15]``, see ``driveworld.data.actions``). Box classes map to the nuScenes
detection classes as vehicle -> car, bicycle -> bicycle, pedestrian, traffic_cone, barrier unchanged; the
other OpenScene classes (generic_object, czone_sign) have no detection class and are left out. A frame's
one-hot ``driving_command`` (left, forward, right, unknown) gives its command; unknown leaves it to the
trajectory rule of ``driveworld.data.prepare``.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import numpy as np

from driveworld.classes import CAMERAS, NUSC_DETECTION_CLASSES
from driveworld.data import DataError
from driveworld.data.actions import steering_from_yaw_rate
from driveworld.data.index import SampleRecord, SceneSamples

_SAFE_BUILTINS = frozenset({"dict", "list", "tuple", "set", "frozenset", "int", "float", "complex", "bool", "str",
                            "bytes", "bytearray", "slice", "range"})
_SAFE_GLOBALS = frozenset({
    ("numpy", "ndarray"), ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "scalar"),  # numpy >= 2 pickles
    ("_codecs", "encode"),  # protocol-2 pickles store bytes as _codecs.encode(str, "latin1")
})
BOX_CLASS = {"vehicle": "car", "bicycle": "bicycle", "pedestrian": "pedestrian", "traffic_cone": "traffic_cone",
             "barrier": "barrier"}
_COMMAND_OF_SLOT = (1, 2, 0)  # one-hot slot (left, forward, right) -> ours (0 right, 1 left, 2 straight)


class UnsafePickleError(DataError):
    """A pickle names a global outside the allow-list."""


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only builtin containers / scalars and numpy array reconstruction."""

    def __init__(self, file: Any, source: Path) -> None:
        super().__init__(file)
        self.source = source

    def find_class(self, module: str, name: str) -> Any:
        if (module == "builtins" and name in _SAFE_BUILTINS) or (module, name) in _SAFE_GLOBALS:
            return super().find_class(module, name)
        raise UnsafePickleError(f"{self.source}: refused to unpickle the global {module}.{name}; OpenScene meta "
                                "data may only hold builtins and numpy arrays")


def restricted_load(path: Path) -> Any:
    """Unpickle ``path`` with :class:`RestrictedUnpickler`; DataError if it is unsafe, truncated or corrupt."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            return RestrictedUnpickler(f, path).load()
    except DataError:
        raise
    except FileNotFoundError:
        raise DataError(f"{path}: meta data file not found") from None
    except (pickle.UnpicklingError, EOFError, AttributeError, ValueError, TypeError, IndexError) as err:
        raise DataError(f"{path}: truncated or corrupt pickle ({type(err).__name__}: {err})") from None


def _rigid(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, translation
    return pose


def _boxes(anns: dict, lidar2ego: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """OpenScene lidar-frame boxes (x, y, z, l, w, h, yaw) -> ego-frame rows (x, y, z, w, l, h, yaw, vx, vy)."""
    names = [str(n) for n in anns.get("gt_names", [])]
    keep = [i for i, n in enumerate(names) if n in BOX_CLASS]
    gt = np.asarray(anns.get("gt_boxes", np.zeros((0, 7))), dtype=np.float64).reshape(-1, 7)[keep]
    velocity = np.asarray(anns.get("gt_velocity_3d", np.zeros((0, 3))), dtype=np.float64).reshape(-1, 3)[keep]
    rotation, translation = lidar2ego[:3, :3], lidar2ego[:3, 3]
    centers = gt[:, :3] @ rotation.T + translation
    headings = np.stack([np.cos(gt[:, 6]), np.sin(gt[:, 6]), np.zeros(len(gt))], axis=1) @ rotation.T
    velocity = velocity @ rotation.T
    rows = np.concatenate([centers, gt[:, [4, 3, 5]], np.arctan2(headings[:, 1], headings[:, 0])[:, None],
                           velocity[:, :2]], axis=1)
    labels = np.array([NUSC_DETECTION_CLASSES.index(BOX_CLASS[names[i]]) for i in keep], dtype=np.int64)
    tracks = anns.get("track_tokens", [])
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


def _occ_path(path: str | None) -> str | None:
    return Path(path).as_posix() if path else None


def _sample(split: str, frame: dict, where: str) -> SampleRecord:
    lidar2ego = _matrix(frame, "lidar2ego", (4, 4), where)
    ego2global = _matrix(frame, "ego2global", (4, 4), where)
    camera_problems = []
    cams, intrinsics, cam2ego = [], [], []
    for ch in CAMERAS:
        cam = frame["cams"].get(ch)
        if cam is None:
            camera_problems.append(f"{where}: camera {ch} missing from the meta data")
            cams.append("")
            intrinsics.append(np.full((3, 3), np.nan))
            cam2ego.append(np.full((4, 4), np.nan))
            continue
        try:
            image = f"sensor_blobs/{split}/{cam['data_path']}"
            intrinsic = _matrix(cam, "cam_intrinsic", (3, 3), f"{where} camera {ch}")
            cam2lidar = _rigid(_matrix(cam, "sensor2lidar_rotation", (3, 3), f"{where} camera {ch}"),
                               _matrix(cam, "sensor2lidar_translation", (3,), f"{where} camera {ch}"))
        except (DataError, KeyError) as err:  # a calibration problem spoils this camera only
            camera_problems.append(str(err) if isinstance(err, DataError) else
                                   f"{where}: camera {ch} lacks {err}, expected data_path, cam_intrinsic, "
                                   "sensor2lidar_rotation and sensor2lidar_translation")
            cams.append("")
            intrinsics.append(np.full((3, 3), np.nan))
            cam2ego.append(np.full((4, 4), np.nan))
            continue
        cams.append(image)
        intrinsics.append(intrinsic)
        cam2ego.append(lidar2ego @ cam2lidar)
    boxes, labels, instances = _boxes(frame.get("anns", {}), lidar2ego)
    can = np.asarray(frame.get("can_bus", np.full(18, np.nan)), dtype=np.float64)
    speed, yaw_rate = float(can[10]), float(can[15])
    one_hot = np.asarray(frame.get("driving_command", np.zeros(4)))
    slot = int(np.argmax(one_hot)) if one_hot.any() else 3
    return SampleRecord(
        token=str(frame["token"]), timestamp=int(frame["timestamp"]),
        ego2global=ego2global, cams=cams,
        intrinsics=np.stack(intrinsics), cam2ego=np.stack(cam2ego), boxes=boxes, labels=labels,
        instances=instances, occ=_occ_path(frame.get("occ_gt_final_path")),
        flow=_occ_path(frame.get("flow_gt_final_path")),
        command=_COMMAND_OF_SLOT[slot] if slot < 3 else None,
        can_action=(speed, float(steering_from_yaw_rate(np.array([speed]), np.array([yaw_rate]))[0]))
        if np.isfinite([speed, yaw_rate]).all() else None,
        camera_problems=camera_problems)


def read_openscene_root(root: Path) -> list[SceneSamples]:
    """Every scene of every ``meta_datas/<split>/*.pkl`` under ``root``, in (split, log, time) order."""
    root = Path(root)
    pickles = sorted((root / "meta_datas").glob("*/*.pkl"))
    if not pickles:
        raise DataError(f"{root}: no OpenScene meta data (expected meta_datas/<split>/<log>.pkl)")
    scenes: list[SceneSamples] = []
    for path in pickles:
        frames = restricted_load(path)
        if not isinstance(frames, list) or not all(isinstance(f, dict) for f in frames):
            raise DataError(f"{path}: expected a list of per-frame dicts, got {type(frames).__name__}")
        split = path.parent.name
        by_scene: dict[str, list[dict]] = {}
        for frame in frames:
            missing = [k for k in ("token", "timestamp", "ego2global", "lidar2ego", "cams", "scene_name")
                       if k not in frame]
            if missing:
                raise DataError(f"{path}: frame {frame.get('token', '?')} lacks fields {missing}")
            by_scene.setdefault(str(frame["scene_name"]), []).append(frame)
        for name, members in by_scene.items():
            members.sort(key=lambda f: int(f["timestamp"]))
            samples = [_sample(split, f, f"{path} frame {f['token']}") for f in members]
            scenes.append(SceneSamples(name, str(members[0].get("map_location", "")), split, samples))
    return scenes
