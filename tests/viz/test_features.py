"""Feature maps: oriented like the occupancy views, shared normalisation across prompt panels."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from driveworld.viz.features import feature_map_image, prompt_feature_panel, prompt_title


def blob_map(channels: int = 8, y: int = 20, x: int = 30, seed: int = 0) -> np.ndarray:
    """(C, Y, X) noise plus a strong feature at the forward-left corner (large ix and iy)."""
    rng = np.random.default_rng(seed)
    bev = 0.1 * rng.standard_normal((channels, y, x))
    bev[:, -4:, -4:] += rng.standard_normal(channels)[:, None, None] * 5
    return bev


@pytest.mark.parametrize("method", ["pca", "norm"])
def test_feature_map_is_oriented_forward_up_left_left(method) -> None:
    image = feature_map_image(blob_map(), method=method)
    assert image.shape == (30, 20, 3) and image.dtype == np.uint8  # rows: x, columns: y
    brightness = image.astype(int).sum(-1)
    assert brightness[:4, :4].mean() > brightness[10:, 10:].mean() + 100


def test_feature_map_accepts_torch_and_resizes() -> None:
    bev = torch.tensor(blob_map(), dtype=torch.float32, requires_grad=True)
    assert feature_map_image(bev, size=(64, 48)).shape == (64, 48, 3)
    with pytest.raises(ValueError, match="C, Y, X"):
        feature_map_image(np.zeros((4, 5)))


def test_prompt_panel_layout_and_titles() -> None:
    maps = {"none": blob_map(seed=0), "mapping": blob_map(seed=1), "motion_forecasting": blob_map(seed=2)}
    panel = prompt_feature_panel(maps, tile=60)
    assert panel.dtype == np.uint8 and panel.shape[1] == 3 * 40 + 2 * 8  # tiles keep the Y:X aspect
    assert panel.shape[0] > 60
    assert prompt_title("none") == "no prompt" and prompt_title("motion_forecasting") == "motion forecasting"
    with pytest.raises(ValueError):
        prompt_feature_panel({})
