"""Export SceneRecords as a nuScenes v1.0 root with Occ3D labels, flow and the CAN-bus expansion.

The result opens unmodified with ``nuscenes.nuscenes.NuScenes(version, dataroot)`` and
``nuscenes.can_bus.can_bus_api.NuScenesCanBus(dataroot)``; the ``gts/`` folder follows Occ3D-nuScenes.
Layout of ``export_nuscenes(scenes, out, version)``::

    out/
      <version>/                      13 nuScenes tables: attribute, calibrated_sensor, category, ego_pose,
        *.json                        instance, log, map, sample, sample_annotation, sample_data, scene,
                                      sensor, visibility (schema: nuscenes-devkit docs/schema_nuscenes.md)
      samples/<CAM_*>/<scene>__<CAM_*>__<timestamp>.jpg
      samples/LIDAR_TOP/<scene>__LIDAR_TOP__<timestamp>.pcd.bin     float32 (P, 5) x, y, z, intensity, ring
      maps/<map_token>.png            drivable mask, 0.1 m/px, 255 = drivable, image row 0 = max y
      maps/driveworld/<location>.json vector map: drivable, lanes, dividers (type, dashed), crossings,
                                      sidewalks
      can_bus/<scene>_pose.json                 utime, pos, orientation, vel, accel, rotation_rate (CAN rate)
      can_bus/<scene>_steeranglefeedback.json   utime, value (rad, steering-wheel angle)
      can_bus/<scene>_vehicle_monitor.json      utime, vehicle_speed (km/h), steering (deg), yaw_rate (deg/s)
      gts/<scene>/<sample_token>/labels.npz     Occ3D: semantics, mask_lidar, mask_camera; uint8 (200,200,16)
      gts/<scene>/<sample_token>/flow.npz       flow: float16 (200, 200, 16, 2)
      splits.json                     {"train": [scene names], "val": [...]}
      driveworld_meta.json            generator version, per-scene meta / commands / actions, this layout

Occ3D grids are indexed [x, y, z] in the ego frame: x, y in [-40, 40] m, z in [-1, 5.4] m, 0.4 m voxels,
class ids of ``driveworld.classes.OCC3D_CLASSES`` (17 = free). Flow holds each voxel's (vx, vy) in m/s along
the ego axes, zero for static voxels; Occ3D has no flow, so it lives in its own file next to the labels.

The devkit's MapMask puts the global origin at the png's bottom-left pixel corner, so the png is padded
with non-drivable pixels from global (0, 0) up to the raster, and global coordinates must be >= 0 over the
map. Where a location's raster origin is negative, its global frame is translated just enough to make it 0:
every exported position (ego poses, boxes, CAN poses, vector map) equals the simulator's plus
``driveworld_meta.json["global_offset"][location]`` (zero for rasters at non-negative coordinates);
headings, velocities and ego-frame labels are unchanged. Only scene names of the form ``scene-NNNN`` can be
read back by NuScenesCanBus, which asserts that pattern (and refuses the ids it blacklists as having no CAN
data: 161-168, 170-176, 309-314); other names are exported all the same.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from .. import __version__
from ..classes import OCC3D_CLASSES
from .export_io import (
    atomic_root,
    nearest_can,
    to_jsonable,
    write_jpg,
    write_json,
    write_lidar_bin,
    write_npz,
    write_png,
)
from .export_tables import (
    build_tables,
    log_name,
    map_token,
    sample_data_filename,
    sample_token,
    validate_scenes,
)
from .record import MapLayers, SceneRecord

MAP_RESOLUTION = 0.1  # m / px, the devkit's native map resolution

LAYOUT: dict[str, str] = {
    "occ3d_labels": "gts/<scene_name>/<sample_token>/labels.npz: semantics, mask_lidar, mask_camera, "
                    "uint8 (200, 200, 16) indexed [x, y, z] in the ego frame; x, y in [-40, 40] m, "
                    "z in [-1, 5.4] m, 0.4 m voxels; Occ3D-nuScenes class ids, 17 = free",
    "flow": "gts/<scene_name>/<sample_token>/flow.npz: flow, float16 (200, 200, 16, 2), per-voxel "
            "(vx, vy) m/s along the ego axes, zero for static voxels; same grid as labels.npz",
    "can_bus": "can_bus/<scene>_{pose,steeranglefeedback,vehicle_monitor}.json, nuScenes CAN-bus "
               "expansion; pose and steeranglefeedback at the simulation rate, vehicle_monitor at the "
               "keyframes (2 Hz)",
    "maps": "maps/<map_token>.png drivable mask at 0.1 m/px (nuScenes MapMask); "
            "maps/driveworld/<location>.json vector map in the exported global frame",
    "global_offset": "exported global x, y = simulator global x, y + global_offset[location]",
}


def export_nuscenes(scenes: list[SceneRecord], out: Path, version: str = "v1.0-trainval",
                    overwrite: bool = False) -> Path:
    """Write ``scenes`` as a nuScenes root at ``out`` and return ``out``.

    The export is built in a temporary sibling directory and renamed into place, so ``out`` is either the
    complete dataset or untouched. Raises FileExistsError if ``out`` is a non-empty path and ``overwrite``
    is False, ValueError (naming scene, frame and field) if a record is invalid, e.g. a non-finite pose.
    """
    if not version or Path(version).name != version or version.startswith("."):
        raise ValueError(f"version {version!r} must be a plain directory name such as 'v1.0-trainval'")
    validate_scenes(scenes)
    out = Path(out)
    by_location: dict[str, list[SceneRecord]] = {}
    for scene in scenes:
        by_location.setdefault(scene.location, []).append(scene)
    rasters = {location: _location_raster(members) for location, members in by_location.items()}
    # max(0.0, ...) first, so an origin at exactly 0 gives an offset of 0.0, not -0.0.
    offsets = {location: (max(0.0, -x0), max(0.0, -y0)) for location, (_, (x0, y0)) in rasters.items()}
    shifted = [_shift_scene(scene, offsets[scene.location]) for scene in scenes]
    # Everything that can fail on content is computed before the first file is written.
    tables = build_tables(shifted)
    meta = _meta(shifted, version, offsets)
    with atomic_root(out, overwrite) as root:
        for location, (mask, (x0, y0)) in rasters.items():
            write_png(root / "maps" / f"{map_token(location)}.png",
                      _map_png(mask, x0 + offsets[location][0], y0 + offsets[location][1]))
        written: set[str] = set()
        for scene in shifted:
            if scene.location not in written:  # one vector map per location, from its first scene
                written.add(scene.location)
                write_json(root / "maps" / "driveworld" / f"{scene.location}.json",
                           _vector_map(scene, offsets[scene.location]))
        for name, records in tables.items():
            write_json(root / version / f"{name}.json", records)
        for scene in shifted:
            _write_sensor_data(root, scene)
            _write_occ3d(root, scene)
            _write_can_bus(root, scene)
        splits: dict[str, list[str]] = {"train": [], "val": []}
        for scene in scenes:
            splits.setdefault(scene.split, []).append(scene.name)
        write_json(root / "splits.json", splits)
        write_json(root / "driveworld_meta.json", meta)
    return out


# ----------------------------------------------------------------------------------------------------- maps
def _location_raster(scenes: list[SceneRecord]) -> tuple[np.ndarray, tuple[float, float]]:
    """A location's drivable mask (bool, row index along +y) and the global (x, y) of its pixel (0, 0) corner.

    Scenes of one location usually share one raster; if they carry different crops, they are pasted onto a
    common canvas. Without any raster the drivable polygons of the vector map are rasterised instead.
    """
    rasters = [(np.asarray(s.map_raster) > 0, s.map_origin) for s in scenes if s.map_raster is not None]
    if not rasters:
        return _rasterize(scenes[0].map_layers.drivable)
    x0 = min(float(origin[0]) for _, origin in rasters)
    y0 = min(float(origin[1]) for _, origin in rasters)
    placed = [(_pixels(origin[1] - y0), _pixels(origin[0] - x0), mask) for mask, origin in rasters]
    height = max(row + mask.shape[0] for row, _, mask in placed)
    width = max(col + mask.shape[1] for _, col, mask in placed)
    canvas = np.zeros((height, width), bool)
    for row, col, mask in placed:
        canvas[row:row + mask.shape[0], col:col + mask.shape[1]] |= mask
    return canvas, (x0, y0)


def _map_png(mask: np.ndarray, x0: float, y0: float) -> np.ndarray:
    """The devkit's map image: pixel (col, row) = (x / res, H - y / res) for exported global (x, y).

    ``mask`` (row index along +y) has its (0, 0) corner at exported (x0, y0) >= 0; the image is padded from
    the global origin to there, then flipped so that row 0 is at max y.
    """
    rows, cols = _pixels(y0), _pixels(x0)
    image = np.zeros((rows + mask.shape[0], cols + mask.shape[1]), dtype=np.uint8)
    image[rows:, cols:] = np.where(mask, 255, 0)
    return image[::-1]


def _pixels(metres: float) -> int:
    return int(round(float(metres) / MAP_RESOLUTION))


def _rasterize(polygons: list[np.ndarray]) -> tuple[np.ndarray, tuple[float, float]]:
    shapes = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in polygons if len(p) >= 3]
    if not shapes:
        return np.zeros((1, 1), bool), (0.0, 0.0)
    points = np.concatenate(shapes)
    x0, y0 = np.floor(points.min(axis=0))
    width, height = (np.ceil((points.max(axis=0) - (x0, y0)) / MAP_RESOLUTION) + 1).astype(int)
    image = Image.new("L", (int(width), int(height)), 0)
    draw = ImageDraw.Draw(image)
    for shape in shapes:  # PIL's (column, row) = ((x - x0) / res, (y - y0) / res): row index along +y
        draw.polygon([tuple(p) for p in ((shape - (x0, y0)) / MAP_RESOLUTION).tolist()], fill=1)
    return np.asarray(image) > 0, (float(x0), float(y0))


def _vector_map(scene: SceneRecord, offset: tuple[float, float]) -> dict:
    def pts(array: np.ndarray) -> list[list[float]]:
        return np.asarray(array, dtype=np.float64).reshape(-1, 2).tolist()

    layers = scene.map_layers
    return {
        "location": scene.location,
        "global_offset": list(offset),
        "drivable": [pts(p) for p in layers.drivable],
        "lanes": [{"centerline": pts(lane["centerline"]), "polygon": pts(lane["polygon"]),
                   "width": float(lane["width"])} for lane in layers.lanes],
        "dividers": [{"line": pts(d["line"]), "type": str(d["type"]), "dashed": bool(d["dashed"])}
                     for d in layers.dividers],
        "crossings": [pts(p) for p in layers.crossings],
        "sidewalks": [pts(p) for p in layers.sidewalks],
    }


def _shift_scene(scene: SceneRecord, offset: tuple[float, float]) -> SceneRecord:
    """The scene with every global position translated by ``offset`` (x, y); arrays are shared, not copied."""
    if offset == (0.0, 0.0):
        return scene
    d3 = np.array([offset[0], offset[1], 0.0])
    d2 = d3[:2]

    def moved(pose: np.ndarray) -> np.ndarray:
        pose = np.array(pose, dtype=np.float64)
        pose[:3, 3] += d3
        return pose

    frames = [replace(f, ego2global=moved(f.ego2global),
                      annotations=[replace(a, center=np.asarray(a.center, dtype=np.float64) + d3)
                                   for a in f.annotations])
              for f in scene.frames]
    can = [replace(c, pos=np.asarray(c.pos, dtype=np.float64) + d3) for c in scene.can]
    layers = scene.map_layers
    layers = MapLayers(
        drivable=[np.asarray(p, dtype=np.float64) + d2 for p in layers.drivable],
        lanes=[{**lane, "centerline": np.asarray(lane["centerline"], dtype=np.float64) + d2,
                "polygon": np.asarray(lane["polygon"], dtype=np.float64) + d2} for lane in layers.lanes],
        dividers=[{**d, "line": np.asarray(d["line"], dtype=np.float64) + d2} for d in layers.dividers],
        crossings=[np.asarray(p, dtype=np.float64) + d2 for p in layers.crossings],
        sidewalks=[np.asarray(p, dtype=np.float64) + d2 for p in layers.sidewalks],
    )
    origin = (scene.map_origin[0] + offset[0], scene.map_origin[1] + offset[1])
    return replace(scene, frames=frames, can=can, map_layers=layers, map_origin=origin)


# ------------------------------------------------------------------------------------------- sensors, labels
def _write_sensor_data(root: Path, scene: SceneRecord) -> None:
    for frame in scene.frames:
        for calib in scene.calibration:
            path = root / sample_data_filename(scene.name, calib, frame)
            if calib.modality == "camera":
                write_jpg(path, frame.images[calib.channel])
            else:
                write_lidar_bin(path, frame.lidar)


def _write_occ3d(root: Path, scene: SceneRecord) -> None:
    for i, frame in enumerate(scene.frames):
        folder = root / "gts" / scene.name / sample_token(scene.name, i)
        write_npz(folder / "labels.npz", {
            "semantics": np.asarray(frame.occ_semantics, dtype=np.uint8),
            "mask_lidar": np.asarray(frame.mask_lidar, dtype=np.uint8),
            "mask_camera": np.asarray(frame.mask_camera, dtype=np.uint8),
        })
        write_npz(folder / "flow.npz", {"flow": np.asarray(frame.flow, dtype=np.float16)})


def _floats(values: np.ndarray) -> list[float]:
    return [float(v) for v in np.asarray(values, dtype=np.float64).reshape(-1)]


def _write_can_bus(root: Path, scene: SceneRecord) -> None:
    """The three CAN messages the world simulates, in the expansion's ``<scene>_<message>.json`` files."""
    folder = root / "can_bus"
    write_json(folder / f"{scene.name}_pose.json", [
        {"utime": int(c.utime), "pos": _floats(c.pos), "orientation": _floats(c.orientation),
         "vel": _floats(c.vel), "accel": _floats(c.accel), "rotation_rate": _floats(c.rotation_rate)}
        for c in scene.can])
    write_json(folder / f"{scene.name}_steeranglefeedback.json",
               [{"utime": int(c.utime), "value": float(c.steering)} for c in scene.can])
    # vehicle_monitor is a 2 Hz message: publish the reading nearest each keyframe. Its steering reuses the
    # steeranglefeedback sign, in degrees; fields the world does not model (battery, brake, ...) are omitted.
    monitor: dict[int, dict] = {}
    for frame in scene.frames:
        c = nearest_can(scene, frame.timestamp_us)
        monitor[int(c.utime)] = {"utime": int(c.utime), "vehicle_speed": float(c.speed_kmh),
                                 "steering": float(np.degrees(c.steering)),
                                 "yaw_rate": float(np.degrees(c.rotation_rate[2]))}
    write_json(folder / f"{scene.name}_vehicle_monitor.json", [monitor[t] for t in sorted(monitor)])


def _meta(scenes: list[SceneRecord], version: str, offsets: dict[str, tuple[float, float]]) -> dict:
    return {
        "generator": "driveworld",
        "generator_version": __version__,
        "nuscenes_version": version,
        "layout": LAYOUT,
        "occ3d_classes": list(OCC3D_CLASSES),
        "global_offset": {location: list(offset) for location, offset in offsets.items()},
        "scenes": {
            s.name: {
                "split": s.split,
                "location": s.location,
                "log": log_name(s),
                "meta": to_jsonable(s.meta, f"scene {s.name} meta"),
                "sample_tokens": [sample_token(s.name, i) for i in range(len(s.frames))],
                # The expert's per-keyframe command (0 right, 1 left, 2 straight) and action (speed m/s,
                # steering rad): nuScenes has no table for them.
                "commands": [int(f.command) for f in s.frames],
                "actions": [_floats(f.action) for f in s.frames],
            }
            for s in scenes
        },
    }
