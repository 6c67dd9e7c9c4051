"""Export SceneRecords as an OpenScene-style root (OpenDriveLab/OpenScene v1.1 meta data + v1.0 occupancy).

OpenScene (``docs/dataset_stats.md``) stores one pickle of per-frame dicts per nuPlan log, sensor blobs per
log and sparse occupancy / flow files. A SceneRecord has no log, so each scene is one log
(``driveworld-<location>-<scene>``) and the split folder is ``SceneRecord.split``. Nothing of a scene is
needed after its own files, so :class:`OpenSceneStream` / :func:`export_openscene_stream` write each scene as
it arrives and keep only its log name for ``driveworld_meta.json``. Layout::

    out/
      meta_datas/<split>/<log_name>.pkl                   list of per-frame dicts (keys below)
      sensor_blobs/<split>/<log_name>/<CAM_*>/<token>.jpg
      sensor_blobs/<split>/<log_name>/LIDAR_TOP/<token>.pcd.bin    float32 (P, 5) x, y, z, intensity, ring
      occupancy/<split>/<log_name>/<token>_occ_final.npy  int64 (N, 2): flat voxel index, OpenScene class
      occupancy/<split>/<log_name>/<token>_flow_final.npy float32 (N, 2): (vx, vy) m/s of the same N voxels
      driveworld_meta.json                                class list, Occ3D mapping, index order, this layout

Per-frame dict, as OpenScene's ``create_openscene_metadata.py`` writes it: token, frame_idx, timestamp,
log_name, log_token, scene_name, scene_token, map_location, roadblock_ids, vehicle_name, can_bus (18,),
lidar_path, lidar2ego_translation / _rotation (w, x, y, z), ego2global_translation / _rotation,
ego_dynamic_state [vx, vy, ax, ay] (ego frame), traffic_lights, driving_command (one-hot left, forward,
right, unknown), cams {channel: data_path, sensor2lidar_rotation (3, 3), sensor2lidar_translation,
cam_intrinsic, distortion}, sample_prev / sample_next (token or None), ego2global, lidar2ego, lidar2global
(4, 4), anns {gt_boxes (N, 7) x, y, z, l, w, h, yaw, gt_names, gt_velocity_3d (N, 3), instance_tokens,
track_tokens}, occ_gt_final_path, flow_gt_final_path (None where a frame has no OpenScene labels).
Boxes, velocities and camera extrinsics are in the lidar frame (OpenScene's merged nuPlan point cloud frame,
mmdet3d's LiDAR box mode); the occupancy grid is in the ego frame. data_path and lidar_path are relative to
``sensor_blobs/<split>`` (as in OpenScene); the occupancy paths are relative to ``out``. Tokens equal the
nuScenes export's sample / sample_annotation / instance tokens of the same frame and object. The pickles
hold only builtins and numpy arrays, so a restricted unpickler can load them.

Occupancy grid: [-50, 50]^2 x [-4, 4] m, 0.5 m voxels, (X, Y, Z) = (200, 200, 16). The flat index of voxel
(x, y, z) is ``z * 200 * 200 + y * 200 + x``, the order OpenScene's loaders reshape to (Z, Y, X); free
voxels (class 11) are not stored.
"""

from __future__ import annotations

import pickle
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from .. import __version__
from ..classes import LIDAR, OCC3D_CLASSES
from .export_io import (
    StreamingExport,
    check_finite,
    nearest_can,
    rotation_to_quaternion,
    write_jpg,
    write_json,
    write_lidar_bin,
    write_npy,
)
from .export_tables import (
    annotation_token,
    check_occ3d_ids,
    check_scene_names,
    instance_token,
    log_name,
    log_token,
    sample_token,
    scene_token,
    validate_scene,
)
from .record import FrameRecord, SceneRecord

