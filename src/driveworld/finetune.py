"""``driveworld finetune`` and ``driveworld evaluate``: downstream tasks on the pre-trained encoder (paper Sec. 3.6).

    driveworld finetune --preset cpu --data data/small --init runs/pre --tasks all --out runs/ft
    driveworld finetune --preset cpu --data data/small --init scratch --fraction 0.75 --out runs/ft75
    driveworld evaluate runs/ft                      # eval.json + eval.md (paper Tabs. 3-8 layout)
    driveworld evaluate runs/ft --format nuscenes --out runs/ft/results_nusc.json   # + the nuScenes submission

``--init`` is "scratch", a DriveWorld or single-frame-occupancy run directory / checkpoint, or a file from
``driveworld export-encoder``; only the encoder and the Task Prompt network transfer (the log lists loaded,
missing and unexpected keys). ``--fraction F`` fine-tunes on the clips of a seeded F share of the train scenes
(paper Tab. 2). Logging, checkpoints, resume and torchrun work as for ``driveworld pretrain``.
"""

from __future__ import annotations

import argparse
import logging
import math
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from driveworld.commands import add_run_arguments, eval_split, fail, run_training_command
from driveworld.config import ConfigError, RunConfig, apply_overrides, load_config
from driveworld.data import DataError
from driveworld.data.collate import collate_clips
from driveworld.data.index import ClipIndex
from driveworld.eval.downstream import evaluate, markdown_tables
from driveworld.models.downstream import TASKS, DownstreamModel, build_downstream
from driveworld.models.weights import check_initialisation
from driveworld.train import rng
from driveworld.train.checkpoint import (
    CheckpointError,
    atomic_write,
    atomic_write_json,
    check_weights,
    find_latest,
    load_checkpoint,
)
from driveworld.train.compat import check_index, index_file, resolve_run
from driveworld.train.distributed import barrier, init_distributed, shutdown
from driveworld.train.loop import train
from driveworld.train.rundir import open_run_dir
from driveworld.train.schedule import resolve_steps

log = logging.getLogger(__name__)


def downstream_dataset(cfg: RunConfig, split: str) -> Dataset:
    """Clips of ``split`` with everything the heads need: boxes for T+L frames, ego and agent futures and, for
    the mapping task only, BEV map rasters over the model's BEV grid; for "train", only the scenes kept by
    ``downstream.fraction``.

    No task reads occupancy labels (the occupancy task's targets are future vehicle instances drawn from the
    boxes, ``heads.occupancy.future_instances``), so an index built with ``--occ none`` serves every task; only
    mapping reads maps (motion and planning use the boxes' and the ego's futures)."""
    from driveworld.data.dataset import ClipDataset
    from driveworld.data.maps import MapMissing

    d, grid = cfg.data, cfg.model.grid
    if d.extra_train:
        raise ConfigError("data.extra_train adds pre-training data; fine-tuning reads --data's train split alone")
    map_size = (cfg.downstream.map_size or (grid.ny, grid.nx)) if "mapping" in cfg.downstream.tasks else None
    try:
        dataset = ClipDataset(index_file(d.root), T=d.observe_steps, L=d.imagine_steps, stride=d.stride,
                              image_size=d.image_size, augment=False, split=split, seed=cfg.train.seed,
                              map_size=map_size, label_cache_mb=d.label_cache_mb, occupancy=False,
                              cameras=d.cameras or None,
                              map_range=(grid.x_range[0], grid.y_range[0], grid.x_range[1], grid.y_range[1]))
    except MapMissing as err:
        raise DataError(f"the mapping task needs a BEV map of every location: {err}; fine-tune without maps by "
                        "leaving mapping out of --tasks") from None
    if split == "train":
        keep_fraction(dataset, cfg.downstream.fraction, cfg.train.seed)
    return dataset


def kept_scenes(fraction: float, scenes: int) -> int:
    """How many of ``scenes`` a ``fraction`` keeps (``keep_fraction``): at least one, rounded up."""
    return max(1, math.ceil(fraction * scenes))


