"""Batch keys: the Clip contract between the data pipeline, the world model and the downstream heads.

A clip covers T observed keyframes followed by L future keyframes (paper Sec. 4.1: T = 4, L = 4, 2 Hz).
Images exist only for the T observed frames: the world model must imagine the future without them.
Shapes below are for one clip; the collate function adds a leading batch dimension B.
"""

from __future__ import annotations

# --- observed frames only (T) ---
IMAGES = "images"  # (T, N_cam, 3, H, W) float32, normalised with IMAGE_MEAN / IMAGE_STD
INTRINSICS = "intrinsics"  # (T, N_cam, 3, 3) float32, for the images as returned (after augmentation)
CAM2EGO = "cam2ego"  # (T, N_cam, 4, 4) float32, OpenCV camera axes -> ego frame
MAP = "map"  # (T, N_map, Y, X) uint8 BEV map rasters (MAP_LAYERS) in each frame's ego frame
# A frozen encoder's BEV features of every observed frame, cached once per clip by the frozen-encoder probe
# (``experiment.probe``); the downstream model reads them in place of encoding IMAGES, which is then an empty
# (T, 0) placeholder that keeps the frame count.
BEV = "bev"  # (T, C, Y, X) float32

# --- all frames (T + L) ---
EGO2GLOBAL = "ego2global"  # (T+L, 4, 4) float64
TIMESTAMPS = "timestamps"  # (T+L,) int64 microseconds
ACTIONS = "actions"  # (T+L, 2) float32: speed (m/s), steering (rad)
OCC = "occupancy"  # (T+L, X, Y, Z) int64 Occ3D class ids (17 = free)
OCC_MASK_CAMERA = "mask_camera"  # (T+L, X, Y, Z) bool
OCC_MASK_LIDAR = "mask_lidar"  # (T+L, X, Y, Z) bool
FLOW = "flow"  # (T+L, X, Y, Z, 2) float32 (vx, vy) m/s in ego axes; present only where labels exist
HAS_FLOW = "has_flow"  # () bool
COMMAND = "command"  # (T+L,) int64: 0 right, 1 left, 2 straight

# --- boxes per frame, padded to MAX_BOXES ---
BOXES = "boxes"  # (T+L, M, 9) float32 in each frame's ego frame: x, y, z, w, l, h, yaw, vx, vy
BOX_LABELS = "box_labels"  # (T+L, M) int64 index into NUSC_DETECTION_CLASSES, -1 padding
BOX_IDS = "box_ids"  # (T+L, M) int64 track id, stable across the clip, -1 padding
BOX_COUNT = "box_count"  # (T+L,) int64 number of valid boxes
BOX_NUM_PTS = "box_num_pts"  # (T+L, M) int64 lidar + radar points inside each GT box, -1 unknown (the devkit's filter)
BOX_ATTRIBUTES = "box_attributes"  # (T+L, M) int64 index into the index's attribute_names, -1 none or padding

# --- planning / prediction targets, for the last observed frame ---
EGO_FUTURE = "ego_future"  # (6, 2) float32 ego waypoints (x, y) in the current ego frame, 0.5 s apart
EGO_FUTURE_MASK = "ego_future_mask"  # (6,) bool
AGENT_FUTURE = "agent_future"  # (M, 6, 2) float32 futures of the current boxes in the current ego frame
AGENT_FUTURE_MASK = "agent_future_mask"  # (M, 6) bool

SCENE = "scene"  # str scene name (not collated into a tensor)
SAMPLE_TOKENS = "sample_tokens"  # list[str] of T+L sample tokens

IMAGE_MEAN = (0.485, 0.456, 0.406)
IMAGE_STD = (0.229, 0.224, 0.225)
MAP_LAYERS = ("drivable", "lane", "divider", "crossing")