OPENSCENE_GRID = (200, 200, 16)
# OpenScene's occupancy classes, in label order, from its baseline configs (DriveEngine/projects/configs/
# bevformer/bev_tiny_occ_r50_nuplan.py: 10 nuPlan box classes, then 10 = background, 11 = free).
OPENSCENE_CLASSES: tuple[str, ...] = (
    "vehicle", "place_holder1", "place_holder2", "place_holder3", "czone_sign", "bicycle", "generic_object",
    "pedestrian", "traffic_cone", "barrier", "background", "free",
)
OPENSCENE_FREE = OPENSCENE_CLASSES.index("free")
# Occ3D -> OpenScene. Our choices where nuPlan's coarser taxonomy merges classes: all four-wheeled and larger
# vehicles (and trailers) are "vehicle"; motorcycles join bicycles as nuPlan's two-wheeler class; Occ3D's
# "others" objects are "generic_object"; every static and ground class is "background".
OCC3D_TO_OPENSCENE: dict[str, str] = {
    "others": "generic_object",
    "barrier": "barrier",
    "bicycle": "bicycle",
    "bus": "vehicle",
    "car": "vehicle",
    "construction_vehicle": "vehicle",
    "motorcycle": "bicycle",
    "pedestrian": "pedestrian",
    "traffic_cone": "traffic_cone",
    "trailer": "vehicle",
    "truck": "vehicle",
    "driveable_surface": "background",
    "other_flat": "background",
    "sidewalk": "background",
    "terrain": "background",
    "manmade": "background",
    "vegetation": "background",
    "free": "free",
}
_OCC3D_TO_OPENSCENE_LUT = np.array([OPENSCENE_CLASSES.index(OCC3D_TO_OPENSCENE[c]) for c in OCC3D_CLASSES],
                                   dtype=np.int64)
# nuScenes category -> OpenScene box class (gt_names), consistent with OCC3D_TO_OPENSCENE; first prefix wins.
_BOX_CLASS_BY_PREFIX: tuple[tuple[str, str], ...] = (
    ("vehicle.bicycle", "bicycle"),
    ("vehicle.motorcycle", "bicycle"),
    ("vehicle.", "vehicle"),
    ("human.pedestrian.", "pedestrian"),
    ("movable_object.trafficcone", "traffic_cone"),
    ("movable_object.barrier", "barrier"),
)
# Our command convention (0 right, 1 left, 2 straight) -> OpenScene's one-hot slot (left, forward, right).
_COMMAND_SLOT = {0: 2, 1: 0, 2: 1}
_UNKNOWN_COMMAND_SLOT = 3
PICKLE_PROTOCOL = 4  # fixed, so the bytes do not depend on the Python version's HIGHEST_PROTOCOL


def occupancy_to_sparse(semantics: np.ndarray, flow: np.ndarray | None = None
                        ) -> tuple[np.ndarray, np.ndarray | None]:
    """Dense Occ3D-id grid (200, 200, 16) [x, y, z] -> OpenScene (N, 2) int64 [flat_index, class] rows.

    ``flow`` (200, 200, 16, 2), if given, is gathered into (N, 2) float32 rows aligned with the occupancy.
    """
    labels = _OCC3D_TO_OPENSCENE_LUT[np.asarray(semantics, dtype=np.int64)]
    labels_zyx = labels.transpose(2, 1, 0).reshape(-1)
    index = np.flatnonzero(labels_zyx != OPENSCENE_FREE)
    sparse = np.stack([index, labels_zyx[index]], axis=1).astype(np.int64)
    if flow is None:
        return sparse, None
    flow_zyx = np.asarray(flow, dtype=np.float32).transpose(2, 1, 0, 3).reshape(-1, 2)
    return sparse, np.ascontiguousarray(flow_zyx[index])


def sparse_to_dense(sparse: np.ndarray) -> np.ndarray:
    """OpenScene (N, 2) [flat_index, class] -> (200, 200, 16) int64 grid indexed [x, y, z], 11 = free."""
    x, y, z = OPENSCENE_GRID
    dense = np.full(x * y * z, OPENSCENE_FREE, dtype=np.int64)
    dense[sparse[:, 0]] = sparse[:, 1]
    return dense.reshape(z, y, x).transpose(2, 1, 0)


def export_openscene(scenes: list[SceneRecord], out: Path, overwrite: bool = False) -> Path:
    """Write ``scenes`` as an OpenScene-style root at ``out`` and return ``out``.

    Same guarantees as :func:`driveworld.sim.export.export_nuscenes`: built in a temporary sibling and renamed
    into place; FileExistsError for a non-empty ``out`` without ``overwrite``; ValueError for invalid records.
    """
    check_scene_names([s.name for s in scenes])  # the list's cross-scene checks come first, as they always did
    return export_openscene_stream(scenes, out, overwrite)


