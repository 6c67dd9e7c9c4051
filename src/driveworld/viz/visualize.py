"""``driveworld visualize``: look at what a pre-trained world model sees and imagines (paper supplementary figs.
"show" and "task"), and at what a fine-tuned detector finds.

    driveworld visualize runs/pre --data data/tiny --scene scene-0004 --out runs/pre/viz
    driveworld visualize runs/pre --detections runs/ft --score-threshold 0.3 --out runs/pre/viz

Writes, for the first clip of the scene (default: the first validation scene, else the first scene):
``occupancy_now.png`` and ``occupancy_future.png`` (ground truth vs
prediction, isometric, Occ3D colours, for the current frame and the last imagined step), ``occupancy_bev.png``,
``occupancy_future.gif`` (current + each imagined step), ``cameras.png`` (six cameras with the ground-truth
boxes), ``boxes_bev.png`` (the boxes from above, over the ground-truth occupancy), ``prompt_features.png`` (the
BEV feature map without and with each task prompt) and, when the run directory holds a ``metrics.jsonl``,
``curves.png``. With ``--detections FT_RUN`` (a ``driveworld finetune`` run with the detection task, on the
same camera setup) the detections of its model on the last observed frame with a score of at least
``--score-threshold`` (at most the ``--top-k`` best) are drawn in red next to the green ground truth in
``cameras.png`` and ``boxes_bev.png``, and the fine-tuning run's ``metrics.jsonl`` is plotted into
``curves_finetune.png``.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path

import numpy as np
import torch

from driveworld import keys
from driveworld.config import ConfigError, RunConfig, apply_overrides
from driveworld.core import NUSCENES_VEHICLE, Vehicle, VoxelGrid
from driveworld.data import DataError
from driveworld.data.collate import collate_clips
from driveworld.finetune import load_config_text
from driveworld.models.downstream import DownstreamModel, build_downstream
from driveworld.pretrain import build_model, default_dataset_factory
from driveworld.train.checkpoint import CheckpointError, check_weights, load_checkpoint

log = logging.getLogger(__name__)


def _clip_of_scene(dataset, scene: str) -> int:
    names = {i: s["name"] for i, s in enumerate(dataset.index.scenes)}
    scene_of = dataset.index.arrays["scene"]
    for k, start in enumerate(dataset.clips):
        if names[int(scene_of[start])] == scene:
            return k
    available = sorted({names[int(scene_of[c])] for c in dataset.clips})
    raise DataError(f"scene {scene!r} has no clip of T + L keyframes in {dataset.index.path}; scenes: {available}")


DEFAULT_SCORE_THRESHOLD = 0.3
CAMERA_TILE_WIDTH = 352  # px: narrower camera images are enlarged by a whole factor to at least this width
# Bookkeeping in metrics.jsonl that is not worth a training curve.
_NOT_CURVES = {"epoch", "position", "skipped_steps", "clips_per_s"}


def load_detector(path: str | Path, like: RunConfig) -> tuple[DownstreamModel, Path]:
    """The detection part of a fine-tuned run (directory or checkpoint) -> (model in eval mode, run directory).

    Only the encoder, the prompt network and the detection head are built; the run's other heads are ignored.
    ``like`` is the pre-training configuration whose clips the detector will see: the cameras must match.
    """
    loaded = load_checkpoint(path)
    if not any(k.startswith("heads.detection.") for k in loaded.weights):
        raise CheckpointError(f"{loaded.path} has no detection head: --detections takes a `driveworld finetune` run "
                              "with the detection task")
    cfg = load_config_text(loaded.meta.get("config"), Path(path))
    cfg = apply_overrides(cfg, ["downstream.init=scratch", "downstream.tasks=[detection]"])
    for name in ("image_size", "num_cameras", "observe_steps"):
        ours, theirs = getattr(cfg.model, name), getattr(like.model, name)
        if tuple(np.atleast_1d(ours)) != tuple(np.atleast_1d(theirs)):
            raise ConfigError(f"--detections {path}: its model.{name} is {ours}, the visualised run's is {theirs}")
    model = build_downstream(cfg.model, cfg.downstream)
    model.heads["detection"].score_threshold = 0.0  # ``predicted_boxes`` applies the caller's threshold
    others = tuple({".".join(k.split(".")[:2]) + "." for k in loaded.weights if k.startswith("heads.")}
                   - {"heads.detection."})  # the run's other heads are not built
    check_weights(loaded, model.state_dict(), "its configuration's detector", ignore=others)
    model.load_state_dict(loaded.weights, strict=False)
    return model.eval(), loaded.path.parent.parent


def predicted_boxes(model: DownstreamModel, batch: dict, threshold: float,
                    top_k: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Detections of clip 0's last observed frame with score >= ``threshold``, at most the ``top_k`` best (all
    when None): boxes (K, 9), scores (K,), best first."""
    with torch.no_grad():
        det = model.predict(batch)["detections"][0]
    order = torch.argsort(det.scores, descending=True)
    order = order[det.scores[order] >= threshold][:top_k]
    return det.boxes[order].double().numpy(), det.scores[order].double().numpy()


