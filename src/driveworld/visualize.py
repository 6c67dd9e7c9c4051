"""``driveworld visualize``: look at what a pre-trained world model sees and imagines (paper supplementary figs.
"show" and "task").

    driveworld visualize runs/pre --data data/tiny --scene scene-0004 --out runs/pre/viz

Writes, for the first clip of the scene (default: the first validation scene, else the first scene):
``occupancy_now.png`` and ``occupancy_future.png`` (ground truth vs
prediction, isometric, Occ3D colours, for the current frame and the last imagined step), ``occupancy_bev.png``,
``occupancy_future.gif`` (current + each imagined step), ``cameras.png`` (six cameras with the ground-truth
boxes), ``prompt_features.png`` (the BEV feature map without and with each task prompt) and, when the run
directory holds a ``metrics.jsonl``, ``curves.png``.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import torch

from driveworld import keys
from driveworld.config import ConfigError, apply_overrides
from driveworld.data import DataError
from driveworld.data.collate import collate_clips
from driveworld.finetune import load_config_text
from driveworld.pretrain import build_model, default_dataset_factory
from driveworld.sim.labels import Grid as VoxelGrid
from driveworld.train.checkpoint import CheckpointError, load_checkpoint

log = logging.getLogger(__name__)


def _clip_of_scene(dataset, scene: str) -> int:
    names = {i: s["name"] for i, s in enumerate(dataset.index.scenes)}
    scene_of = dataset.index.arrays["scene"]
    for k, start in enumerate(dataset.clips):
        if names[int(scene_of[start])] == scene:
            return k
    available = sorted({names[int(scene_of[c])] for c in dataset.clips})
    raise DataError(f"scene {scene!r} has no clip of T + L keyframes in {dataset.index.path}; scenes: {available}")


def visualize(ckpt: str | Path, data: str | None, scene: str | None, out: str | Path) -> list[Path]:
    """Render the figures listed in the module docstring into ``out``; returns the written paths."""
    from driveworld.viz import (
        camera_grid,
        compare_panel,
        denormalize_images,
        draw_boxes_on_images,
        future_gif,
        prompt_feature_panel,
        save_png,
        training_curves,
    )

    loaded = load_checkpoint(ckpt)
    cfg = load_config_text(loaded.meta.get("config"), Path(ckpt))
    if data is not None:
        cfg = apply_overrides(cfg, [f"data.root={data}"])
    model = build_model(cfg)
    model.load_state_dict(loaded.weights)
    model.eval()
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
    v = g.voxel[0]
    grid = VoxelGrid(tuple(g.lo), tuple(lo + n * v for lo, n in zip(g.lo, g.shape, strict=True)), v)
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
    count = int(batch[keys.BOX_COUNT][0, t - 1])
    images = denormalize_images(batch[keys.IMAGES][0, t - 1])
    overlay = draw_boxes_on_images(images, batch[keys.INTRINSICS][0, t - 1].numpy(),
                                   batch[keys.CAM2EGO][0, t - 1].numpy(),
                                   gt_boxes=batch[keys.BOXES][0, t - 1, :count].numpy())
    written.append(save_png(camera_grid(overlay), out / "cameras.png"))
    bev = pred["bev"][0, t - 1]
    panel = {"none": bev}
    if getattr(model, "prompt", None) is not None:
        with torch.no_grad():
            for task in model.prompt.prompts:
                p = model.prompt([task])[0]
                panel[task] = bev + p if p.shape == bev.shape else p
    written.append(save_png(prompt_feature_panel(panel), out / "prompt_features.png"))
    run_dir = loaded.path.parent.parent
    if (run_dir / "metrics.jsonl").is_file():
        written.append(training_curves(run_dir / "metrics.jsonl", out / "curves.png"))
    return written


def cmd_visualize(args: argparse.Namespace) -> int:
    try:
        for path in visualize(args.ckpt, args.data, args.scene, args.out):
            print(path)
    except (ConfigError, DataError, CheckpointError, FileNotFoundError) as err:
        print(f"driveworld: error: {err}", file=sys.stderr)
        return 2
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    v = subparsers.add_parser("visualize", help="occupancy now and imagined, cameras with boxes, prompt features",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    v.add_argument("ckpt", help="pre-training run directory or checkpoint")
    v.add_argument("--data", default=None, help="root/index (default: the run's)")
    v.add_argument("--scene", default=None, help="scene name (default: the first validation clip)")
    v.add_argument("--out", required=True, help="output directory")
    v.set_defaults(func=cmd_visualize)
