"""Image transforms that keep the camera model consistent: every geometric step updates the intrinsics.

Pixel convention: continuous coordinates, pixel (i, j) covers [i, i + 1) x [j, j + 1), so its centre is at
(i + 0.5, j + 0.5) and a point at u projects to pixel floor(u). With this convention

* resize by (sx, sy): K' = diag(sx, sy, 1) K (u' = sx u exactly, pixel edges map onto pixel edges);
* crop at (left, top): cx' = cx - left, cy' = cy - top;
* horizontal flip of a width-W image: u' = W - u. Only the image is flipped, the 3-D scene stays as it is
  (BEVDet flips the scene as well; the world model's targets are in the ego frame, so they must not move).
  With u = fx x / z + cx, the flipped pixel is u' = fx (-x) / z + (W - cx): keep fx > 0, set cx' = W - cx and
  mirror the camera's x axis, cam2ego' = cam2ego @ diag(-1, 1, 1, 1). Projecting any ego point with
  (K', cam2ego') lands exactly on the mirrored pixel, and lifting pixels with inv(K') and cam2ego' (LSS) gives
  the right ego points. cam2ego' is orthogonal with det -1 (a reflection): invert it by transpose or
  ``inverse``, never convert it to a quaternion.

Colour jitter changes only the pixel values. All randomness comes from a ``numpy.random.Generator`` the
caller seeds, so augmentation is reproducible per clip whatever the number of loader workers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from PIL import Image

from driveworld import keys

MIRROR_X = np.diag([-1.0, 1.0, 1.0, 1.0])
_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)  # ITU-R 601 grey
_MEAN = np.array(keys.IMAGE_MEAN, dtype=np.float32)[:, None, None]
_STD = np.array(keys.IMAGE_STD, dtype=np.float32)[:, None, None]


def resize(image: Image.Image, intrinsic: np.ndarray, size_wh: tuple[int, int]) -> tuple[Image.Image, np.ndarray]:
    """Resize to ``size_wh`` (width, height); intrinsic (3, 3) scaled per axis."""
    w, h = image.size
    new_w, new_h = size_wh
    k = np.diag([new_w / w, new_h / h, 1.0]) @ intrinsic
    if (new_w, new_h) == (w, h):
        return image, k
    return image.resize((new_w, new_h), Image.BILINEAR), k


def crop(image: Image.Image, intrinsic: np.ndarray, left: int, top: int, width: int, height: int
         ) -> tuple[Image.Image, np.ndarray]:
    """Crop the box [left, left + width) x [top, top + height); outside the image is filled black."""
    k = np.array(intrinsic, dtype=np.float64)
    k[0, 2] -= left
    k[1, 2] -= top
    if (left, top, width, height) == (0, 0, *image.size):
        return image, k
    return image.crop((left, top, left + width, top + height)), k


def hflip(image: Image.Image, intrinsic: np.ndarray, cam2ego: np.ndarray
          ) -> tuple[Image.Image, np.ndarray, np.ndarray]:
    """Mirror the image left-right; returns (image, K', cam2ego') that project ego points onto it (module doc)."""
    k = np.array(intrinsic, dtype=np.float64)
    k[0, 2] = image.size[0] - k[0, 2]
    return image.transpose(Image.FLIP_LEFT_RIGHT), k, np.asarray(cam2ego, dtype=np.float64) @ MIRROR_X


def color_jitter(image: np.ndarray, rng: np.random.Generator, brightness: float = 0.2, contrast: float = 0.2,
                 saturation: float = 0.2) -> np.ndarray:
    """(H, W, 3) float in [0, 1] -> jittered copy in [0, 1]; factors uniform in [1 - s, 1 + s], random order.

    The copy is stored channel-first (the result is a (H, W, 3) view of a (3, H, W) array): the per-pixel grey
    then broadcasts over contiguous planes, several times faster than over the last axis of size 3."""
    factors = rng.uniform(1 - np.array([brightness, contrast, saturation]), 1 + np.array([brightness, contrast,
                                                                                          saturation]))
    planes = np.array(np.asarray(image).transpose(2, 0, 1), dtype=np.float32, order="C")  # (3, H, W), the one copy
    out = planes.transpose(1, 2, 0)
    for op in rng.permutation(3):
        if op == 0:
            planes *= factors[0]
        else:  # contrast blends towards the mean grey level, saturation towards each pixel's grey
            grey = out @ _LUMA  # (H, W)
            grey = grey.mean() if op == 1 else grey
            planes -= grey
            planes *= factors[op]
            planes += grey
        np.clip(planes, 0.0, 1.0, out=planes)
    return out


@dataclass(frozen=True)
class ImageAug:
    """One camera's augmentation: resize by ``scale`` on top of the fit, crop offsets (px), flip, jitter."""

    scale: float = 1.0
    crop_x: float = 0.5  # horizontal crop position in [0, 1] of the slack (0.5 = centred)
    crop_y: float = 1.0  # vertical crop position in [0, 1] of the slack (1 = keep the bottom: the road)
    flip: bool = False
    jitter_seed: int | None = None

    @classmethod
    def sample(cls, rng: np.random.Generator, scale_range: tuple[float, float] = (0.94, 1.11),
               flip_prob: float = 0.5) -> ImageAug:
        return cls(scale=float(rng.uniform(*scale_range)), crop_x=float(rng.uniform()),
                   crop_y=float(rng.uniform(0.8, 1.0)), flip=bool(rng.uniform() < flip_prob),
                   jitter_seed=int(rng.integers(2**31)))