def prediction_note(threshold: float, top_k: int | None) -> str:
    """How the drawn detections were chosen, for the figures' colour key."""
    return (f"top {top_k}, " if top_k is not None else "") + f"score >= {threshold:.2f}"


def box_figures(batch: dict, occ_gt: np.ndarray, grid: VoxelGrid, pred: np.ndarray | None, note: str,
                out: Path, vehicle: Vehicle = NUSCENES_VEHICLE) -> list[Path]:
    """``cameras.png`` and ``boxes_bev.png`` of clip 0's last observed frame: GT boxes (rows with a label >= 0)
    and, unless ``pred`` is None, the predicted (K, 9) boxes; ``occ_gt`` (X, Y, Z) on ``grid`` underlies the BEV,
    with ``vehicle``'s footprint."""
    from driveworld.viz import bev_box_plot, bev_view, box_key, camera_grid, denormalize_images, draw_boxes_on_images
    from driveworld.viz.canvas import resize, save_png, titled, vstack

    t = batch[keys.IMAGES].shape[1]
    labels = batch[keys.BOX_LABELS][0, t - 1] if keys.BOX_LABELS in batch else None
    gt = batch[keys.BOXES][0, t - 1]
    gt = (gt[labels >= 0] if labels is not None else gt[: int(batch[keys.BOX_COUNT][0, t - 1])]).double().numpy()
    images = denormalize_images(batch[keys.IMAGES][0, t - 1])
    # Small camera images (the demo's are 64 x 176) are enlarged before drawing, so the boxes stay thin and sharp.
    zoom = max(1, math.ceil(CAMERA_TILE_WIDTH / images.shape[2]))
    intrinsics = batch[keys.INTRINSICS][0, t - 1].double().numpy().copy()
    if zoom > 1:
        images = np.stack([resize(im, (im.shape[0] * zoom, im.shape[1] * zoom), nearest=False) for im in images])
        intrinsics[:, :2] *= zoom
    overlay = draw_boxes_on_images(images, intrinsics, batch[keys.CAM2EGO][0, t - 1].numpy(), gt_boxes=gt,
                                   pred_boxes=pred)
    cams = camera_grid(overlay)
    scale = max(1, round(400 / max(grid.shape[:2])))
    bev = bev_box_plot(gt, pred, grid=grid, scale=scale,
                       background=bev_view(occ_gt, scale=scale, grid=grid, vehicle=vehicle), vehicle=vehicle)
    pred_count = None if pred is None else len(pred)
    return [save_png(vstack([cams, box_key(cams.shape[1], len(gt), pred_count, note)], gap=0),
                     out / "cameras.png"),
            save_png(vstack([titled(bev, "boxes from above"), box_key(bev.shape[1], len(gt), pred_count, note)],
                            gap=0), out / "boxes_bev.png")]


