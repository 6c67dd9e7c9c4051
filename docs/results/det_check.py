"""Per-class detection check of a fine-tuned run (docs/results/experiment.md, "Why car AP is 0").

usage: python docs/results/det_check.py RUN CLIPS [SCORE_THRESHOLD] [SPLIT]

For the first CLIPS clips of SPLIT (default val): per class, the ground-truth boxes of the last observed frame, those
on the BEV grid, the decoded predictions, their best score, and the on-grid ground-truth boxes with a prediction of
their class within 2 m.
"""

import sys
from pathlib import Path

import numpy as np
import torch

from driveworld import keys
from driveworld.classes import NUSC_DETECTION_CLASSES
from driveworld.config import apply_overrides
from driveworld.finetune import _val_loader, load_config_text
from driveworld.models.downstream import build_downstream
from driveworld.train.checkpoint import load_checkpoint


def main(run: str, clips: int, threshold: float | None, split: str) -> None:
    torch.set_num_threads(1)
    loaded = load_checkpoint(run)
    cfg = load_config_text(loaded.meta.get("config"), Path(run))
    cfg = apply_overrides(cfg, ["downstream.init=scratch", "data.num_workers=0"])
    model = build_downstream(cfg.model, cfg.downstream)
    model.load_state_dict(loaded.weights, strict=False)
    model.eval()
    head = model.heads["detection"]
    if threshold is not None:
        head.score_threshold = threshold
    _, _, loader = _val_loader(cfg, split, clips)
    g = head.grid
    k = len(NUSC_DETECTION_CLASSES)
    gt, on_grid, pred, best, matched = (np.zeros(k) for _ in range(5))
    with torch.no_grad():
        for batch in loader:
            detections = model.predict(batch)["detections"]
            t = batch[keys.IMAGES].shape[1]
            for b, det in enumerate(detections):
                labels = batch[keys.BOX_LABELS][b, t - 1]
                boxes, labels = batch[keys.BOXES][b, t - 1][labels >= 0], labels[labels >= 0]
                inside = (boxes[:, 0].abs() < g.x_range[1]) & (boxes[:, 1].abs() < g.y_range[1])
                for i in range(k):
                    mine, theirs = labels == i, det.labels == i
                    gt[i] += mine.sum()
                    on_grid[i] += (mine & inside).sum()
                    pred[i] += theirs.sum()
                    if theirs.any():
                        best[i] = max(best[i], float(det.scores[theirs].max()))
                        if (mine & inside).any():
                            dist = torch.cdist(boxes[mine & inside, :2].float(), det.boxes[theirs, :2].float())
                            matched[i] += (dist.min(1).values < 2.0).sum()
    for i, name in enumerate(NUSC_DETECTION_CLASSES):
        print(f"{name:22s} gt {int(gt[i]):4d} on-grid {int(on_grid[i]):4d} pred {int(pred[i]):5d} "
              f"max score {best[i]:.3f} gt matched<2m {int(matched[i])}")


if __name__ == "__main__":
    argv = sys.argv[1:]
    main(argv[0], int(argv[1]), float(argv[2]) if len(argv) > 2 else None, argv[3] if len(argv) > 3 else "val")
