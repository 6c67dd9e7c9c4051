"""BEV map segmentation IoU on hand-made masks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from driveworld.eval.mapping import MapSegmentationIoU

LAYERS = ("drivable", "lane", "divider", "crossing")


def masks(h: int = 4, w: int = 4) -> tuple[np.ndarray, np.ndarray]:
    return np.zeros((4, h, w), bool), np.zeros((4, h, w), bool)


def test_hand_masks():
    pred, gt = masks()
    pred[0, :2, :2] = True  # drivable: 4 predicted cells, 6 GT cells, 4 shared -> 4 / 6
    gt[0, :2, :3] = True
    pred[1, 0, 0] = gt[1, 3, 3] = True  # lane: disjoint -> 0
    pred[2] = gt[2] = True  # divider: identical -> 1
    metric = MapSegmentationIoU()
    metric.update(pred, gt)
    out = metric.compute()
    assert out["IoU_drivable"] == pytest.approx(4 / 6)
    assert out["IoU_lanes"] == 0.0
    assert out["IoU_divider"] == 1.0
    assert np.isnan(out["IoU_crossing"])  # empty in prediction and GT


def test_dataset_iou_sums_before_dividing():
    metric = MapSegmentationIoU()
    pred, gt = masks()
    pred[3, 0, 0] = gt[3, 0, 0] = True  # IoU 1 on 1 cell
    metric.update(pred, gt)
    pred, gt = masks()
    pred[3] = True  # IoU 0 on 16 cells
    metric.update(pred, gt)
    # sum I / sum U = 1 / 17, not the mean of the per-sample IoUs (0.5)
    assert metric.compute()["IoU_crossing"] == pytest.approx(1 / 17)


def test_probabilities_logits_and_batches():
    gt = np.zeros((2, 4, 3, 3), np.uint8)
    gt[:, :, 0] = 1
    probs = np.where(gt == 1, 0.7, 0.2)
    probs[0, :, 1, 1] = 0.5  # exactly at the threshold: positive
    metric = MapSegmentationIoU()
    metric.update(torch.from_numpy(probs), torch.from_numpy(gt))
    assert metric.compute()["IoU_lanes"] == pytest.approx(6 / 7)
    logits = MapSegmentationIoU(from_logits=True)
    logits.update(np.log(probs / (1 - probs)) + 1e-9, gt)
    assert logits.compute() == metric.compute()
    with pytest.raises(ValueError):
        metric.update(probs[:, :3], gt[:, :3])
    assert MapSegmentationIoU(layers=LAYERS).layers == LAYERS
