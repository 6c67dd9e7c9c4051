"""Occ3D mIoU / IoU on hand cases."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from driveworld.classes import FREE, OCC
from driveworld.eval.occupancy3d import OccupancyMetrics

CAR, ROAD = OCC["car"], OCC["driveable_surface"]


def test_hand_case():
    gt = np.array([CAR, CAR, CAR, ROAD, ROAD, FREE, FREE, FREE]).reshape(2, 2, 2)
    pred = np.array([CAR, CAR, ROAD, ROAD, FREE, FREE, FREE, CAR]).reshape(2, 2, 2)
    metric = OccupancyMetrics()
    metric.update(pred, gt)
    out = metric.compute()
    # car: TP 2, FN 1, FP 1 -> 2 / 4; road: TP 1, FN 1 (-> free), FP 1 -> 1 / 3; other classes absent (NaN)
    assert out["occ_IoU_car"] == pytest.approx(0.5)
    assert out["occ_IoU_driveable_surface"] == pytest.approx(1 / 3)
    assert np.isnan(out["occ_IoU_bus"])
    assert out["occ_miou"] == pytest.approx((0.5 + 1 / 3) / 2)
    # geometry: occupied in GT 5 voxels, in prediction 5, in both 4 -> 4 / 6
    assert out["occ_iou"] == pytest.approx(4 / 6)
    assert "occ_IoU_free" not in out and len([k for k in out if k.startswith("occ_IoU_")]) == 17


def test_camera_mask_excludes_voxels():
    gt = np.full((4, 4, 2), ROAD)
    gt[0, 0, 1] = CAR
    pred = gt.copy()
    pred[3] = FREE  # wrong, but outside the camera mask
    mask = np.ones_like(gt, bool)
    mask[3] = False
    metric = OccupancyMetrics()
    metric.update(torch.from_numpy(pred), torch.from_numpy(gt), torch.from_numpy(mask))
    out = metric.compute()
    assert out["occ_miou"] == pytest.approx(1.0) and out["occ_iou"] == pytest.approx(1.0)
    unmasked = OccupancyMetrics()
    unmasked.update(pred, gt)
    assert unmasked.compute()["occ_IoU_driveable_surface"] == pytest.approx(23 / 31)


def test_accumulates_a_confusion_matrix_and_ignores_255():
    metric = OccupancyMetrics()
    metric.update(np.array([CAR, CAR]), np.array([CAR, 255]))
    metric.update(np.array([ROAD]), np.array([CAR]))
    assert metric.compute()["occ_IoU_car"] == pytest.approx(1 / 2)  # TP 1, FN 1, the 255 voxel ignored
    with pytest.raises(ValueError, match="class ids"):
        metric.update(np.array([18]), np.array([CAR]))
