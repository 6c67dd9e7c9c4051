"""BEV map segmentation IoU per layer (lanes, drivable area, dividers, pedestrian crossings).

Source: UniAD (Hu et al., CVPR 2023) / BEVFormer map segmentation evaluation: per layer, the intersections and
unions of the binary masks are summed over the whole dataset and divided once at the end (dataset IoU, not a
mean of per-sample IoUs); predictions are binarised at 0.5.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from driveworld.eval._utils import as_numpy
from driveworld.keys import MAP_LAYERS

# Output key of each map layer, in UniAD's naming (its table columns: Lanes, Drivable, Divider, Crossing).
LAYER_KEYS: dict[str, str] = {
    "lane": "IoU_lanes",
    "drivable": "IoU_drivable",
    "divider": "IoU_divider",
    "crossing": "IoU_crossing",
}


class MapSegmentationIoU:
    """Dataset-level IoU of each BEV map layer.

    layers: channel order of the masks, default ``keys.MAP_LAYERS`` (drivable, lane, divider, crossing).
    threshold: predictions ``>= threshold`` are positive (0.5 on probabilities, as UniAD).
    from_logits: predictions are logits; the sigmoid is applied before thresholding.
    """

    def __init__(
        self, layers: Sequence[str] = MAP_LAYERS, threshold: float = 0.5, from_logits: bool = False
    ) -> None:
        unknown = set(layers) - set(LAYER_KEYS)
        if unknown:
            raise ValueError(f"unknown map layers {sorted(unknown)}; known: {sorted(LAYER_KEYS)}")
        if not 0.0 < threshold < 1.0:
            raise ValueError("threshold must be in (0, 1)")
        self.layers = tuple(layers)
        self.threshold = threshold
        self.from_logits = from_logits
        self.reset()

    def reset(self) -> None:
        self.intersection = np.zeros(len(self.layers), np.int64)
        self.union = np.zeros(len(self.layers), np.int64)

    def update(self, pred: np.ndarray, gt: np.ndarray) -> None:
        """Add one sample or a batch.

        pred: (C, H, W) or (B, C, H, W) probabilities, logits (``from_logits``) or bool masks.
        gt: same shape, binary (any non-zero value is positive).
        """
        pred, gt = as_numpy(pred), as_numpy(gt)
        if pred.shape != gt.shape or pred.ndim not in (3, 4) or pred.shape[-3] != len(self.layers):
            raise ValueError(f"expected (B,) {len(self.layers)}, H, W masks, got {pred.shape} and {gt.shape}")
        if pred.dtype != np.bool_:
            # sigmoid(x) >= t  <=>  x >= logit(t): no overflow on large logits.
            cut = np.log(self.threshold / (1.0 - self.threshold)) if self.from_logits else self.threshold
            pred = pred >= cut
        gt = gt != 0
        axes = (-2, -1) if pred.ndim == 3 else (0, 2, 3)
        self.intersection += np.sum(pred & gt, axis=axes)
        self.union += np.sum(pred | gt, axis=axes)

    def compute(self) -> dict[str, float]:
        """``IoU_<layer>`` per layer in [0, 1]; NaN for a layer empty in every prediction and GT so far."""
        with np.errstate(invalid="ignore", divide="ignore"):
            iou = self.intersection / self.union
        return {LAYER_KEYS[name]: float(v) for name, v in zip(self.layers, iou, strict=True)}
