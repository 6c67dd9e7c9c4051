import numpy as np
import pytest

from driveworld.classes import NUSC_DETECTION_CLASSES
from driveworld.eval.detection import BoxSet
from driveworld.eval.tracking import evaluate_tracking
from driveworld.models.heads.tracking import CenterPointTracker

CAR = NUSC_DETECTION_CLASSES.index("car")
DT_US = 500_000


def _pose(x: float) -> np.ndarray:
    pose = np.eye(4)
    pose[0, 3] = x
    return pose


def _boxes(xy: np.ndarray, velocity: np.ndarray) -> np.ndarray:
    boxes = np.zeros((len(xy), 9))
    boxes[:, :2], boxes[:, 3:6], boxes[:, 7:9] = xy, (1.9, 4.5, 1.6), velocity
    return boxes


def _run(tracker: CenterPointTracker, frames: list[np.ndarray], velocity: np.ndarray, ego_x: list[float]):
    """Feed frames of global positions (N, 2) seen from an ego at x = ego_x[k]; returns ids per frame and the
    predicted and GT tracks for ``evaluate_tracking``."""
    ids, pred, gt = [], {}, {}
    for k, xy in enumerate(frames):
        local = xy - np.array([ego_x[k], 0.0])
        boxes = _boxes(local, velocity)
        labels, scores = np.full(len(xy), CAR), np.linspace(0.9, 0.8, len(xy))
        ids.append(tracker.update(boxes, labels, scores, _pose(ego_x[k]), k * DT_US))
        pred[k * DT_US] = BoxSet(boxes, labels, scores, track_ids=ids[-1])
        gt[k * DT_US] = BoxSet(_boxes(local, np.zeros_like(velocity)), labels, track_ids=np.arange(len(xy)))
    return ids, {"scene": pred}, {"scene": gt}


def test_ids_survive_constant_velocity_motion_and_ego_motion():
    velocity = np.array([[10.0, 0.0], [0.0, -8.0], [-6.0, 6.0]])  # 3 to 5 m per frame: beyond 4 m unmatched
    start = np.array([[0.0, 0.0], [10.0, 20.0], [-15.0, -10.0]])
    frames = [start + velocity * 0.5 * k for k in range(6)]
    ids, pred, gt = _run(CenterPointTracker(), frames, velocity, ego_x=[3.0 * k for k in range(6)])
    assert all(np.array_equal(i, ids[0]) for i in ids) and len(set(ids[0])) == 3
    metrics = evaluate_tracking(gt, pred)
    assert metrics["IDS"] == 0 and metrics["AMOTA"] == pytest.approx(1.0)


def test_a_swap_is_counted_when_velocities_are_wrong():
    # Two cars drive towards each other 2 m per frame and pass at frame 1. With their velocities the tracker
    # back-projects each one onto its own track; with zero velocities the nearest track is the other car's.
    truth = np.array([[4.0, 0.0], [-4.0, 0.0]])
    frames = [np.array([[0.0, 0.0], [3.0, 0.0]]) + truth * 0.5 * k for k in range(4)]
    ids, pred, gt = _run(CenterPointTracker(), frames, truth, ego_x=[0.0] * 4)
    assert all(np.array_equal(i, ids[0]) for i in ids)
    assert evaluate_tracking(gt, pred)["IDS"] == 0
    ids, pred, gt = _run(CenterPointTracker(), frames, np.zeros_like(truth), ego_x=[0.0] * 4)
    assert np.array_equal(ids[1], ids[0][::-1]) and all(np.array_equal(i, ids[1]) for i in ids[1:])
    assert evaluate_tracking(gt, pred)["IDS"] == 2  # each GT car switches hypothesis once


def test_tracks_coast_for_max_age_frames_then_die():
    tracker = CenterPointTracker(max_age=2)
    box, label, score = _boxes(np.zeros((1, 2)), np.array([[2.0, 0.0]])), np.array([CAR]), np.array([0.9])
    first = tracker.update(box, label, score, np.eye(4), 0)
    for k in (1, 2):  # missed twice: the track coasts
        tracker.update(np.zeros((0, 9)), np.zeros(0), np.zeros(0), np.eye(4), k * DT_US)
    box[0, 0] = 3.0  # where constant velocity puts it after 1.5 s
    assert np.array_equal(tracker.update(box, label, score, np.eye(4), 3 * DT_US), first)
    for k in (4, 5, 6):  # missed three times: dead
        tracker.update(np.zeros((0, 9)), np.zeros(0), np.zeros(0), np.eye(4), k * DT_US)
    box[0, 0] = 7.0
    assert not np.array_equal(tracker.update(box, label, score, np.eye(4), 7 * DT_US), first)
    with pytest.raises(ValueError, match="older"):
        tracker.update(box, label, score, np.eye(4), 0)
