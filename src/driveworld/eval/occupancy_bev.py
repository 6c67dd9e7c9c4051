"""Future instance occupancy metrics of UniAD / FIERY: vehicle IoU and video panoptic quality (VPQ).

Sources: FIERY (Hu et al., ICCV 2021), ``fiery/metrics.py`` ``IntersectionOverUnion`` / ``PanopticMetric``,
used unchanged by UniAD (``occ_head_plugin/metrics.py``) with the ranges of UniAD's ``apis/test.py``:
'near' = the central 30 m x 30 m (cells 70:130 of the 200 x 200, 0.5 m grid, i.e. +-15 m around the ego) and
'far' = 100 m x 100 m (the whole grid, +-50 m). UniAD scores the present frame and the future frames its
occupancy head predicts; pass whichever frames are to be scored as the sequence.

Per frame, instance masks (id > 0; 0 is background) are matched with IoU > 0.5 (a unique matching). A match
whose GT instance was matched earlier in the same sequence to a different predicted id is not temporally
consistent and counts as one FN and one FP; GT instances present in the frame and left unmatched are FNs,
predicted ones FPs. Over the dataset, with IoU summed over true positives:
``VPQ = sum IoU / max(TP + FP / 2 + FN / 2, 1)``. IoU is the dataset IoU of the binary vehicle masks
(id > 0), intersections and unions summed over all frames.
"""

from __future__ import annotations

import numpy as np

from driveworld.eval._utils import as_numpy

_IOU_MATCH = 0.5


def center_crop(extent: float, size: int, resolution: float) -> slice:
    """Central slice of ``size`` cells covering ``extent`` metres; ValueError if the grid is smaller."""
    n = int(round(extent / resolution))
    if n > size:
        raise ValueError(f"a {extent} m range needs {n} cells, the grid has {size}")
    start = (size - n) // 2
    return slice(start, start + n)


def instance_iou(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IoU between the instances of one frame.

    pred, gt: (H, W) int instance ids, 0 = background. Returns (gt_ids (G,), pred_ids (P,), iou (G, P)) over
    the ids > 0 present in the frame.
    """
    gt_ids, gt_inv = np.unique(gt, return_inverse=True)
    pred_ids, pred_inv = np.unique(pred, return_inverse=True)
    joint = np.bincount(
        gt_inv.ravel() * len(pred_ids) + pred_inv.ravel(), minlength=len(gt_ids) * len(pred_ids)
    )
    inter = joint.reshape(len(gt_ids), len(pred_ids))
    union = inter.sum(1, keepdims=True) + inter.sum(0, keepdims=True) - inter
    g, p = gt_ids > 0, pred_ids > 0
    return gt_ids[g], pred_ids[p], (inter / np.maximum(union, 1))[np.ix_(g, p)]


class FutureOccupancyMetrics:
    """Accumulator of UniAD's future-occupancy ``IoU_n``, ``IoU_f``, ``VPQ_n`` and ``VPQ_f``.

    resolution: metres per BEV cell; near_extent / far_extent: side (m) of the central square of each range.
    """

    def __init__(self, resolution: float = 0.5, near_extent: float = 30.0, far_extent: float = 100.0) -> None:
        self.resolution = resolution
        self.ranges = {"n": near_extent, "f": far_extent}
        self.reset()

    def reset(self) -> None:
        self.counts = {
            key: dict.fromkeys(("inter", "union", "iou", "tp", "fp", "fn"), 0.0) for key in self.ranges
        }

    def update(self, pred_instance: np.ndarray, gt_instance: np.ndarray) -> None:
        """Add one sequence (T, H, W) or a batch (B, T, H, W) of instance-id maps (0 = background).

        Ids must identify the same instance across the T frames of a sequence (temporal consistency is
        checked within each sequence only).
        """
        pred, gt = as_numpy(pred_instance, np.int64), as_numpy(gt_instance, np.int64)
        if pred.shape != gt.shape or pred.ndim not in (3, 4):
            raise ValueError(f"expected matching (B,) T, H, W id maps, got {pred.shape} and {gt.shape}")
        if pred.ndim == 3:
            pred, gt = pred[None], gt[None]
        h, w = gt.shape[-2:]
        for key, extent in self.ranges.items():
            rows, cols = center_crop(extent, h, self.resolution), center_crop(extent, w, self.resolution)
            for b in range(len(gt)):
                self._update_sequence(self.counts[key], pred[b][:, rows, cols], gt[b][:, rows, cols])

    @staticmethod
    def _update_sequence(c: dict[str, float], pred: np.ndarray, gt: np.ndarray) -> None:
        c["inter"] += int(np.sum((pred > 0) & (gt > 0)))
        c["union"] += int(np.sum((pred > 0) | (gt > 0)))
        mapping: dict[int, int] = {}  # GT id -> predicted id of its latest match in this sequence
        for t in range(len(gt)):
            gt_ids, pred_ids, iou = instance_iou(pred[t], gt[t])
            matched_gt, matched_pred = np.nonzero(iou > _IOU_MATCH)
            for gi, pi in zip(matched_gt, matched_pred, strict=True):
                g, p = int(gt_ids[gi]), int(pred_ids[pi])
                if mapping.get(g, p) != p:
                    c["fn"] += 1
                    c["fp"] += 1
                else:
                    c["tp"] += 1
                    c["iou"] += float(iou[gi, pi])
                mapping[g] = p
            c["fn"] += len(gt_ids) - len(matched_gt)
            c["fp"] += len(pred_ids) - len(matched_pred)

    def compute(self) -> dict[str, float]:
        """``IoU_n``, ``IoU_f`` (NaN while no vehicle was seen) and ``VPQ_n``, ``VPQ_f``, all in [0, 1]."""
        out = {}
        for key, c in self.counts.items():
            out[f"IoU_{key}"] = c["inter"] / c["union"] if c["union"] else float("nan")
            out[f"VPQ_{key}"] = c["iou"] / max(c["tp"] + c["fp"] / 2 + c["fn"] / 2, 1.0)
        return out
