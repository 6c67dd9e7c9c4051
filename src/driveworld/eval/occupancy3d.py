"""3D semantic occupancy metrics of the Occ3D-nuScenes benchmark: mIoU over the 17 semantic classes and IoU.

Source: Occ3D (Tian et al., NeurIPS 2023) and the CVPR 2023 3D Occupancy Prediction Challenge,
``utils/metric_util.py`` ``Metric_mIoU``: an 18 x 18 confusion matrix (rows GT, columns prediction) is
summed over the dataset from the voxels inside the camera visibility mask (``use_image_mask=True``), GT labels
outside [0, 18) (e.g. 255) being ignored; per-class ``IoU = diag / (row sum + column sum - diag)`` and
``mIoU = nanmean`` over classes 0..16 ('others' ... 'vegetation'), 'free' (17) excluded. The geometric
``occ_iou`` (occupied vs free, as the SurroundOcc / OpenOccupancy "IoU") is read off the same matrix:
occupied = any class but 'free'.
"""

from __future__ import annotations

import numpy as np

from driveworld.classes import FREE, NUM_OCC_CLASSES, OCC3D_CLASSES
from driveworld.eval._utils import as_numpy


class OccupancyMetrics:
    """Accumulator of Occ3D ``occ_miou``, ``occ_iou`` and per-class ``occ_IoU_<class>``.

    num_classes: labels 0 .. num_classes - 1 with ``free_index`` the empty class (Occ3D: 18 and 17).
    """

    def __init__(self, num_classes: int = NUM_OCC_CLASSES, free_index: int = FREE) -> None:
        if not 0 <= free_index < num_classes:
            raise ValueError("free_index must be a class index")
        self.num_classes = num_classes
        self.free_index = free_index
        self.reset()

    def reset(self) -> None:
        self.hist = np.zeros((self.num_classes, self.num_classes), np.int64)

    def update(self, pred: np.ndarray, gt: np.ndarray, mask_camera: np.ndarray | None = None) -> None:
        """Add one sample (X, Y, Z) or a batch (B, X, Y, Z).

        pred: int class ids in [0, num_classes) (argmax of the logits); gt: int class ids, values outside
        [0, num_classes) are ignored; mask_camera: bool, same shape (``keys.OCC_MASK_CAMERA``), the voxels to
        score (Occ3D's protocol); every voxel when omitted.
        """
        pred, gt = as_numpy(pred, np.int64), as_numpy(gt, np.int64)
        if pred.shape != gt.shape:
            raise ValueError(f"prediction {pred.shape} and GT {gt.shape} differ")
        if mask_camera is not None:
            mask = as_numpy(mask_camera, bool)
            if mask.shape != gt.shape:
                raise ValueError(f"mask {mask.shape} and GT {gt.shape} differ")
            pred, gt = pred[mask], gt[mask]
        keep = (gt >= 0) & (gt < self.num_classes)
        pred, gt = pred[keep], gt[keep]
        if pred.size and (pred.min() < 0 or pred.max() >= self.num_classes):
            raise ValueError(f"predicted class ids must be in [0, {self.num_classes})")
        n = self.num_classes
        self.hist += np.bincount(n * gt + pred, minlength=n * n).reshape(n, n)

    def compute(self) -> dict[str, float]:
        """``occ_miou``, ``occ_iou`` and ``occ_IoU_<class>`` for every class but 'free', in [0, 1] (Occ3D
        prints x 100); a class absent from both GT and prediction has IoU NaN and is left out of the mean."""
        hist = self.hist.astype(np.float64)
        diag = np.diag(hist)
        with np.errstate(invalid="ignore", divide="ignore"):
            iou = diag / (hist.sum(1) + hist.sum(0) - diag)
        semantic = [c for c in range(self.num_classes) if c != self.free_index]
        out = {
            "occ_miou": float(np.nanmean(iou[semantic])) if np.isfinite(iou[semantic]).any() else float("nan")
        }
        occupied = np.ones(self.num_classes, bool)
        occupied[self.free_index] = False
        tp = hist[np.ix_(occupied, occupied)].sum()
        fp_fn = hist[np.ix_(~occupied, occupied)].sum() + hist[np.ix_(occupied, ~occupied)].sum()
        out["occ_iou"] = float(tp / (tp + fp_fn)) if tp + fp_fn else float("nan")
        names = (
            OCC3D_CLASSES
            if self.num_classes == NUM_OCC_CLASSES
            else [str(c) for c in range(self.num_classes)]
        )
        out.update({f"occ_IoU_{names[c]}": float(iou[c]) for c in semantic})
        return out