def visualize(ckpt: str | Path, data: str | None, scene: str | None, out: str | Path,
              detections: str | Path | None = None, score_threshold: float = DEFAULT_SCORE_THRESHOLD,
              top_k: int | None = None) -> list[Path]:
    """Render the figures listed in the module docstring into ``out``; returns the written paths."""
    from driveworld.viz import compare_panel, future_gif, prompt_feature_panel, read_curves, save_png, training_curves

    loaded = load_checkpoint(ckpt)
    if any(k.startswith("heads.") for k in loaded.weights):
        raise CheckpointError(f"{loaded.path} is a fine-tuning run: pass the pre-training run as CKPT and this one "
                              "as --detections")
    cfg = load_config_text(loaded.meta.get("config"), Path(ckpt))
    if data is not None:
        cfg = apply_overrides(cfg, [f"data.root={data}"])
    model = build_model(cfg)
    check_weights(loaded, model.state_dict(), "the pre-training model of its configuration")
    model.load_state_dict(loaded.weights)
    model.eval()
    detector = load_detector(detections, cfg) if detections is not None else None
    from driveworld.data.dataset import ClipDataset

    d = cfg.data
    dataset = ClipDataset(default_dataset_factory(cfg, "train").index.path, T=d.observe_steps, L=d.imagine_steps,
                          image_size=d.image_size, occ_size=d.occ_size)
    if scene is None:  # the first validation scene, else the first scene
        val = [s["name"] for s in dataset.index.scenes if s["split"] == "val"]
        scene = val[0] if val else dataset.index.scenes[int(dataset.index.arrays["scene"][dataset.clips[0]])]["name"]
    index = _clip_of_scene(dataset, scene)
    batch = collate_clips([dataset[index]])
    with torch.no_grad():
        pred = model.predict(batch)
    t = batch[keys.IMAGES].shape[1]
    occ_pred = pred["occupancy"][0].argmax(1).numpy()  # (T+L, X, Y, Z)
    occ_gt, mask = batch[keys.OCC][0].numpy(), batch[keys.OCC_MASK_CAMERA][0].numpy()
    # The renders take cubic voxels; the presets' grids are cubic (cpu: 0.8 m) except debug's, drawn stretched.
    g = dataset.grid
    v = g.voxel_size[0]
    grid = VoxelGrid(g.name, tuple(g.lo), tuple(lo + n * v for lo, n in zip(g.lo, g.shape, strict=True)), g.shape)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ahead = 0.5 * (len(occ_gt) - t)  # keyframes are 0.5 s apart
    written = [
        save_png(compare_panel(occ_gt[t - 1], occ_pred[t - 1], mask=mask[t - 1], grid=grid), out / "occupancy_now.png"),
        save_png(compare_panel(occ_gt[-1], occ_pred[-1], titles=("ground truth", f"imagined +{ahead:.1f} s"),
                               mask=mask[-1], grid=grid), out / "occupancy_future.png"),
        save_png(compare_panel(occ_gt[t - 1], occ_pred[t - 1], view="bev", grid=grid), out / "occupancy_bev.png"),
        future_gif(occ_gt[t - 1:], occ_pred[t - 1:], out / "occupancy_future.gif", mask_seq=mask[t - 1:], grid=grid),
    ]
    boxes = predicted_boxes(detector[0], batch, score_threshold, top_k)[0] if detector is not None else None
    written += box_figures(batch, occ_gt[t - 1], grid, boxes, prediction_note(score_threshold, top_k), out,
                           dataset.index.vehicle)
    bev = pred["bev"][0, t - 1]
    panel = {"none": bev}
    if getattr(model, "prompt", None) is not None:
        with torch.no_grad():
            for task in model.prompt.prompts:
                p = model.prompt([task])[0]
                panel[task] = bev + p if p.shape == bev.shape else p
    written.append(save_png(prompt_feature_panel(panel), out / "prompt_features.png"))
    runs = [(loaded.path.parent.parent, "curves.png")]
    if detector is not None:
        runs.append((detector[1], "curves_finetune.png"))
    for run_dir, name in runs:
        if (run_dir / "metrics.jsonl").is_file():
            series = read_curves(run_dir / "metrics.jsonl")
            names = sorted((k for k in series if k not in _NOT_CURVES), key=lambda k: (k != "loss", k))
            if not series:  # a damaged or emptied log: the other figures stand without its curves
                log.warning("%s holds no numeric metrics: %s not drawn", run_dir / "metrics.jsonl", name)
                continue
            written.append(training_curves(run_dir / "metrics.jsonl", out / name, keys=names or None))
    return written


def cmd_visualize(args: argparse.Namespace) -> int:
    try:
        for path in visualize(args.ckpt, args.data, args.scene, args.out, args.detections, args.score_threshold,
                              args.top_k):
            print(path)
    except (ConfigError, DataError, CheckpointError, FileNotFoundError) as err:
        print(f"driveworld: error: {err}", file=sys.stderr)
        return 2
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    v = subparsers.add_parser("visualize", help="occupancy now and imagined, cameras with GT / predicted boxes, "
                              "prompt features",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    v.add_argument("ckpt", help="pre-training run directory or checkpoint")
    v.add_argument("--data", default=None, help="root/index (default: the run's)")
    v.add_argument("--scene", default=None, help="scene name (default: the first validation clip)")
    v.add_argument("--out", required=True, help="output directory")
    v.add_argument("--detections", default=None, metavar="FT_RUN",
                   help="a fine-tuning run (directory or checkpoint) whose detections are drawn next to the GT boxes")
    v.add_argument("--score-threshold", type=float, default=DEFAULT_SCORE_THRESHOLD,
                   help=f"draw detections scoring at least this (default {DEFAULT_SCORE_THRESHOLD})")
    v.add_argument("--top-k", type=int, default=None, help="draw at most the K best-scoring detections")
    v.set_defaults(func=cmd_visualize)