def keep_fraction(dataset, fraction: float, seed: int) -> None:
    """Keep the clips of a seeded ``fraction`` of the dataset's scenes (whole scenes: clips of one scene overlap,
    so splitting inside a scene would leak). At least one scene is kept."""
    if not 0.0 < fraction <= 1.0:
        raise ConfigError(f"downstream.fraction must be in (0, 1], got {fraction}")
    scene_of = dataset.index.arrays["scene"]
    scenes = sorted({int(scene_of[c]) for c in dataset.clips})
    n = kept_scenes(fraction, len(scenes))
    kept = {scenes[i] for i in np.random.default_rng(seed).permutation(len(scenes))[:n]}
    dataset.clips = [c for c in dataset.clips if int(scene_of[c]) in kept]
    log.info("fine-tuning on %d of %d train scenes (fraction %.2f): %d clips", n, len(scenes), fraction,
             len(dataset.clips))


def _val_loader(cfg: RunConfig, split: str, max_clips: int = 0) -> tuple[str, int, DataLoader]:
    """(split, clip count, loader) over the first ``max_clips`` clips (0: all) of ``split``; the train split,
    with a warning, where ``split`` has no clip (a small simulated root)."""
    split, dataset = eval_split(lambda s: downstream_dataset(cfg, s), split)
    n = len(dataset) if max_clips == 0 else min(max_clips, len(dataset))
    loader = DataLoader(dataset, batch_size=cfg.data.batch_size, sampler=range(n), collate_fn=collate_clips,
                        num_workers=cfg.data.num_workers)
    return split, n, loader


def _score(model: DownstreamModel, cfg: RunConfig, split: str, **options) -> dict[str, float]:
    """``evaluate`` on ``split``; it moves each batch to the model's device and restores the model's mode.
    options: more ``evaluate`` arguments (run_evaluate's nuScenes format)."""
    split, n, loader = _val_loader(cfg, split)
    options.setdefault("attribute_names", loader.dataset.index.attribute_names)  # what BOX_ATTRIBUTES indexes
    with torch.no_grad():
        metrics = evaluate(model, loader, cfg.downstream.tasks, **options)
    return {"split": split, "clips": n, **metrics}


class PeriodicEvaluator:
    """The training loop's evaluator for ``train.eval_every``: the downstream metrics (``eval.downstream.evaluate``)
    of the first ``train.eval_clips`` val clips (0: all), logged as ``eval/<metric>`` in metrics.jsonl and
    TensorBoard. The loader is built on first use, so a run that never evaluates midway builds none."""

    def __init__(self, cfg: RunConfig) -> None:
        self.cfg = cfg
        self.loader: DataLoader | None = None

    def __call__(self, model: DownstreamModel) -> dict[str, float]:
        if self.loader is None:
            _, _, self.loader = _val_loader(self.cfg, "val", self.cfg.train.eval_clips)
        return evaluate(model, self.loader, self.cfg.downstream.tasks,
                        attribute_names=self.loader.dataset.index.attribute_names)


def _write_eval(out_dir: Path, metrics: dict, title: str) -> None:
    atomic_write_json(out_dir / "eval.json", metrics)
    numeric = {k: v for k, v in metrics.items() if isinstance(v, float)}
    atomic_write(out_dir / "eval.md", (markdown_tables(numeric, title) + "\n").encode())


def run_finetune(cfg: RunConfig, out_dir: Path, resume: bool = False) -> dict:
    """Fine-tune the downstream model as ``cfg`` says into ``out_dir``; evaluate on "val" at the end. The model's
    grid and camera count come from the ``data.root`` index first (``train.compat.resolve_run``)."""
    check_initialisation(cfg.model.encoder, cfg.downstream.init)  # a config error: before anything reads the data
    cfg = resolve_run(cfg)
    out_dir = Path(out_dir)
    env = init_distributed(cfg.train.device)
    try:
        dataset = downstream_dataset(cfg, "train")
        cfg, _ = resolve_steps(cfg, len(dataset), env.world_size)  # train.epochs -> steps, into config.yaml
        cfg = open_run_dir(cfg, out_dir, resume, env.is_main)
        # A resumed run's own checkpoint holds every weight: --init is not read again (the pre-training run may
        # have written or pruned checkpoints since, and its file may be gone). The model is built as from
        # scratch, which draws the same initial weights and RNG stream, then train() loads the checkpoint.
        resuming = resume and find_latest(out_dir / "checkpoints") is not None
        init = cfg.downstream.init
        build = cfg.downstream
        if resuming:
            build = apply_overrides(cfg, ["downstream.init=scratch"]).downstream
        elif init != "scratch" and Path(init).is_dir():  # a run directory: its latest complete checkpoint
            build = apply_overrides(cfg, [f"downstream.init={init_checkpoint(init)}"]).downstream
        rng.seed_all(cfg.train.seed)
        model = build_downstream(cfg.model, build)
        result = train(model, dataset, collate_clips, cfg, out_dir, env=env, resume=resume, epoch_keys=True,
                       evaluate=PeriodicEvaluator(cfg), name="finetune")
        metrics: dict = {}
        if result.status == "completed" and env.is_main:
            metrics = {"step": result.step, **_score(model, cfg, "val")}
            _write_eval(out_dir, metrics, f"{Path(cfg.downstream.init).name or 'scratch'} init, {out_dir.name}")
        barrier(env)
    finally:
        shutdown(env)
    return {"rank": env.rank, "status": result.status, "step": result.step, "eval": metrics, "out_dir": str(out_dir)}


