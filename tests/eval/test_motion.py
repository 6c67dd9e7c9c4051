"""UniAD-style motion metrics on hand trajectories."""

from __future__ import annotations

import numpy as np
import pytest

from driveworld.eval.motion import MotionMetrics, greedy_match

T = 6


def straight(start: tuple[float, float], step: tuple[float, float]) -> np.ndarray:
    return np.asarray(start) + np.arange(1, T + 1)[:, None] * np.asarray(step)


GT_CENTERS = np.array([[0.0, 0.0], [0.0, 20.0]])
GT_TRAJS = np.stack([straight((0, 0), (1.0, 0)), straight((0, 20), (0, 1.0))])


def modes(trajs: np.ndarray, offsets: list[tuple[float, float]]) -> np.ndarray:
    """(N, T, 2) -> (N, K, T, 2), every mode shifted by a constant offset."""
    return trajs[:, None] + np.asarray(offsets, float)[None, :, None, :]


def test_shift_by_one_metre():
    metric = MotionMetrics()
    # best of 3 modes is off by exactly 1 m at every step; the others by 5 m and 4 m
    metric.update(GT_CENTERS, [0.9, 0.8], modes(GT_TRAJS, [(0, 5), (1, 0), (0, -4)]), GT_CENTERS, GT_TRAJS)
    out = metric.compute()
    assert out["minADE"] == pytest.approx(1.0) and out["minFDE"] == pytest.approx(1.0)
    assert out["MR"] == 0.0 and out["EPA"] == pytest.approx(1.0)


def test_ramped_error_miss_and_mask():
    ramp = GT_TRAJS[:, None].copy()
    ramp[..., 0] += np.arange(1, T + 1) * 0.5  # error 0.5, 1.0, ..., 3.0 m
    mask = np.ones((2, T), bool)
    mask[1, 4:] = False  # second agent: only 4 valid steps, last error 2.0
    metric = MotionMetrics()
    metric.update(GT_CENTERS, [0.9, 0.8], ramp, GT_CENTERS, GT_TRAJS, gt_mask=mask)
    out = metric.compute()
    assert out["minADE"] == pytest.approx((1.75 + 1.25) / 2)
    assert out["minFDE"] == pytest.approx((3.0 + 2.0) / 2)
    assert out["MR"] == pytest.approx(0.5)  # 3.0 > 2 is a miss, 2.0 is not
    assert out["EPA"] == pytest.approx(0.0)  # no FDE below 2 m, no false positive


def test_epa_hand_case():
    # pred 0: on GT 0, good forecast (traj TP); pred 1: on GT 1, forecast 3 m off (detection TP only);
    # pred 2: nowhere near any GT (detection FP). EPA = (1 - 0.5 * 1) / 2.
    centers = np.array([[0.3, 0.0], [0.0, 19.0], [40.0, 40.0]])
    trajs = np.concatenate(
        [modes(GT_TRAJS[:1], [(0.2, 0)]), modes(GT_TRAJS[1:], [(3, 0)]), modes(GT_TRAJS[:1], [(0, 0)])]
    )
    metric = MotionMetrics()
    metric.update(centers, [0.9, 0.8, 0.7], trajs, GT_CENTERS, GT_TRAJS)
    out = metric.compute()
    assert out["EPA"] == pytest.approx(0.25)
    assert out["minFDE"] == pytest.approx((0.2 + 3.0) / 2)
    assert out["MR"] == pytest.approx(0.5)


def test_per_class_groups():
    metric = MotionMetrics()
    trajs = modes(GT_TRAJS, [(0, 0)])
    # a truck predicted on a car GT is still a 'car' match (UniAD groups vehicles); the pedestrian prediction
    # may not match the car GT 0 even if it lies on it.
    metric.update(GT_CENTERS, [0.9, 0.8], trajs, GT_CENTERS, GT_TRAJS, pred_labels=[1, 5], gt_labels=[0, 5])
    out = metric.compute()
    assert out["EPA_car"] == pytest.approx(1.0) and out["EPA_pedestrian"] == pytest.approx(1.0)
    metric.update(
        GT_CENTERS[:1], [0.9], trajs[:1], GT_CENTERS[:1], GT_TRAJS[:1], pred_labels=[5], gt_labels=[0]
    )
    out = metric.compute()
    assert out["EPA_car"] == pytest.approx(0.5) and out["EPA_pedestrian"] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="labels"):
        metric.update(GT_CENTERS, [0.9, 0.8], trajs, GT_CENTERS, GT_TRAJS)


def test_greedy_matching_follows_scores():
    gt = np.array([[0.0, 0.0]])
    preds = np.array([[1.5, 0.0], [0.1, 0.0]])
    # the higher-scored prediction takes the GT although the other one is closer
    assert greedy_match(preds, np.array([0.9, 0.1]), gt, 2.0).tolist() == [0, -1]
    assert greedy_match(preds, np.array([0.1, 0.9]), gt, 2.0).tolist() == [-1, 0]
    assert greedy_match(preds, np.array([0.9, 0.1]), gt, 1.0).tolist() == [-1, 0]
