"""BEV feature maps as images, and the task-prompt comparison (supplementary Fig. "task").

The paper visualises BEV feature maps without a prompt and with each task prompt: the 4D pre-trained map
holds current and future information, and a task prompt concentrates it (mapping on the current layout,
motion forecasting over a broader region). A map is reduced to one scalar per cell, either its projection on
the first principal component of the channels or its channel L2 norm, and colour-mapped.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Literal

import numpy as np
from matplotlib import colormaps

from driveworld.viz.canvas import hstack, resize, titled

Method = Literal["pca", "norm"]


def _as_numpy(bev: object) -> np.ndarray:
    """(C, Y, X) numpy array from a numpy array or a (possibly CUDA, grad-tracking) torch tensor."""
    if hasattr(bev, "detach"):
        bev = bev.detach().float().cpu().numpy()
    arr = np.asarray(bev, np.float64)
    if arr.ndim != 3:
        raise ValueError(f"expected a (C, Y, X) BEV feature map, got shape {arr.shape}")
    return arr


def _first_component(cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(P, C) features -> mean (C,) and unit first principal direction (C,), signed to follow the channel norm.

    An eigenvector's sign is arbitrary; tying it to the norm makes "bright" mean "strong features" in every run.
    """
    mean = cells.mean(0)
    centred = cells - mean
    _, vecs = np.linalg.eigh(centred.T @ centred)
    axis = vecs[:, -1]
    if np.dot(centred @ axis, np.linalg.norm(cells, axis=1)) < 0:
        axis = -axis
    return mean, axis


def _scalar_maps(bevs: list[np.ndarray], method: Method) -> list[np.ndarray]:
    """(C, Y, X) maps -> (Y, X) scalars; PCA uses one basis fitted on all maps so that they compare."""
    if method == "norm":
        return [np.linalg.norm(b, axis=0) for b in bevs]
    if method != "pca":
        raise ValueError(f"method must be 'pca' or 'norm', got {method!r}")
    if len({b.shape[0] for b in bevs}) != 1:
        raise ValueError("all feature maps must have the same number of channels for a shared PCA basis")
    cells = np.concatenate([b.reshape(b.shape[0], -1).T for b in bevs])
    mean, axis = _first_component(cells)
    return [np.tensordot(axis, b - mean[:, None, None], axes=1) for b in bevs]


def _colorize(scalars: np.ndarray, lo: float, hi: float, cmap: str) -> np.ndarray:
    """(Y, X) scalars -> (X, Y, 3) uint8 with ego-forward up and ego-left left, like the occupancy views."""
    unit = np.clip((scalars - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    rgb = (colormaps[cmap](unit)[..., :3] * 255).round().astype(np.uint8)
    # BEV cell (iy, ix) sits at (x0 + ix dx, y0 + iy dy): rows become x descending, columns y descending.
    return np.ascontiguousarray(rgb.transpose(1, 0, 2)[::-1, ::-1])


def _robust_range(scalars: list[np.ndarray]) -> tuple[float, float]:
    """1st / 99th percentiles over all maps, so a few extreme cells do not wash out the rest."""
    values = np.concatenate([s.ravel() for s in scalars])
    lo, hi = np.percentile(values, [1.0, 99.0])
    return float(lo), float(hi)


def feature_map_image(bev: np.ndarray, method: Method = "pca", cmap: str = "magma",
                      size: tuple[int, int] | None = None) -> np.ndarray:
    """(C, Y, X) BEV features -> (X, Y, 3) uint8 (or ``size`` (H, W)) colour-mapped scalar map.

    ``method`` "pca" projects on the first principal component of the channels, "norm" takes the channel L2
    norm; values are normalised to their 1-99 % range and mapped through a perceptual matplotlib colormap.
    """
    scalars = _scalar_maps([_as_numpy(bev)], method)
    image = _colorize(scalars[0], *_robust_range(scalars), cmap)
    return image if size is None else resize(image, size, nearest=False)


def prompt_title(name: str) -> str:
    """Title of a prompt: "none" / "no_prompt" -> "no prompt", "motion_forecasting" -> "motion forecasting"."""
    return "no prompt" if name in ("none", "no_prompt", "") else name.replace("_", " ")


def prompt_feature_panel(maps: Mapping[str, np.ndarray], method: Method = "pca", cmap: str = "magma",
                         tile: int = 256) -> np.ndarray:
    """{name: (C, Y, X) BEV features} -> (H, W, 3) uint8 row of titled maps "(a) no prompt", "(b) mapping", ...

    All maps share one PCA basis and one colour range, so differences between panels are differences in the
    features, not in normalisation. Names follow ``models.prompt.TASK_PROMPTS``; "none" is the unprompted map.
    """
    if not maps:
        raise ValueError("prompt_feature_panel needs at least one feature map")
    scalars = _scalar_maps([_as_numpy(b) for b in maps.values()], method)
    lo, hi = _robust_range(scalars)
    tiles = []
    for n, (name, s) in enumerate(zip(maps, scalars, strict=True)):
        image = resize(_colorize(s, lo, hi, cmap), (tile, tile * s.shape[0] // s.shape[1]), nearest=False)
        tiles.append(titled(image, f"({chr(ord('a') + n)}) {prompt_title(name)}"))
    return hstack(tiles)
