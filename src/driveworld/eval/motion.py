"""Joint detection + motion forecasting metrics, as UniAD evaluates them: minADE, minFDE, MR and EPA.

Source: UniAD (Hu et al., CVPR 2023), ``projects/mmdet3d_plugin/datasets/eval_utils`` (``accumulate``,
``accumulate_motion``, ``traj_fde``, ``MotionEval.evaluate_epa``); EPA was introduced by ViP3D (Gu et al.,
CVPR 2023). Per sample and per motion class, predicted agents are matched to GT agents greedily in
descending detection score, each to the nearest untaken GT centre (xy) if closer than 2.0 m (the nuScenes
detection ``accumulate``, ties broken as it does). Then, per class:

* minADE / minFDE: over matched agents with a valid GT future, the minimum over the K modes of the mean
  displacement over the valid GT steps / of the displacement at the last valid GT step (metres).
* MR: fraction of those agents with minFDE > 2.0 m.
* EPA = (N_traj_tp - 0.5 * N_fp) / N_gt, with N_gt the GT agents, N_fp the unmatched predictions of the
  detection matching above, and N_traj_tp the matches of a second greedy pass (UniAD's ``accumulate_motion``)
  in which a prediction is a true positive only if its nearest untaken GT is within 2.0 m AND its minFDE to
  that GT is below 2.0 m (a GT without valid future cannot be one).

Classes follow UniAD's ``detection_prediction_category_to_motion_name``: every vehicle (car, truck, bus,
trailer, construction vehicle, motorcycle, bicycle) is 'car', pedestrians are 'pedestrian', cones and
barriers are 'barrier'; UniAD reports car and pedestrian. Differences from UniAD's printed numbers: its
minADE/minFDE/MR are averaged along the recall curve (``calc_tp``) of 1.0 m matches whose FDE < 2 m and its MR
counts a miss when the best mode's maximum displacement exceeds 2 m; here they are plain means over all
2.0 m detection matches and MR uses minFDE > 2 m.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from driveworld.classes import NUSC_DETECTION_CLASSES
from driveworld.eval._utils import as_numpy

# UniAD's detection_prediction_category_to_motion_name.
MOTION_CLASS: dict[str, str] = {
    "car": "car",
    "truck": "car",
    "construction_vehicle": "car",
    "bus": "car",
    "trailer": "car",
    "motorcycle": "car",
    "bicycle": "car",
    "pedestrian": "pedestrian",
    "traffic_cone": "barrier",
    "barrier": "barrier",
}
_ALL = "all"
_COUNTERS = ("n_gt", "n_fp", "n_traj_tp", "n_eval", "sum_ade", "sum_fde", "n_miss")


def motion_classes(labels: np.ndarray) -> np.ndarray:
    """UniAD motion class names (N,) of detection labels (N,) indexing ``NUSC_DETECTION_CLASSES``."""
    names = [MOTION_CLASS[NUSC_DETECTION_CLASSES[i]] for i in as_numpy(labels, np.int64).reshape(-1)]
    return np.array(names, dtype="U16")


def greedy_match(
    pred_xy: np.ndarray,
    scores: np.ndarray,
    gt_xy: np.ndarray,
    threshold: float,
    accept: np.ndarray | None = None,
) -> np.ndarray:
    """Greedy centre-distance matching of the nuScenes devkit's ``accumulate`` for one sample.

    pred_xy: (N, 2); scores: (N,); gt_xy: (M, 2); accept: optional (N, M) bool, a further condition on the
    pair formed with the nearest untaken GT (UniAD's ``accumulate_motion`` FDE test).
    Predictions are visited by descending score (ties: larger index first); each takes its nearest untaken GT
    (ties: lower index) if the distance is < ``threshold`` and ``accept`` holds. Returns (N,) int, the
    matched GT index or -1.
    """
    dist = np.linalg.norm(pred_xy[:, None, :] - gt_xy[None, :, :], axis=-1)
    taken = np.zeros(len(gt_xy), bool)
    match = np.full(len(pred_xy), -1, np.int64)
    for i in np.lexsort((np.arange(len(scores)), scores))[::-1]:
        if taken.all():
            break
        d = np.where(taken, np.inf, dist[i])
        j = int(np.argmin(d))
        if d[j] < threshold and (accept is None or accept[i, j]):
            match[i] = j
            taken[j] = True
    return match


def displacement_errors(
    pred_trajs: np.ndarray, gt_trajs: np.ndarray, gt_mask: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """minADE and minFDE of every (prediction, GT) pair.

    pred_trajs: (N, K, T, 2); gt_trajs: (M, T, 2); gt_mask: (M, T) bool valid GT steps.
    Returns two (N, M) arrays: the min over modes of the mean displacement over valid steps, and of the
    displacement at the last valid step; ``inf`` where the GT has no valid step.
    """
    disp = np.linalg.norm(pred_trajs[:, None] - gt_trajs[None, :, None], axis=-1)  # (N, M, K, T)
    n_valid = gt_mask.sum(-1)
    ade = (disp * gt_mask[None, :, None]).sum(-1) / np.maximum(n_valid, 1)[None, :, None]
    last = np.where(n_valid > 0, gt_mask.shape[1] - 1 - np.argmax(gt_mask[:, ::-1], axis=-1), 0)
    fde = np.take_along_axis(disp, last[None, :, None, None], axis=-1)[..., 0]
    valid = (n_valid > 0)[None, :]
    return np.where(valid, ade.min(-1), np.inf), np.where(valid, fde.min(-1), np.inf)


class MotionMetrics:
    """Accumulator of UniAD-style minADE, minFDE, MR and EPA (see the module docstring for the definitions).

    match_threshold: centre distance (m) for detection matching; miss_threshold: minFDE (m) of a miss;
    epa_fde_threshold: minFDE (m) below which a match is an EPA true positive; fp_weight: EPA's FP penalty;
    classes: motion classes reported when labels are given.
    """

    def __init__(
        self,
        match_threshold: float = 2.0,
        miss_threshold: float = 2.0,
        epa_fde_threshold: float = 2.0,
        fp_weight: float = 0.5,
        classes: Sequence[str] = ("car", "pedestrian"),
    ) -> None:
        self.match_threshold = match_threshold
        self.miss_threshold = miss_threshold
        self.epa_fde_threshold = epa_fde_threshold
        self.fp_weight = fp_weight
        self.classes = tuple(classes)
        self.reset()

    def reset(self) -> None:
        self.stats: dict[str, dict[str, float]] = {}
        self._labelled: bool | None = None

    def update(
        self,
        pred_centers: np.ndarray,
        pred_scores: np.ndarray,
        pred_trajs: np.ndarray,
        gt_centers: np.ndarray,
        gt_trajs: np.ndarray,
        gt_mask: np.ndarray | None = None,
        pred_labels: np.ndarray | None = None,
        gt_labels: np.ndarray | None = None,
    ) -> None:
        """Add one sample.

        pred_centers: (N, 2) detected agent centres (x, y); pred_scores: (N,) detection scores;
        pred_trajs: (N, K, T, 2) K future modes as absolute positions in the same frame as the centres.
        gt_centers: (M, 2); gt_trajs: (M, T, 2) (e.g. ``keys.AGENT_FUTURE``); gt_mask: (M, T) bool valid steps
        (``keys.AGENT_FUTURE_MASK``), all valid when omitted.
        pred_labels / gt_labels: (N,) / (M,) indices into ``NUSC_DETECTION_CLASSES``, mapped to UniAD's
        motion classes; give both or neither (then all agents form one class).
        """
        pred_xy = as_numpy(pred_centers, np.float64).reshape(-1, 2)
        scores = as_numpy(pred_scores, np.float64).reshape(-1)
        trajs = as_numpy(pred_trajs, np.float64)
        gt_xy = as_numpy(gt_centers, np.float64).reshape(-1, 2)
        gt_trajs_np = as_numpy(gt_trajs, np.float64)
        n, m = len(pred_xy), len(gt_xy)
        if trajs.ndim != 4 or len(trajs) != n or len(scores) != n:
            raise ValueError(f"pred_trajs must be (N, K, T, 2) with N = {n}, got {trajs.shape}")
        gt_trajs_np = gt_trajs_np.reshape(m, trajs.shape[2], 2)
        mask = (
            np.ones((m, trajs.shape[2]), bool) if gt_mask is None else as_numpy(gt_mask, bool).reshape(m, -1)
        )
        if (pred_labels is None) != (gt_labels is None):
            raise ValueError("give both pred_labels and gt_labels, or neither")
        labelled = pred_labels is not None
        if self._labelled is not None and labelled != self._labelled:
            raise ValueError("every update must give labels, or none may")
        self._labelled = labelled
        if labelled:
            pred_cls, gt_cls, groups = motion_classes(pred_labels), motion_classes(gt_labels), self.classes
        else:
            pred_cls, gt_cls, groups = np.full(n, _ALL), np.full(m, _ALL), (_ALL,)
        ade, fde = displacement_errors(trajs, gt_trajs_np, mask)
        for name in groups:
            p, g = np.flatnonzero(pred_cls == name), np.flatnonzero(gt_cls == name)
            self._update_class(name, pred_xy[p], scores[p], gt_xy[g], ade[np.ix_(p, g)], fde[np.ix_(p, g)])

    def _update_class(
        self,
        name: str,
        pred_xy: np.ndarray,
        scores: np.ndarray,
        gt_xy: np.ndarray,
        ade: np.ndarray,
        fde: np.ndarray,
    ) -> None:
        s = self.stats.setdefault(name, dict.fromkeys(_COUNTERS, 0.0))
        s["n_gt"] += len(gt_xy)
        det = greedy_match(pred_xy, scores, gt_xy, self.match_threshold)
        s["n_fp"] += int(np.sum(det < 0))
        pairs = np.flatnonzero(det >= 0)
        pair_ade, pair_fde = ade[pairs, det[pairs]], fde[pairs, det[pairs]]
        evaluable = np.isfinite(pair_fde)
        s["n_eval"] += int(evaluable.sum())
        s["sum_ade"] += float(pair_ade[evaluable].sum())
        s["sum_fde"] += float(pair_fde[evaluable].sum())
        s["n_miss"] += int(np.sum(pair_fde[evaluable] > self.miss_threshold))
        traj = greedy_match(pred_xy, scores, gt_xy, self.match_threshold, accept=fde < self.epa_fde_threshold)
        s["n_traj_tp"] += int(np.sum(traj >= 0))

    def _metrics(self, s: dict[str, float]) -> dict[str, float]:
        n_eval, n_gt = s["n_eval"], s["n_gt"]
        return {
            "minADE": s["sum_ade"] / n_eval if n_eval else float("nan"),
            "minFDE": s["sum_fde"] / n_eval if n_eval else float("nan"),
            "MR": s["n_miss"] / n_eval if n_eval else float("nan"),
            "EPA": (s["n_traj_tp"] - self.fp_weight * s["n_fp"]) / n_gt if n_gt else float("nan"),
        }

    def compute(self) -> dict[str, float]:
        """``minADE``, ``minFDE`` (m), ``MR``, ``EPA`` pooled over the classes (counts summed) and, with
        labels, the same per class (``minADE_car``, ``EPA_pedestrian``, ...); NaN where undefined."""
        pooled = {key: sum(s[key] for s in self.stats.values()) for key in _COUNTERS}
        out = self._metrics(pooled)
        if self._labelled:
            for name in self.classes:
                s = self.stats.get(name, dict.fromkeys(_COUNTERS, 0.0))
                out.update({f"{k}_{name}": v for k, v in self._metrics(s).items()})
        return out