def apply(image: Image.Image, intrinsic: np.ndarray, cam2ego: np.ndarray, out_hw: tuple[int, int],
          aug: ImageAug = ImageAug()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fit ``image`` to ``out_hw``: resize to cover it (times ``aug.scale``), crop, maybe flip, maybe jitter.

    Returns the (H, W, 3) float32 image in [0, 1] (a view of a channel-first array), intrinsic (3, 3) and
    cam2ego (4, 4) float64 for it. Without augmentation an image of the right aspect ratio is only resized;
    otherwise the crop keeps the bottom of the image (the road), as BEVDet-style loaders do.
    """
    out_h, out_w = out_hw
    w, h = image.size
    fit = max(out_w / w, out_h / h) * aug.scale
    new_w, new_h = max(out_w, int(round(w * fit))), max(out_h, int(round(h * fit)))
    image, k = resize(image, intrinsic, (new_w, new_h))
    left, top = int(round((new_w - out_w) * aug.crop_x)), int(round((new_h - out_h) * aug.crop_y))
    image, k = crop(image, k, left, top, out_w, out_h)
    cam2ego = np.asarray(cam2ego, dtype=np.float64)
    if aug.flip:
        image, k, cam2ego = hflip(image, k, cam2ego)
    rgb = np.asarray(image if image.mode == "RGB" else image.convert("RGB"))  # (H, W, 3) uint8
    planes = np.array(rgb.transpose(2, 0, 1), dtype=np.float32, order="C")  # stored (3, H, W), as the network reads
    planes /= 255.0
    pixels = planes.transpose(1, 2, 0)
    if aug.jitter_seed is not None:
        pixels = color_jitter(pixels, np.random.default_rng(aug.jitter_seed))
    return pixels, k, cam2ego


def normalise(pixels: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) float image in [0, 1] (``apply``'s) -> (3, H, W) float32 ``(pixel - IMAGE_MEAN) / IMAGE_STD``,
    written into ``out`` (a (3, H, W) float32 slot, e.g. of a clip's image array) where given."""
    chw = pixels.transpose(2, 0, 1)
    if out is None:
        out = np.empty(chw.shape, dtype=np.float32)
    np.subtract(chw, _MEAN, out=out)
    return np.divide(out, _STD, out=out)
