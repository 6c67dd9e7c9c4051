"""The standard nuScenes submission file (``results_nusc.json``) and its scoring by the devkit's own evaluators.

Format (nuscenes-devkit 1.2.0 ``eval/detection/README.md``, ``eval/tracking/README.md``, read back by
``eval.common.loaders.load_prediction`` through ``DetectionBox`` / ``TrackingBox.deserialize``)::

    {"meta": {"use_camera": bool, "use_lidar": bool, "use_radar": bool, "use_map": bool, "use_external": bool},
     "results": {sample_token: [box, ...]}}

    detection box: sample_token, translation (global x, y, z, m), size (w, l, h, m), rotation (global
        quaternion w, x, y, z), velocity (global vx, vy, m/s), detection_name, detection_score, attribute_name
    tracking box:  the same geometry, tracking_id (str, per scene), tracking_name, tracking_score

Our boxes live in each sample's ego frame (the LIDAR_TOP sample_data's ego pose, as the index stores
``ego2global``); the devkit's GT (``load_gt``) is global and its ``add_center_dist`` measures from that same ego
pose, so :func:`box_to_global` maps centre, heading and velocity with the sample's ``ego2global``. Predicted
attributes follow the class / speed convention of mmdetection3d and BEVFormer
(:func:`driveworld.eval.detection.default_attribute`).

Scoring: the devkit evaluates every sample of an eval split and asserts that the result file's sample tokens
equal the GT's. ``DetectionEval`` as it is takes a file that covers whole scenes (:func:`complete_scenes` adds
the samples a run did not predict, with no boxes: they count as missed GT, as the benchmark counts them).
Where only some samples were predicted, :class:`SampleDetectionEval` runs what ``DetectionEval.__init__`` runs
for a custom split (``load_prediction_of_sample_tokens``, ``load_gt_of_sample_tokens``, ``add_center_dist``,
``filter_eval_boxes``) on the given sample tokens instead of a ``splits.json``'s scenes, then the devkit's own
``evaluate``. Tracking goes to ``TrackingEval`` as it is (:func:`devkit_tracking`), which also wants whole
scenes.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from nuscenes.eval.common.config import config_factory
from nuscenes.eval.common.loaders import (
    add_center_dist,
    filter_eval_boxes,
    load_gt_of_sample_tokens,
    load_prediction_of_sample_tokens,
)
from nuscenes.eval.detection.data_classes import DetectionBox, DetectionConfig
from nuscenes.eval.detection.evaluate import DetectionEval

from driveworld.eval.detection import DETECTION_CONFIG, BoxSet, attribute_of, box_to_global, detection_summary
from driveworld.eval.tracking import TRACKING_CONFIG, tracking_summary
from driveworld.files import atomic_write

Results = dict[str, list[dict]]


def submission_meta(use_camera: bool = True, use_lidar: bool = False, use_radar: bool = False,
                    use_map: bool = False, use_external: bool = False) -> dict[str, bool]:
    """The file's ``meta``: the sensors and data the method used (DriveWorld's heads see cameras only)."""
    return {"use_camera": use_camera, "use_lidar": use_lidar, "use_radar": use_radar, "use_map": use_map,
            "use_external": use_external}


def _box_record(token: str, frame: BoxSet, i: int, pose: np.ndarray) -> dict:
    translation, rotation, velocity = box_to_global(frame.boxes[i], pose)
    w, length, h = (float(v) for v in frame.boxes[i, 3:6])
    return {"sample_token": token, "translation": translation, "size": [w, length, h], "rotation": rotation,
            "velocity": velocity}


def detection_results(frames: Mapping[str, BoxSet], ego2global: Mapping[str, np.ndarray]) -> Results:
    """``results`` of a detection file: sample token -> boxes. frames: token -> predicted :class:`BoxSet` (with
    scores) in that sample's ego frame; ego2global: token -> (4, 4)."""
    out: Results = {}
    for token, frame in frames.items():
        if frame.scores is None:
            raise ValueError(f"sample {token}: predictions need scores")
        pose = ego2global[token]
        out[token] = [
            {**_box_record(token, frame, i, pose), "detection_name": name,
             "detection_score": float(frame.scores[i]), "attribute_name": attribute_of(frame, i, True)}
            for i, name in enumerate(frame.names())
        ]
    return out


def tracking_results(frames: Mapping[str, BoxSet], ego2global: Mapping[str, np.ndarray]) -> Results:
    """``results`` of a tracking file: the boxes of the 7 tracked classes (others dropped) with ``track_ids``
    (ids unique per scene) and scores."""
    names = set(config_factory(TRACKING_CONFIG).tracking_names)
    out: Results = {}
    for token, frame in frames.items():
        if frame.scores is None or frame.track_ids is None:
            raise ValueError(f"sample {token}: tracks need scores and track_ids")
        pose = ego2global[token]
        out[token] = [
            {**_box_record(token, frame, i, pose), "tracking_id": str(int(frame.track_ids[i])),
             "tracking_name": name, "tracking_score": float(frame.scores[i])}
            for i, name in enumerate(frame.names()) if name in names
        ]
    return out


