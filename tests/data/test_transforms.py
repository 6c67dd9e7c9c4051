"""Image transforms keep projection consistent: a 3-D point lands on the same image content afterwards."""

from __future__ import annotations

import numpy as np
from PIL import Image

from driveworld.data.transforms import ImageAug, apply, color_jitter, crop, hflip, resize

K = np.array([[100.0, 0.0, 41.0], [0.0, 100.0, 23.0], [0.0, 0.0, 1.0]])
CAM2EGO = np.array([[0.0, 0.0, 1.0, 1.5], [-1.0, 0.0, 0.0, 0.1], [0.0, -1.0, 0.0, 1.6], [0.0, 0.0, 0.0, 1.0]])
POINTS = np.array([[10.0, 1.0, 1.0], [8.0, -2.0, 2.5], [20.0, 3.0, 0.5]])  # ego frame, in front of the camera


def project(points: np.ndarray, k: np.ndarray, cam2ego: np.ndarray) -> np.ndarray:
    cam = (np.c_[points, np.ones(len(points))] @ np.linalg.inv(cam2ego).T)[:, :3]
    uv = cam @ k.T
    return uv[:, :2] / uv[:, 2:]


def image(width: int = 80, height: int = 48) -> Image.Image:
    rng = np.random.default_rng(0)
    return Image.fromarray(rng.integers(0, 256, (height, width, 3), dtype=np.uint8))


def test_resize_and_crop_move_projections_with_the_pixels():
    uv = project(POINTS, K, CAM2EGO)
    small, k = resize(image(), K, (40, 24))
    assert small.size == (40, 24) and np.allclose(project(POINTS, k, CAM2EGO), uv / 2)
    cropped, k = crop(image(), K, 5, 7, 60, 30)
    assert cropped.size == (60, 30) and np.allclose(project(POINTS, k, CAM2EGO), uv - [5, 7])
    assert np.array_equal(np.asarray(cropped)[0, 0], np.asarray(image())[7, 5])


def test_flip_lands_projected_points_on_the_mirrored_pixel():
    img = image()
    flipped, k, cam2ego = hflip(img, K, CAM2EGO)
    uv, uv_flip = project(POINTS, K, CAM2EGO), project(POINTS, k, cam2ego)
    assert np.allclose(uv_flip[:, 0], img.size[0] - uv[:, 0]) and np.allclose(uv_flip[:, 1], uv[:, 1])
    assert k[0, 0] > 0 and np.isclose(np.linalg.det(cam2ego[:3, :3]), -1.0)  # focal kept, axis mirrored
    src, dst = np.asarray(img), np.asarray(flipped)
    for (u, v), (uf, vf) in zip(uv, uv_flip, strict=True):  # the same content under the projected point
        if 0 <= u < img.size[0] and 0 <= v < img.size[1]:
            assert np.array_equal(dst[int(vf), int(uf)], src[int(v), int(u)])
    # Lifting a pixel with inv(K') and cam2ego' gives back the ego point (what LSS does).
    depth = (np.c_[POINTS, np.ones(3)] @ np.linalg.inv(cam2ego).T)[:, 2]
    rays = np.c_[uv_flip, np.ones(3)] @ np.linalg.inv(k).T * depth[:, None]
    assert np.allclose((np.c_[rays, np.ones(3)] @ cam2ego.T)[:, :3], POINTS)


def test_apply_composes_resize_crop_flip_consistently_and_is_seeded():
    aug = ImageAug.sample(np.random.default_rng(3), flip_prob=1.0)
    assert aug == ImageAug.sample(np.random.default_rng(3), flip_prob=1.0)
    pixels, k, cam2ego = apply(image(), K, CAM2EGO, (32, 56), aug)
    assert pixels.shape == (32, 56, 3) and pixels.dtype == np.float32 and 0 <= pixels.min() <= pixels.max() <= 1
    # Without jitter, on an image that encodes its own coordinates (red = u / W, green = v / H), the augmented
    # image shows at each projected point the original coordinates of that point.
    u, v = np.meshgrid((np.arange(80) + 0.5) / 80, (np.arange(48) + 0.5) / 48)
    ramp = Image.fromarray((np.stack([u, v, np.zeros_like(u)], axis=-1) * 255).round().astype(np.uint8))
    plain, k, cam2ego = apply(ramp, K, CAM2EGO, (32, 56), ImageAug(aug.scale, aug.crop_x, aug.crop_y, True))
    seen = 0
    for (u0, v0), (ua, va) in zip(project(POINTS, K, CAM2EGO), project(POINTS, k, cam2ego), strict=True):
        if 0 <= ua < 56 and 0 <= va < 32:
            assert np.allclose(plain[int(va), int(ua), :2], [u0 / 80, v0 / 48], atol=2 / 48)
            seen += 1
    assert seen >= 2
    src = np.asarray(image(), dtype=np.float32) / 255
    jittered = color_jitter(src, np.random.default_rng(1))
    assert np.array_equal(jittered, color_jitter(src, np.random.default_rng(1))) and not np.allclose(jittered, src)


def test_color_jitter_is_the_textbook_blend_in_float32_and_leaves_its_input():
    # Reference in float64, drawing the same factors and order: brightness scales, contrast blends with the
    # mean grey, saturation with each pixel's grey (ITU-R 601 weights), clipped to [0, 1] after every step.
    src = np.asarray(image(), dtype=np.float32) / 255
    before = src.copy()
    for seed in range(6):
        rng = np.random.default_rng(seed)
        factors = rng.uniform([0.8, 0.8, 0.8], [1.2, 1.2, 1.2])
        ref = src.astype(np.float64)
        for op in rng.permutation(3):
            grey = ref @ np.array([0.299, 0.587, 0.114])
            if op == 0:
                ref = ref * factors[0]
            else:
                g = grey.mean() if op == 1 else grey[..., None]
                ref = (ref - g) * factors[op] + g
            ref = np.clip(ref, 0.0, 1.0)
        out = color_jitter(src, np.random.default_rng(seed))
        assert out.shape == src.shape and out.dtype == np.float32
        assert np.abs(out - ref).max() < 1e-5, seed
    assert np.array_equal(src, before)