def init_checkpoint(run: str | Path) -> Path:
    """The checkpoint a ``--init RUN_DIR`` fine-tuning starts from: RUN's latest complete one."""
    found = find_latest(Path(run))
    if found is None:
        raise CheckpointError(f"--init {run}: no complete checkpoint in that run directory (a pre-training run "
                              "writes them to checkpoints/)")
    return found


def _nuscenes_options(cfg: RunConfig, results: Path) -> dict:
    """``evaluate`` options of the nuScenes format: the devkit database of the index's root, the submission
    file, whole scenes (the file the devkit's command line takes), whole-scene tracks."""
    from driveworld.data.index import ClipIndex
    from driveworld.eval.submission import open_nuscenes

    index = ClipIndex.load(index_file(cfg.data.root))
    meta = index.meta
    nusc = None
    if meta.get("format", "nuscenes") == "nuscenes" and meta.get("version"):
        nusc = open_nuscenes(index.dataroot, meta["version"])
    if nusc is None:
        raise DataError(f"{index.path}: --format nuscenes needs a root the nuScenes devkit opens; dataroot "
                        f"{index.dataroot} with version {meta.get('version')!r} (format {meta.get('format')!r}) "
                        "does not")
    names = meta.get("attribute_names") or ()
    return {"nusc": nusc, "results_path": results, "whole_scenes": True, "tracking_sequence": "scene",
            "attribute_names": names}


def run_evaluate(ckpt: str | Path, data: str | None = None, out: str | Path | None = None,
                 split: str = "val", fmt: str = "driveworld") -> dict:
    """Score a fine-tuned run (directory or checkpoint) on ``split``; writes eval.json / eval.md to ``out``
    (default: the run directory).

    fmt "nuscenes": ``out`` is the submission file (default ``<run>/results_nusc.json``; tracking, when scored,
    goes to ``<stem>_tracking.json``) and eval.json / eval.md go beside it. Detection is then scored by the
    devkit on every keyframe of the evaluated scenes, samples without a clip counting as no detections, so
    eval.json's mAP / NDS equal ``python -m nuscenes.eval.detection.evaluate`` on that file for a split of
    those scenes; tracking is scored over whole scenes ("scene" sequences)."""
    if fmt not in ("driveworld", "nuscenes"):
        raise ConfigError(f"--format must be 'driveworld' or 'nuscenes', got {fmt!r}")
    loaded = load_checkpoint(ckpt)
    cfg = load_config_text(loaded.meta.get("config"), Path(ckpt))
    if data is not None:
        cfg = apply_overrides(cfg, [f"data.root={data}"])
    cfg = apply_overrides(cfg, ["downstream.init=scratch"])
    index = ClipIndex.load(index_file(cfg.data.root))
    check_index(cfg, index)  # the model's grid is the one it was trained on
    splits = sorted({scene["split"] for scene in index.scenes})
    # Before the model is built. An unknown name is never scored as train; only the default "val" keeps the
    # fallback to train (with a warning) of a small simulated root without val clips.
    if split not in splits and split != "val":
        raise ConfigError(f"--split {split!r}: {index.path} has no such split; its splits are {splits}")
    model = build_downstream(cfg.model, cfg.downstream)
    check_weights(loaded, model.state_dict(), "a fine-tuned downstream model of its configuration")
    model.load_state_dict(loaded.weights)
    run_dir = loaded.path.parent.parent
    options, out_dir = {}, Path(out) if out is not None else run_dir
    if fmt == "nuscenes":
        results = Path(out) if out is not None else run_dir / "results_nusc.json"
        options, out_dir = _nuscenes_options(cfg, results), results.parent
    out_dir.mkdir(parents=True, exist_ok=True)
    metrics = {"checkpoint": str(loaded.path), "step": loaded.step, **_score(model, cfg, split, **options)}
    if fmt == "nuscenes":
        metrics["results"] = str(options["results_path"])
    _write_eval(out_dir, metrics, f"step {loaded.step}")
    return metrics


