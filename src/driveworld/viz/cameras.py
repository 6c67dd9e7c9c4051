"""Camera overlays: 3D boxes (ground truth vs detections) projected into the six cameras, and the camera grid.

Boxes are ego-frame rows (x, y, z, w, l, h, yaw, vx, vy) as in ``keys.BOXES``: (x, y, z) is the box centre,
w spans the box's lateral axis, l its heading axis. Cameras use OpenCV axes (x right, y down, z forward) and
``cam2ego`` (4, 4) transforms, as in ``keys.CAM2EGO``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from PIL import Image, ImageDraw

from driveworld.classes import CAMERAS
from driveworld.keys import IMAGE_MEAN, IMAGE_STD
from driveworld.viz.canvas import put_text

GT_COLOR = (0, 255, 0)
PRED_COLOR = (255, 0, 0)
NEAR = 0.1  # metres: edges are clipped to the half-space this far in front of the camera

# nuScenes ``Box.corners()`` order, as signs of the half extents along the box's (x: l, y: w, z: h) axes:
# corners 0-3 are the front face (two top, then two bottom), 4-7 the back face in the same order.
_CORNER_SIGNS = np.array([[1, 1, 1], [1, -1, 1], [1, -1, -1], [1, 1, -1],
                          [-1, 1, 1], [-1, -1, 1], [-1, -1, -1], [-1, 1, -1]], np.float64)
_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]])


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """(M, >=7) ego boxes (x, y, z, w, l, h, yaw, ...) -> (M, 8, 3) corners in the ego frame, nuScenes order."""
    boxes = np.atleast_2d(np.asarray(boxes, np.float64))
    half = boxes[:, [4, 3, 5]] / 2  # (l, w, h): extents along the box's x, y, z
    local = _CORNER_SIGNS[None] * half[:, None]
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    rot = np.stack([np.stack([c, -s, np.zeros_like(c)], -1), np.stack([s, c, np.zeros_like(c)], -1),
                    np.tile([0.0, 0.0, 1.0], (len(boxes), 1))], 1)
    return np.einsum("mij,mkj->mki", rot, local) + boxes[:, None, :3]


def _box_segments(boxes: np.ndarray) -> np.ndarray:
    """(M, 9) -> (M * 13, 2, 3) ego-frame segments: 12 edges plus a heading tick from the bottom centre."""
    corners = box_corners(boxes)
    edges = corners[:, _EDGES]
    bottom = corners[:, [2, 3, 6, 7]].mean(1)
    front = corners[:, [2, 3]].mean(1)
    heading = np.stack([bottom, front], 1)[:, None]
    return np.concatenate([edges, heading], 1).reshape(-1, 2, 3)


def _clip_near(cam_pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(S, 2, 3) camera-frame segments -> the part with z >= NEAR of each, and which segments keep any."""
    z0, z1 = cam_pts[:, 0, 2], cam_pts[:, 1, 2]
    keep = (z0 >= NEAR) | (z1 >= NEAR)
    t = np.clip((NEAR - z0) / np.where(z1 != z0, z1 - z0, 1.0), 0.0, 1.0)[:, None]
    crossing = cam_pts[:, 0] + t * (cam_pts[:, 1] - cam_pts[:, 0])
    a = np.where((z0 < NEAR)[:, None], crossing, cam_pts[:, 0])
    b = np.where((z1 < NEAR)[:, None], crossing, cam_pts[:, 1])
    return np.stack([a, b], 1), keep


