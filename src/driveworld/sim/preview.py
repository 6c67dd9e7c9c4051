"""A quick look at a generated keyframe: the six cameras (nuScenes layout) beside the BEV occupancy."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from PIL import Image

from driveworld.classes import FREE, OCC3D_COLORS
from driveworld.files import atomic_write
from driveworld.sim.record import FrameRecord


def bev_occupancy_image(semantics: np.ndarray, scale: int = 2) -> np.ndarray:
    """(X, Y, Z) Occ3D labels -> (Y*scale, X*scale, 3) uint8 top view, colour of the highest occupied voxel.

    Image up is ego +x (forward), image left is ego +y (left), as in Occ3D visualisations.
    """
    occupied = semantics != FREE
    z_top = np.where(occupied.any(2), occupied.shape[2] - 1 - np.argmax(occupied[:, :, ::-1], axis=2), -1)
    top = np.take_along_axis(semantics, np.clip(z_top, 0, None)[..., None], axis=2)[..., 0]
    colors = np.array(OCC3D_COLORS, np.uint8)[top]
    colors[z_top < 0] = 0
    # Rows: x descending (forward up); columns: y descending (ego-left on the image's left).
    img = np.ascontiguousarray(colors[::-1, ::-1])
    return np.repeat(np.repeat(img, scale, 0), scale, 1)


def preview_image(frame: FrameRecord) -> np.ndarray:
    """(H, W, 3) uint8: cameras as nuScenes shows them (front row FL F FR, back row BL B BR) + BEV."""
    order = [["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"], ["CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"]]
    rows = [np.concatenate([frame.images[c] if i == 0 else frame.images[c][:, ::-1] for c in row], axis=1)
            for i, row in enumerate(order)]
    cams = np.concatenate(rows, axis=0)
    bev = bev_occupancy_image(frame.occ_semantics, scale=1)
    h = cams.shape[0]
    bev = np.asarray(Image.fromarray(bev).resize((h, h), Image.NEAREST))
    return np.concatenate([cams, bev], axis=1)


def save_preview(frame: FrameRecord, path: Path) -> Path:
    """Write the preview PNG of ``frame`` to ``path`` atomically (``files.atomic_write``)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    Image.fromarray(preview_image(frame)).save(buffer, format="PNG")
    return atomic_write(path, buffer.getvalue())

