"""nuScenes tracking metrics through the devkit: worked examples with known answers."""

from __future__ import annotations

from unittest import mock

import numpy as np
import pytest
from nuscenes.eval.tracking.algo import TrackingEvaluation

from driveworld.eval.detection import BoxSet
from driveworld.eval.tracking import evaluate_tracking

N_FRAMES = 10
DT_US = 500_000


def make_scene(swap_at: int | None = None, drop: tuple[int, int] | None = None):
    """Two cars driving side by side 5 m apart and a pedestrian.

    Optionally the predicted ids of the cars are swapped from frame ``swap_at`` on, or track ``drop[0]`` is
    missing from the predictions at frame ``drop[1]``.
    """
    gt, pred = {}, {}
    for k in range(N_FRAMES):
        boxes = np.zeros((3, 9))
        boxes[:, 3:6] = [1.9, 4.5, 1.6]
        boxes[0, :2] = [2.0 * k, 0.0]
        boxes[1, :2] = [2.0 * k, 5.0]
        boxes[2, :2] = [-6.0, -0.8 * k]
        labels, ids = np.array([0, 0, 5]), np.array([10, 11, 12])
        gt[k * DT_US] = BoxSet(boxes, labels, track_ids=ids)
        pred_ids = ids[[1, 0, 2]] if swap_at is not None and k >= swap_at else ids
        keep = np.ones(3, bool) if drop is None or drop[1] != k else ids != drop[0]
        pred[k * DT_US] = BoxSet(
            boxes[keep], labels[keep], scores=np.full(keep.sum(), 0.7), track_ids=pred_ids[keep]
        )
    return gt, pred


def test_perfect_tracks():
    gt, pred = make_scene()
    metrics = evaluate_tracking({"scene-a": gt}, {"scene-a": pred})
    assert metrics["AMOTA"] == pytest.approx(1.0)
    assert metrics["AMOTP"] == pytest.approx(0.0, abs=1e-6)  # sklearn distances carry ~1e-8 noise
    assert metrics["recall"] == pytest.approx(1.0)
    assert metrics["MOTA"] == pytest.approx(1.0)
    assert metrics["IDS"] == 0 and metrics["FP"] == 0 and metrics["FN"] == 0
    assert metrics["AMOTA_car"] == pytest.approx(1.0)
    assert np.isnan(metrics["AMOTA_bus"])  # no GT of that class


def test_swapped_ids_count_two_switches():
    gt, pred = make_scene(swap_at=5)
    metrics = evaluate_tracking({"scene-a": gt}, {"scene-a": pred})
    # At the swap both cars change hypothesis id once; the 5 m gap exceeds the 2 m match threshold, so the old
    # pairs cannot be kept.
    assert metrics["IDS"] == 2
    assert metrics["AMOTA"] < 1.0
    assert metrics["AMOTA_pedestrian"] == pytest.approx(1.0)


def test_hole_in_a_predicted_track_is_interpolated():
    gt, pred = make_scene(drop=(10, 4))
    metrics = evaluate_tracking({"scene-a": gt}, {"scene-a": pred})
    assert metrics["FN"] == 0 and metrics["AMOTA"] == pytest.approx(1.0)


def test_scenes_and_required_fields():
    gt, pred = make_scene()
    metrics = evaluate_tracking({"scene-a": gt, "scene-b": gt}, {"scene-a": pred})
    assert metrics["recall"] == pytest.approx(0.5)  # scene-b has no predictions
    with pytest.raises(ValueError, match="without GT"):
        evaluate_tracking({"scene-a": gt}, {"scene-a": pred, "scene-x": pred})
    no_ids = {t: BoxSet(f.boxes, f.labels, scores=f.scores) for t, f in pred.items()}
    with pytest.raises(ValueError, match="track_ids"):
        evaluate_tracking({"scene-a": gt}, {"scene-a": no_ids})


def test_devkit_tracking_evaluation_is_called_per_class():
    gt, pred = make_scene()
    with mock.patch("nuscenes.eval.tracking.evaluate.TrackingEvaluation", wraps=TrackingEvaluation) as ev:
        evaluate_tracking({"scene-a": gt}, {"scene-a": pred})
    assert sorted(call.args[2] for call in ev.call_args_list) == [
        "bicycle",
        "bus",
        "car",
        "motorcycle",
        "pedestrian",
        "trailer",
        "truck",
    ]
    tracks_gt = ev.call_args_list[0].args[0]
    assert list(tracks_gt["scene-a"]) == [k * DT_US for k in range(N_FRAMES)]  # {scene: {timestamp: boxes}}
