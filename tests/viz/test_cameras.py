"""Box overlays project onto the right pixels; the camera grid follows the nuScenes layout."""

from __future__ import annotations

import numpy as np
import pytest

from driveworld.classes import CAMERAS
from driveworld.keys import IMAGE_MEAN, IMAGE_STD
from driveworld.sim.rig import build_rig
from driveworld.viz.cameras import (
    GT_COLOR,
    PRED_COLOR,
    box_corners,
    camera_grid,
    denormalize_images,
    draw_boxes_on_images,
)

H, W = 90, 160


@pytest.fixture(scope="module")
def rig() -> tuple[np.ndarray, np.ndarray]:
    cams = [c for c in build_rig(W, H) if c.modality == "camera"]
    assert [c.channel for c in cams] == list(CAMERAS)
    return np.stack([c.intrinsic for c in cams]), np.stack([c.sensor2ego for c in cams])


def project(point: np.ndarray, intrinsic: np.ndarray, cam2ego: np.ndarray) -> np.ndarray:
    cam = np.linalg.inv(cam2ego) @ np.append(point, 1.0)
    uvw = intrinsic @ cam[:3]
    return uvw[:2] / uvw[2]


def colour_near(image: np.ndarray, color, uv: np.ndarray, radius: int) -> int:
    u, v = np.round(uv).astype(int)
    win = image[max(v - radius, 0): v + radius, max(u - radius, 0): u + radius]
    return int((win == np.array(color, np.uint8)).all(-1).sum())


@pytest.mark.parametrize(("which", "color"), [("gt", GT_COLOR), ("pred", PRED_COLOR)])
def test_box_ahead_of_cam_front_is_drawn_around_its_centre(rig, which, color) -> None:
    intrinsics, cam2ego = rig
    images = np.zeros((6, H, W, 3), np.uint8)
    box = np.array([[12.0, 0.0, 0.8, 1.9, 4.5, 1.6, 0.3, 0.0, 0.0]])
    out = draw_boxes_on_images(images, intrinsics, cam2ego, **{f"{which}_boxes": box})
    assert out.shape == images.shape and out.dtype == np.uint8
    centre = project(box[0, :3], intrinsics[0], cam2ego[0])
    assert 0 <= centre[0] < W and 0 <= centre[1] < H
    assert colour_near(out[0], color, centre, radius=25) > 10
    assert not out[CAMERAS.index("CAM_BACK")].any()  # behind the back camera: nothing drawn
    assert not images.any()  # inputs are not modified


def test_box_straddling_the_camera_is_clipped_not_wrapped(rig) -> None:
    intrinsics, cam2ego = rig
    images = np.zeros((6, H, W, 3), np.uint8)
    box = np.array([[1.7, 0.0, 1.0, 2.0, 6.0, 2.0, 0.0, 0.0, 0.0]])  # contains CAM_FRONT's optical centre
    out = draw_boxes_on_images(images, intrinsics, cam2ego, gt_boxes=box, pred_boxes=np.zeros((0, 9)))
    assert out[0].any()
    assert not (out == np.array(PRED_COLOR, np.uint8)).all(-1).any()


def test_box_corners_match_the_nuscenes_devkit() -> None:
    data_classes = pytest.importorskip("nuscenes.utils.data_classes")
    pyquaternion = pytest.importorskip("pyquaternion")
    box = np.array([3.0, -2.0, 1.0, 1.8, 4.2, 1.5, 0.7, 0.0, 0.0])
    ref = data_classes.Box(box[:3], box[3:6], pyquaternion.Quaternion(axis=[0, 0, 1], angle=box[6]))
    np.testing.assert_allclose(box_corners(box[None])[0], ref.corners().T, atol=1e-9)


def test_camera_grid_layout_mirrors_the_back_row() -> None:
    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (6, H, W, 3), dtype=np.uint8)
    grid = camera_grid(images, labels=False)
    assert grid.shape == (2 * H, 3 * W, 3)
    tile = {name: images[i] for i, name in enumerate(CAMERAS)}
    np.testing.assert_array_equal(grid[:H, W: 2 * W], tile["CAM_FRONT"])
    np.testing.assert_array_equal(grid[:H, :W], tile["CAM_FRONT_LEFT"])
    np.testing.assert_array_equal(grid[H:, :W], tile["CAM_BACK_LEFT"][:, ::-1])
    np.testing.assert_array_equal(grid[H:, 2 * W:], tile["CAM_BACK_RIGHT"][:, ::-1])
    assert camera_grid(images).shape == grid.shape


def test_denormalize_inverts_the_image_normalisation() -> None:
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (2, H, W, 3)).astype(np.uint8)
    mean, std = np.array(IMAGE_MEAN)[:, None, None], np.array(IMAGE_STD)[:, None, None]
    normalised = (rgb.transpose(0, 3, 1, 2) / 255.0 - mean) / std
    np.testing.assert_array_equal(denormalize_images(normalised), rgb)