def export_openscene_stream(scenes: Iterable[SceneRecord], out: Path, overwrite: bool = False) -> Path:
    """:func:`export_openscene` over an iterable (e.g. ``generate_world(...)``), holding one scene at a time.

    An exception raised by ``scenes`` itself aborts the export like an invalid record: nothing appears at
    ``out``. The output is byte-identical to ``export_openscene(list(scenes), ...)``.
    """
    with OpenSceneStream(out, overwrite) as export:
        for scene in scenes:
            export.add(scene)
            # Unbind before the loop asks for the next scene, or this one stays alive while it is simulated.
            del scene
    return export.out


class OpenSceneStream(StreamingExport):
    """An OpenScene export fed one scene at a time (see :class:`~.export_io.StreamingExport`).

    ``add`` validates the scene (the checks of ``validate_scenes`` plus the OpenScene label shapes) and writes
    its pickle, sensor blobs and sparse occupancy / flow. No file depends on another scene, so only ``logs``
    (split -> log names) is kept, for the ``driveworld_meta.json`` written when the block ends.
    """

    def __init__(self, out: Path, overwrite: bool = False) -> None:
        super().__init__(out, overwrite)
        self.logs: dict[str, list[str]] = {}  # split -> log names, in arrival order
        self._names: set[str] = set()

    def _add(self, root: Path, scene: SceneRecord) -> None:
        validate_scene(scene, self._names)
        for i, frame in enumerate(scene.frames):
            _check_openscene_labels(frame, f"scene {scene.name} frame {i}")
        log = log_name(scene)
        infos = [_frame_info(root, scene, i) for i in range(len(scene.frames))]
        with open(_mkdir(root / "meta_datas" / scene.split) / f"{log}.pkl", "wb") as f:
            pickle.dump(infos, f, protocol=PICKLE_PROTOCOL)
        self.logs.setdefault(scene.split, []).append(log)

    def _finish(self, root: Path) -> None:
        if not self.logs:
            raise ValueError("no scenes to export")
        write_json(root / "driveworld_meta.json", {
            "generator": "driveworld",
            "generator_version": __version__,
            "format": "openscene",
            "openscene_classes": list(OPENSCENE_CLASSES),
            "occ3d_to_openscene": OCC3D_TO_OPENSCENE,
            "grid": {"range": [-50.0, -50.0, -4.0, 50.0, 50.0, 4.0], "voxel_size": 0.5,
                     "shape_xyz": list(OPENSCENE_GRID), "frame": "ego"},
            "flat_index": "z * 200 * 200 + y * 200 + x (row-major over (Z, Y, X)); free voxels (11) omitted",
            "flow": "float32 (N, 2) (vx, vy) m/s along the ego axes, row i belongs to occupancy row i",
            "logs": self.logs,
        })


def _mkdir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    return path


def _check_openscene_labels(frame: FrameRecord, where: str) -> None:
    for key, shape in (("semantics", OPENSCENE_GRID), ("flow", (*OPENSCENE_GRID, 2))):
        if key in frame.openscene and np.shape(frame.openscene[key]) != shape:
            raise ValueError(f"{where} openscene[{key!r}]: shape {np.shape(frame.openscene[key])} != {shape}")
    if "semantics" in frame.openscene:
        check_occ3d_ids(frame.openscene["semantics"], f"{where} openscene['semantics']")
    if "flow" in frame.openscene:
        check_finite(frame.openscene["flow"], f"{where} openscene['flow']")


def _box_class(category: str) -> str:
    matches = (name for prefix, name in _BOX_CLASS_BY_PREFIX if category.startswith(prefix))
    return next(matches, "generic_object")


