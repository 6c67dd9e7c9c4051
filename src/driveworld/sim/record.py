"""What the world produces per scene and keyframe: the contract between the simulator and the exporters.

All poses are 4x4 float64 transforms. Global frame: metres, z up. Ego frame: nuScenes convention (x forward,
y left, z up, origin on the ground under the rear axle). Boxes follow nuScenes: centre and rotation in the
global frame, size as (width, length, height), velocity (vx, vy) in the global frame in m/s.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class SensorCalib:
    """One sensor of the rig. sensor2ego: (4, 4); intrinsic: (3, 3) for cameras, None for the lidar.

    Camera axes are OpenCV's (x right, y down, z forward), as in nuScenes' calibrated_sensor table.
    """

    channel: str
    modality: str  # "camera" | "lidar"
    sensor2ego: np.ndarray
    intrinsic: np.ndarray | None = None
    width: int = 0
    height: int = 0


@dataclass
class Annotation:
    """One 3-D box at one keyframe (nuScenes sample_annotation semantics)."""

    instance: int  # world-wide agent id; the exporter turns it into an instance token
    category: str  # full nuScenes category name, e.g. "vehicle.car"
    center: np.ndarray  # (3,) global
    size_wlh: np.ndarray  # (3,) width, length, height
    yaw: float  # global heading (rad)
    velocity: np.ndarray  # (2,) global vx, vy (m/s)
    attribute: str  # nuScenes attribute name, e.g. "vehicle.moving"; "" for none
    num_lidar_pts: int
    visibility: int  # nuScenes visibility level 1..4 (0-40 %, 40-60 %, 60-80 %, 80-100 % visible)


@dataclass
class CanSample:
    """One CAN-bus reading (nuScenes can_bus semantics). vel / accel / rotation_rate are in the ego frame."""

    utime: int
    pos: np.ndarray  # (3,) global
    orientation: np.ndarray  # (4,) w, x, y, z
    vel: np.ndarray  # (3,) m/s, ego frame
    accel: np.ndarray  # (3,) m/s^2, ego frame
    rotation_rate: np.ndarray  # (3,) rad/s, ego frame
    steering: float  # steering-wheel angle (rad), the steeranglefeedback value
    speed_kmh: float  # vehicle_monitor.vehicle_speed


@dataclass
class FrameRecord:
    """Everything known at one keyframe (2 Hz).

    images: channel -> (H, W, 3) uint8 RGB. lidar: (P, 5) float32 [x, y, z, intensity, ring] in the lidar frame.
    occ_semantics: (200, 200, 16) uint8 Occ3D labels indexed [x, y, z] in the ego frame; mask_lidar,
    mask_camera: same shape, uint8 0/1. flow: (200, 200, 16, 2) float16 per-voxel velocity (vx, vy) of moving
    objects in the ego frame's axes (m/s), zero elsewhere.
    action: (speed m/s, steering rad) of the expert at this keyframe; command: 0 right, 1 left, 2 straight
    (the UniAD / nuScenes-planning convention).
    """

    timestamp_us: int
    ego2global: np.ndarray
    images: dict[str, np.ndarray]
    lidar: np.ndarray
    annotations: list[Annotation]
    occ_semantics: np.ndarray
    mask_lidar: np.ndarray
    mask_camera: np.ndarray
    flow: np.ndarray
    action: np.ndarray
    command: int
    depth: dict[str, np.ndarray] = field(default_factory=dict)  # channel -> (H, W) float32 z-depth, 0 = sky
    semantic: dict[str, np.ndarray] = field(default_factory=dict)  # channel -> (H, W) uint8 Occ3D id, 255 sky
    # Labels on OpenScene's grid ([-50, 50]^2 x [-4, 4] m, 0.5 m -> (200, 200, 16)), still in Occ3D class ids
    # (the OpenScene exporter converts classes): "semantics" (200, 200, 16) uint8, "flow" (200, 200, 16, 2).
    openscene: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass
class MapLayers:
    """A town's vector map in the global frame (the embedded world's map-expansion equivalent).

    drivable: list of (K, 2) polygons; lanes: list of dicts {"centerline": (K, 2), "polygon": (K, 2),
    "width": float}; dividers: list of dicts {"line": (K, 2), "type": "road_divider" | "lane_divider",
    "dashed": bool}; crossings: list of (K, 2) polygons; sidewalks: list of (K, 2) polygons.
    """

    drivable: list[np.ndarray]
    lanes: list[dict]
    dividers: list[dict]
    crossings: list[np.ndarray]
    sidewalks: list[np.ndarray]


@dataclass
class SceneRecord:
    """One scene: a continuous drive in one town, keyframes at 2 Hz, CAN bus at the simulation rate."""

    name: str  # e.g. "scene-0001"
    description: str
    location: str  # town name; one map per location
    split: str  # "train" | "val"
    calibration: list[SensorCalib]
    frames: list[FrameRecord]
    can: list[CanSample]
    map_layers: MapLayers
    map_raster: np.ndarray | None = None  # (H, W) uint8 drivable-area mask at 0.1 m, nuScenes map png
    map_origin: tuple[float, float] = (0.0, 0.0)  # global (x, y) of the raster's pixel (0, 0) corner
    date: str = "2026-01-01"
    meta: dict = field(default_factory=dict)