def write_submission(path: str | Path, results: Results, meta: Mapping[str, bool] | None = None) -> Path:
    """Write ``{"meta", "results"}`` to ``path`` (atomically: a temporary sibling renamed into place)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"meta": dict(meta if meta is not None else submission_meta()), "results": results}
    return atomic_write(path, json.dumps(payload).encode())


def open_nuscenes(dataroot: str | Path, version: str):
    """``nuscenes.NuScenes(version, dataroot)``, or None where the devkit cannot open that root."""
    if not (Path(dataroot) / version / "sample.json").is_file():
        return None
    from nuscenes import NuScenes

    try:
        return NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    except (AssertionError, OSError, KeyError, ValueError):
        return None


def scene_sample_tokens(nusc, tokens: Sequence[str]) -> list[str]:
    """Every keyframe (in time order) of the scenes the sample ``tokens`` belong to, scenes in first-seen order."""
    scenes = list(dict.fromkeys(nusc.get("sample", t)["scene_token"] for t in tokens))
    out = []
    for scene_token in scenes:
        token = nusc.get("scene", scene_token)["first_sample_token"]
        while token:
            out.append(token)
            token = nusc.get("sample", token)["next"]
    return out


def complete_scenes(nusc, results: Results) -> Results:
    """``results`` with an empty box list for every sample of its scenes that it does not hold."""
    return {token: results.get(token, []) for token in scene_sample_tokens(nusc, list(results))}


class SampleDetectionEval(DetectionEval):
    """``DetectionEval`` over the given sample tokens (module docstring): its ``__init__``'s custom-split steps
    with these tokens, every GT filter of the devkit kept; ``evaluate`` / ``main`` are the devkit's."""

    def __init__(self, nusc, config: DetectionConfig, result_path: str | Path, sample_tokens: Sequence[str],
                 output_dir: str | None = None, verbose: bool = False) -> None:
        self.nusc, self.result_path, self.eval_set = nusc, str(result_path), None
        self.output_dir, self.verbose, self.cfg = output_dir, verbose, config
        self.plot_dir = os.path.join(output_dir, "plots") if output_dir else None
        tokens = list(sample_tokens)
        self.pred_boxes, self.meta = load_prediction_of_sample_tokens(
            self.result_path, config.max_boxes_per_sample, DetectionBox, sample_tokens=tokens, verbose=verbose)
        self.gt_boxes = load_gt_of_sample_tokens(nusc, tokens, DetectionBox, verbose=verbose)
        assert set(self.pred_boxes.sample_tokens) == set(self.gt_boxes.sample_tokens)
        self.pred_boxes = add_center_dist(nusc, self.pred_boxes)
        self.gt_boxes = add_center_dist(nusc, self.gt_boxes)
        # filter_eval_boxes cannot type an empty set (it raises); an empty set stays empty.
        if self.pred_boxes.all:
            self.pred_boxes = filter_eval_boxes(nusc, self.pred_boxes, config.class_range, verbose=verbose)
        if self.gt_boxes.all:
            self.gt_boxes = filter_eval_boxes(nusc, self.gt_boxes, config.class_range, verbose=verbose)
        self.sample_tokens = self.gt_boxes.sample_tokens


def devkit_detection(nusc, result_path: str | Path, sample_tokens: Sequence[str] | None = None,
                     eval_set: str | None = None, config_name: str = DETECTION_CONFIG) -> dict[str, float]:
    """Detection metrics of a result file by the devkit (keys of ``evaluate_detection``).

    eval_set: a devkit split name ('val', 'mini_val', 'train', ...): ``DetectionEval`` as it is, the file must
    hold every sample of that split. Else sample_tokens (default: the file's): :class:`SampleDetectionEval`.
    """
    cfg = config_factory(config_name)
    if eval_set is not None:
        with tempfile.TemporaryDirectory() as out:
            metrics, _ = DetectionEval(nusc, cfg, str(result_path), eval_set, output_dir=out, verbose=False).evaluate()
    else:
        if sample_tokens is None:
            sample_tokens = list(json.loads(Path(result_path).read_text())["results"])
        metrics, _ = SampleDetectionEval(nusc, cfg, result_path, sample_tokens).evaluate()
    return detection_summary(metrics)


def devkit_tracking(dataroot: str | Path, version: str, result_path: str | Path, eval_set: str,
                    config_name: str = TRACKING_CONFIG) -> dict[str, float]:
    """Tracking metrics of a result file by ``TrackingEval`` as it is (keys of ``evaluate_tracking``); the file
    must hold every sample of ``eval_set``."""
    from nuscenes.eval.tracking.evaluate import TrackingEval

    cfg = config_factory(config_name)
    with tempfile.TemporaryDirectory() as out:
        ev = TrackingEval(cfg, str(result_path), eval_set, out, version, str(dataroot), verbose=False)
        metrics, _ = ev.evaluate()
    return tracking_summary(metrics)