def load_config_text(text: str | None, ckpt: Path) -> RunConfig:
    """The run configuration stored with a checkpoint, else the run directory's config.yaml. A run saved before
    ``downstream.temporal`` existed was single-frame: its config gets ``temporal=false``, not today's default."""
    if text:
        from driveworld.config import from_yaml

        return _as_saved(from_yaml(text), text)
    for candidate in (ckpt / "config.yaml", ckpt.parent / "config.yaml", ckpt.parent.parent / "config.yaml"):
        if candidate.is_file():
            return _as_saved(load_config(candidate), candidate.read_text())
    raise CheckpointError(f"{ckpt}: no configuration stored with the checkpoint and no config.yaml beside it")


def _as_saved(cfg: RunConfig, text: str) -> RunConfig:
    import yaml

    stored = (yaml.safe_load(text) or {}).get("downstream")
    if isinstance(stored, dict) and "temporal" not in stored:
        log.info("the run's configuration predates downstream.temporal: loading it as the single-frame model")
        return apply_overrides(cfg, ["downstream.temporal=false"])
    return cfg


# --- command line ------------------------------------------------------------------------------------------
def cmd_finetune(args: argparse.Namespace) -> int:
    tasks = TASKS if args.tasks == "all" else tuple(t.strip() for t in args.tasks.split(",") if t.strip())
    unknown = sorted(set(tasks) - set(TASKS))
    if unknown:
        return fail(ConfigError(f"--tasks: unknown {unknown}; choose from {', '.join(TASKS)} or 'all'"), 2)
    args.overrides = [f"downstream.tasks=[{','.join(tasks)}]", f"downstream.init={args.init}",
                      f"downstream.fraction={args.fraction}"] + list(args.overrides)
    return run_training_command(args, "finetune", lambda cfg, out, resume: run_finetune(cfg, out, resume=resume),
                                (ValueError,))


def cmd_evaluate(args: argparse.Namespace) -> int:
    try:
        metrics = run_evaluate(args.ckpt, args.data, args.out, args.split, args.format)
    except (ConfigError, DataError, CheckpointError, FileNotFoundError, ValueError) as err:
        return fail(err, 2)
    print(markdown_tables({k: v for k, v in metrics.items() if isinstance(v, float)}))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``finetune`` and ``evaluate`` to the ``driveworld`` command's subparsers."""
    p = subparsers.add_parser("finetune", help="fine-tune the pre-trained encoder on downstream tasks",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_run_arguments(p)
    p.add_argument("--init", default="scratch", help="'scratch', a pre-training run/checkpoint, or an encoder file")
    p.add_argument("--tasks", default="all", help=f"'all' or a comma list of {', '.join(TASKS)}")
    p.add_argument("--fraction", type=float, default=1.0, help="share of the train scenes to fine-tune on")
    p.set_defaults(func=cmd_finetune)
    e = subparsers.add_parser("evaluate", help="score a fine-tuned run with the field's metrics",
                              description="example: driveworld evaluate runs/ft --split val")
    e.add_argument("ckpt", help="fine-tuning run directory or checkpoint")
    e.add_argument("--data", default=None, help="score on this root/index instead of the run's")
    e.add_argument("--out", default=None, help="where eval.json / eval.md go (default: the run directory); with "
                   "--format nuscenes, the submission file (default RUN/results_nusc.json), eval.json beside it")
    e.add_argument("--split", default="val")
    e.add_argument("--format", default="driveworld", choices=("driveworld", "nuscenes"),
                   help="nuscenes: also write the standard nuScenes submission file, scored by the devkit")
    e.set_defaults(func=cmd_evaluate)