def _clip_to_rect(seg: np.ndarray, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """Liang-Barsky: (S, 2, 2) pixel segments -> their parts inside [0, w] x [0, h], and which are non-empty.

    Projections of points just past the near plane can be millions of pixels away; clipping keeps the drawing
    exact and cheap.
    """
    p0, d = seg[:, 0], seg[:, 1] - seg[:, 0]
    t0, t1 = np.zeros(len(seg)), np.ones(len(seg))
    for axis, hi in ((0, w), (1, h)):
        for p, q in ((-d[:, axis], p0[:, axis]), (d[:, axis], hi - p0[:, axis])):
            with np.errstate(divide="ignore", invalid="ignore"):
                r = q / p
            parallel_out = (p == 0) & (q < 0)
            t0 = np.where(p < 0, np.maximum(t0, r), t0)
            t1 = np.where(p > 0, np.minimum(t1, r), t1)
            t1 = np.where(parallel_out, -1.0, t1)
    keep = t0 <= t1
    return np.stack([p0 + t0[:, None] * d, p0 + t1[:, None] * d], 1), keep


def project_segments(segments: np.ndarray, intrinsic: np.ndarray, cam2ego: np.ndarray,
                     image_hw: tuple[int, int]) -> np.ndarray:
    """(S, 2, 3) ego-frame segments -> (S', 2, 2) pixel segments (u, v) of their visible parts in one camera."""
    ego2cam = np.linalg.inv(np.asarray(cam2ego, np.float64))
    cam = segments @ ego2cam[:3, :3].T + ego2cam[:3, 3]
    cam, front = _clip_near(cam)
    uvw = cam[front] @ np.asarray(intrinsic, np.float64).T
    pix, inside = _clip_to_rect(uvw[..., :2] / uvw[..., 2:], image_hw[1], image_hw[0])
    return pix[inside]


def draw_boxes_on_images(images: np.ndarray, intrinsics: np.ndarray, cam2ego: np.ndarray,
                         gt_boxes: np.ndarray | None = None, pred_boxes: np.ndarray | None = None,
                         width: int = 2, gt_color: tuple[int, int, int] = GT_COLOR,
                         pred_color: tuple[int, int, int] = PRED_COLOR) -> np.ndarray:
    """Draw GT (green) and predicted (red) boxes into every camera image.

    Args:
        images: (N, H, W, 3) uint8 camera images.
        intrinsics: (N, 3, 3) for the images as given.
        cam2ego: (N, 4, 4) OpenCV camera -> ego transforms.
        gt_boxes, pred_boxes: (M, 9) / (K, 9) ego-frame boxes (x, y, z, w, l, h, yaw, vx, vy); padding rows must
            be removed by the caller (e.g. with ``keys.BOX_COUNT``).
        width: line width in pixels.
    Returns (N, H, W, 3) uint8 copies; predictions are drawn over ground truth. Each box shows its 12 edges
    plus a tick from the bottom centre to the front face, so heading errors are visible.
    """
    images = np.asarray(images)
    h, w = images.shape[1:3]
    sets = [(b, c) for b, c in ((gt_boxes, gt_color), (pred_boxes, pred_color)) if b is not None and len(b)]
    segments = [(_box_segments(np.asarray(b)), c) for b, c in sets]
    out = np.empty_like(images)
    for n in range(len(images)):
        pil = Image.fromarray(images[n])
        draw = ImageDraw.Draw(pil)
        for seg, color in segments:
            for (u0, v0), (u1, v1) in project_segments(seg, intrinsics[n], cam2ego[n], (h, w)):
                draw.line((u0, v0, u1, v1), fill=color, width=width)
        out[n] = np.asarray(pil)
    return out


# nuScenes devkit layout: the back row is mirrored so that, like a rear-view mirror, its left side is the
# ego's left and the six views read as one panorama around the car.
GRID_LAYOUT = (("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"), ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"))


def camera_grid(images: np.ndarray, channels: Sequence[str] = CAMERAS, labels: bool = True) -> np.ndarray:
    """(6, H, W, 3) images in ``channels`` order -> (2H, 3W, 3): FL F FR over BL B BR, back row mirrored."""
    if len(images) != len(channels):
        raise ValueError(f"{len(images)} images for {len(channels)} channels")
    by_name = dict(zip(channels, images, strict=True))
    rows = []
    for r, row in enumerate(GRID_LAYOUT):
        tiles = []
        for ch in row:
            tile = np.ascontiguousarray(by_name[ch] if r == 0 else by_name[ch][:, ::-1])
            tiles.append(put_text(tile, ch, (4, 3), size=11, color=(255, 255, 255), box=(0, 0, 0)) if labels
                         else tile)
        rows.append(np.concatenate(tiles, axis=1))
    return np.concatenate(rows, axis=0)


def denormalize_images(images: np.ndarray) -> np.ndarray:
    """(N, 3, H, W) float images normalised with ``keys.IMAGE_MEAN`` / ``IMAGE_STD`` -> (N, H, W, 3) uint8."""
    arr = np.asarray(images, np.float32)
    arr = arr * np.array(IMAGE_STD, np.float32)[:, None, None] + np.array(IMAGE_MEAN, np.float32)[:, None, None]
    return np.clip(np.round(arr * 255.0), 0, 255).astype(np.uint8).transpose(0, 2, 3, 1)