def _frame_info(root: Path, scene: SceneRecord, i: int) -> dict:
    """Write frame ``i``'s sensor blobs and labels under ``root``; return its OpenScene meta-data dict."""
    frame, name, log = scene.frames[i], scene.name, log_name(scene)
    tok = sample_token(name, i)
    blobs = root / "sensor_blobs" / scene.split
    calib = {c.channel: c for c in scene.calibration}
    lidar2ego = np.asarray(calib[LIDAR].sensor2ego, dtype=np.float64)
    ego2global = np.asarray(frame.ego2global, dtype=np.float64)
    lidar2global = ego2global @ lidar2ego
    ego2lidar = np.linalg.inv(lidar2ego)

    lidar_path = f"{log}/{LIDAR}/{tok}.pcd.bin"
    write_lidar_bin(blobs / lidar_path, frame.lidar)
    cams = {}
    for c in scene.calibration:
        if c.modality != "camera":
            continue
        data_path = f"{log}/{c.channel}/{tok}.jpg"
        write_jpg(blobs / data_path, frame.images[c.channel])
        cam2lidar = ego2lidar @ np.asarray(c.sensor2ego, dtype=np.float64)
        cams[c.channel] = {"data_path": data_path, "sensor2lidar_rotation": cam2lidar[:3, :3],
                           "sensor2lidar_translation": cam2lidar[:3, 3],
                           "cam_intrinsic": np.asarray(c.intrinsic, dtype=np.float64),
                           "distortion": np.zeros(5)}  # the world renders ideal pinhole images

    occ_path = flow_path = None
    if "semantics" in frame.openscene:
        sparse, flow = occupancy_to_sparse(frame.openscene["semantics"], frame.openscene.get("flow"))
        occ_path = f"occupancy/{scene.split}/{log}/{tok}_occ_final.npy"
        write_npy(root / occ_path, sparse)
        if flow is not None:
            flow_path = f"occupancy/{scene.split}/{log}/{tok}_flow_final.npy"
            write_npy(root / flow_path, flow)

    can = nearest_can(scene, frame.timestamp_us)
    e2g_rotation = rotation_to_quaternion(ego2global[:3, :3])
    command = np.zeros(4, dtype=np.int64)
    command[_COMMAND_SLOT.get(int(frame.command), _UNKNOWN_COMMAND_SLOT)] = 1
    return {
        "token": tok,
        "frame_idx": i,
        "timestamp": int(frame.timestamp_us),
        "log_name": log,
        "log_token": log_token(name),
        "scene_name": name,
        "scene_token": scene_token(name),
        "map_location": scene.location,
        "roadblock_ids": [],
        "vehicle_name": "driveworld-ego",
        # OpenScene's CanBus tensor: position, quaternion, acceleration, velocity, angular rate, two zeros.
        "can_bus": np.concatenate([ego2global[:3, 3], e2g_rotation, can.accel, can.vel, can.rotation_rate,
                                   np.zeros(2)]).astype(np.float64),
        "lidar_path": lidar_path,
        "lidar2ego_translation": lidar2ego[:3, 3].copy(),
        "lidar2ego_rotation": rotation_to_quaternion(lidar2ego[:3, :3]),
        "ego2global_translation": ego2global[:3, 3].copy(),
        "ego2global_rotation": np.array(e2g_rotation),
        "ego_dynamic_state": [float(can.vel[0]), float(can.vel[1]), float(can.accel[0]), float(can.accel[1])],
        "traffic_lights": [],
        "driving_command": command,
        "cams": cams,
        "sample_prev": sample_token(name, i - 1) if i > 0 else None,
        "sample_next": sample_token(name, i + 1) if i + 1 < len(scene.frames) else None,
        "ego2global": ego2global.copy(),
        "lidar2ego": lidar2ego.copy(),
        "lidar2global": lidar2global,
        "anns": _annotations(scene, i, np.linalg.inv(lidar2global)),
        "occ_gt_final_path": occ_path,
        "flow_gt_final_path": flow_path,
    }


def _annotations(scene: SceneRecord, i: int, global2lidar: np.ndarray) -> dict:
    """Frame ``i``'s boxes in the lidar frame: (x, y, z, l, w, h, yaw), velocities (vx, vy, vz)."""
    anns = scene.frames[i].annotations
    rotation, translation = global2lidar[:3, :3], global2lidar[:3, 3]
    centers = np.array([a.center for a in anns], dtype=np.float64).reshape(-1, 3) @ rotation.T + translation
    yaws = np.array([a.yaw for a in anns], dtype=np.float64)
    headings = np.stack([np.cos(yaws), np.sin(yaws), np.zeros_like(yaws)], axis=1) @ rotation.T
    wlh = np.array([a.size_wlh for a in anns], dtype=np.float64).reshape(-1, 3)
    velocity = np.array([[*a.velocity, 0.0] for a in anns], dtype=np.float64).reshape(-1, 3) @ rotation.T
    yaw = np.arctan2(headings[:, 1], headings[:, 0])[:, None]
    boxes = np.concatenate([centers, wlh[:, [1, 0, 2]], yaw], axis=1)
    return {
        "gt_boxes": boxes,
        "gt_names": np.array([_box_class(a.category) for a in anns], dtype="<U16"),
        "gt_velocity_3d": velocity,
        "instance_tokens": [annotation_token(scene.name, i, a.instance) for a in anns],
        "track_tokens": [instance_token(scene.name, a.instance) for a in anns],
    }
