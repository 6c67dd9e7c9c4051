"""Future instance occupancy IoU / VPQ (UniAD / FIERY) on hand cases."""

from __future__ import annotations

import numpy as np
import pytest

from driveworld.eval.occupancy_bev import FutureOccupancyMetrics, center_crop

H = W = 200  # UniAD's 100 m x 100 m grid at 0.5 m


def sequence(n_frames: int = 3) -> np.ndarray:
    """Two vehicles inside the near range (cells 70:130) and one only in the far range."""
    seq = np.zeros((n_frames, H, W), np.int64)
    for t in range(n_frames):
        seq[t, 90:94, 95 + t : 99 + t] = 3
        seq[t, 110:114, 100:104] = 7
        seq[t, 10:14, 20 + t : 24 + t] = 9
    return seq


def test_near_range_is_the_central_30_m():
    assert center_crop(30.0, H, 0.5) == slice(70, 130)
    assert center_crop(100.0, H, 0.5) == slice(0, 200)
    with pytest.raises(ValueError):
        center_crop(120.0, H, 0.5)


def test_perfect_prediction():
    gt = sequence()
    metric = FutureOccupancyMetrics()
    metric.update(gt + 100 * (gt > 0), gt)  # predicted ids need not equal GT ids, only be consistent
    assert metric.compute() == {"IoU_n": 1.0, "VPQ_n": 1.0, "IoU_f": 1.0, "VPQ_f": 1.0}


def test_temporal_inconsistency_partial_overlap_and_ranges():
    gt = sequence(2)[None]
    pred = gt.copy()
    pred[0, 1][pred[0, 1] == 3] = 4  # frame 1: vehicle 3 predicted under a new id -> 1 FN + 1 FP
    pred[0, :, 110, 100:104] = 0  # vehicle 7: 12 of its 16 cells in both frames -> IoU 0.75 (matched)
    metric = FutureOccupancyMetrics()
    metric.update(pred, gt)
    out = metric.compute()
    # near (vehicles 3 and 7): TP = 3 (3 at t0, 7 at t0 and t1), IoU sum = 1 + 0.75 + 0.75, FP = FN = 1
    assert out["VPQ_n"] == pytest.approx(2.5 / (3 + 0.5 + 0.5))
    assert out["IoU_n"] == pytest.approx((2 * 16 + 2 * 12) / (4 * 16))
    # far adds vehicle 9, perfect in both frames
    assert out["VPQ_f"] == pytest.approx(4.5 / (5 + 0.5 + 0.5))
    assert out["IoU_f"] == pytest.approx((4 * 16 + 2 * 12) / (6 * 16))


def test_misses_and_false_positives():
    gt = np.zeros((1, H, W), np.int64)
    gt[0, 100:104, 100:104] = 1
    pred = np.zeros_like(gt)
    pred[0, 100:102, 100:102] = 5  # IoU 4 / 16 < 0.5: one FN and one FP
    metric = FutureOccupancyMetrics()
    metric.update(pred, gt)
    assert metric.compute()["VPQ_n"] == 0.0
    assert metric.compute()["IoU_n"] == pytest.approx(0.25)
    empty = FutureOccupancyMetrics()
    empty.update(np.zeros_like(gt), np.zeros_like(gt))
    assert np.isnan(empty.compute()["IoU_n"]) and empty.compute()["VPQ_n"] == 0.0
