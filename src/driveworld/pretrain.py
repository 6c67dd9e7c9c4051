"""``driveworld pretrain`` and ``driveworld export-encoder``.

    driveworld pretrain --preset cpu --data data/tiny --out runs/pre --steps 2000 --set train.lr=1e-4
    driveworld pretrain --preset cpu --data data/tiny --out runs/pre --resume        # continue after a stop
    torchrun --standalone --nproc_per_node 8 -m driveworld.pretrain --preset paper --data IDX --out runs/paper
    driveworld export-encoder runs/pre runs/pre/encoder.safetensors                  # for fine-tuning
    driveworld export-encoder runs/pre runs/pre/r101_dcn.pth --format mmdet          # for BEVFormer / UniAD

The run directory receives ``config.yaml`` (resolved), ``metrics.jsonl``, ``tensorboard/``, ``checkpoints/``
and, at the end, ``eval.json`` (``val_loss``, ``occ_miou_t0``, ``occ_iou_t0``, ``occ_miou_t+k`` for the k-th
imagined frame, ...). With ``--resume`` the base config is the run's own ``config.yaml``; ``--steps`` and a few
bookkeeping keys may change (``train.loop.RESUMABLE``).
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import re
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from safetensors.torch import save
from torch import nn
from torch.utils.data import DataLoader, Dataset

from driveworld import keys
from driveworld.commands import add_run_arguments, eval_split, fail, run_training_command
from driveworld.config import (
    ConfigError,
    RunConfig,
    from_yaml,
)
from driveworld.data import DataError
from driveworld.data.collate import collate_clips
from driveworld.eval.occupancy3d import OccupancyMetrics
from driveworld.files import atomic_write_all, report_sweep
from driveworld.models import weights as weights_io
from driveworld.models.build import build_occ_pretrain_model, build_world_model
from driveworld.models.losses import enet_class_weights, pretrain_loss, world_model_loss
from driveworld.models.occ_pretrain import OccupancyPretrainModel
from driveworld.models.world_model import DriveWorld
from driveworld.train import rng
from driveworld.train.checkpoint import (
    CheckpointError,
    atomic_write_json,
    finite_json,
    git_hash,
    load_checkpoint,
    load_weights,
)
from driveworld.train.compat import index_file, resolve_run
from driveworld.train.distributed import barrier, init_distributed, shutdown
from driveworld.train.loop import to_device, train
from driveworld.train.numerics import autocast_factory, resolve_amp
from driveworld.train.rundir import open_run_dir
from driveworld.train.schedule import resolve_steps

log = logging.getLogger(__name__)
DatasetFactory = Callable[[RunConfig, str], Dataset]
Collate = Callable[[list[dict]], dict]


def default_dataset_factory(cfg: RunConfig, split: str) -> Dataset:
    """The clips of ``split`` ("train" / "val") of the index ``cfg.data.root`` (a file written by `driveworld
    prepare`, or a dataset root holding one as ``index.npz``), with the model's window and sizes. For "train",
    the train clips of every ``cfg.data.extra_train`` index follow, as one ``ClipConcat``."""
    from driveworld.data.dataset import ClipConcat, ClipDataset

    d = cfg.data

    def clips(root: str, part: int) -> ClipDataset:  # each part its own augmentation seed
        return ClipDataset(index_file(root), T=d.observe_steps, L=d.imagine_steps, stride=d.stride,
                           image_size=d.image_size, occ_size=d.occ_size, augment=d.augment and split == "train",
                           split=split, seed=rng.fold_seed(cfg.train.seed, "part", part) if part else cfg.train.seed,
                           label_cache_mb=d.label_cache_mb, cameras=d.cameras or None)

    if split != "train" or not d.extra_train:
        return clips(d.root, 0)
    return ClipConcat([clips(root, k) for k, root in enumerate((d.root, *d.extra_train))])


def require_occupancy(dataset: Dataset) -> None:
    """Pre-training's start check: every index behind ``dataset`` has occupancy labels (the occupancy terms of
    paper Sec. 3.4, Eq. 3, need them); a DataError naming the index otherwise. Datasets without an index (tests'
    own) pass."""
    for part in getattr(dataset, "parts", [dataset]):
        index = getattr(part, "index", None)
        if index is not None and not index.has_occupancy:
            raise DataError(f"{index.path}: pre-training needs occupancy labels and this index was prepared with "
                            f"--occ none: put Occ3D-nuScenes' gts/ folder in {index.dataroot} and re-run `driveworld "
                            "prepare --occ occ3d` (docs/data.md); fine-tuning runs without them")


def _takes_epoch_keys(dataset: Dataset) -> bool:
    # ClipDataset seeds augmentation from (epoch, index) keys. If its module was never imported, the dataset
    # cannot be one: no need to import the data pipeline to find out.
    module = sys.modules.get("driveworld.data.dataset")
    return module is not None and isinstance(dataset, module.ClipDataset | module.ClipConcat)


def build_model(cfg: RunConfig) -> nn.Module:
    """The model of ``cfg.objective``, initialised from ``train.seed`` (identically on every rank)."""
    rng.seed_all(cfg.train.seed)
    if cfg.objective == "driveworld":
        return build_world_model(cfg.model)
    return build_occ_pretrain_model(cfg.model)


def _loss_and_outputs(model: nn.Module, batch: dict) -> tuple[torch.Tensor, dict]:
    """The training loss and ``model.predict``'s outputs of ``batch`` from one forward pass: both pre-training
    models' ``forward`` is their loss on ``predict(batch)``, so scoring ``model(batch)`` beside ``predict`` ran the
    whole network (encoder, 6 x T images) twice for the same outputs (eval mode is deterministic). Another model:
    its own forward for the loss."""
    outputs = model.predict(batch)
    if isinstance(model, DriveWorld):
        loss, _ = world_model_loss(outputs, batch, model.loss_cfg, model.grid)
    elif isinstance(model, OccupancyPretrainModel):
        loss, _ = pretrain_loss(outputs, batch, model.loss_cfg)
    else:
        loss, _ = model(batch)
    return loss, outputs


class OccupancyEvaluator:
    """Validation loss, action L1 (speed m/s, steering rad; observed and imagined frames) and Occ3D mIoU / IoU
    (camera-visible voxels) of the current frame (t0, the last observed) and of each imagined frame (t+k), over
    the first ``max_clips`` clips (0: all) of ``dataset``.
    Called with the model in eval mode under no_grad, so its latent is the posterior / prior mean."""

    def __init__(self, dataset: Dataset, collate_fn: Collate, device: torch.device, batch_size: int = 1,
                 max_clips: int = 0, amp: torch.dtype | None = None, num_workers: int = 0) -> None:
        n = len(dataset) if max_clips == 0 else min(max_clips, len(dataset))
        self.loader = DataLoader(dataset, batch_size=batch_size, sampler=range(n), collate_fn=collate_fn,
                                 num_workers=num_workers)
        self.device, self.autocast = device, autocast_factory(device, amp)

    def __call__(self, model: nn.Module) -> dict[str, float]:
        per_frame: dict[int, OccupancyMetrics] = {}
        loss_sum, clips = 0.0, 0
        action_obs, action_fut = torch.zeros(2), torch.zeros(2)
        for batch in self.loader:
            batch = to_device(batch, self.device)
            with self.autocast():
                loss, outputs = _loss_and_outputs(model, batch)
            logits = outputs["occupancy"]  # (B, F, K, X, Y, Z)
            b = logits.shape[0]
            loss_sum, clips = loss_sum + float(loss) * b, clips + b
            t = batch[keys.IMAGES].shape[1]
            if "action" in outputs:  # (B, F, 2) speed, steering: L1 over observed and over imagined frames
                err = (outputs["action"].float() - batch[keys.ACTIONS].float()).abs().cpu()
                action_obs, action_fut = action_obs + err[:, :t].mean(1).sum(0), action_fut + err[:, t:].mean(1).sum(0)
            pred = logits.argmax(2).cpu()
            for f in range(t - 1, pred.shape[1]):
                metric = per_frame.setdefault(f - (t - 1), OccupancyMetrics(logits.shape[2]))
                metric.update(pred[:, f], batch[keys.OCC][:, f].cpu(), batch[keys.OCC_MASK_CAMERA][:, f].cpu())
        out = {"val_loss": loss_sum / max(clips, 1), "val_clips": float(clips)}
        if action_obs.any():
            for name, total in (("observed", action_obs), ("future", action_fut)):
                out[f"action_l1_speed_{name}"], out[f"action_l1_steering_{name}"] = (total / max(clips, 1)).tolist()
        for k, metric in sorted(per_frame.items()):
            scores = metric.compute()
            name = "t0" if k == 0 else f"t+{k}"
            out[f"occ_miou_{name}"], out[f"occ_iou_{name}"] = scores["occ_miou"], scores["occ_iou"]
            if k == 0:  # per-class IoU of the current frame: which classes the mIoU comes from
                out.update({f"{key}_t0": v for key, v in scores.items() if key.startswith("occ_IoU_")})
        return out


def with_class_weights(cfg: RunConfig, dataset: Dataset) -> RunConfig:
    """``cfg`` with ``model.loss.class_weights`` derived from ``dataset``'s labels where
    ``model.loss.class_weighting`` asks for it and none are set (a copy; ``cfg`` itself is unchanged)."""
    loss = cfg.model.loss
    if loss.class_weighting == "none" or loss.class_weights is not None:
        return cfg
    if not hasattr(dataset, "class_frequencies"):
        raise ConfigError(f"model.loss.class_weighting={loss.class_weighting!r} derives the weights from a "
                          f"ClipDataset's labels, and {type(dataset).__name__} has no class_frequencies(): "
                          "set model.loss.class_weights explicitly")
    counts = dataset.class_frequencies(cfg.model.num_classes, visibility=loss.visibility)
    out = copy.deepcopy(cfg)
    out.model.loss.class_weights = tuple(round(w, 4) for w in enet_class_weights(counts.tolist()))
    log.info("occupancy class weights (%s, from %d labelled voxels): %s", loss.class_weighting, int(counts.sum()),
             out.model.loss.class_weights)
    return out


def run_pretrain(cfg: RunConfig, out_dir: Path, resume: bool = False, dataset_factory: DatasetFactory | None = None,
                 collate_fn: Collate | None = None,
                 evaluate: Callable[[nn.Module], dict[str, float]] | None = None) -> dict:
    """Pre-train as ``cfg`` says into ``out_dir`` (see the module docstring); returns a summary with
    ``status`` ("completed" / "interrupted"), ``step``, ``skipped_steps``, ``checkpoint`` and ``eval``.

    dataset_factory(cfg, split): a map-style dataset of clip dicts (``driveworld.keys``), split "train" or
    "val"; default ``default_dataset_factory``. collate_fn: list of clips -> batch; default
    ``driveworld.data.collate.collate_clips``. evaluate(model) -> flat metrics, run on rank 0 every
    ``train.eval_every`` steps and at the end (into ``eval.json``); default ``OccupancyEvaluator`` on the
    "val" split. Under torchrun the process group is joined here and left at the end. First of all, the model's
    grid and camera count are taken from (or checked against) the ``data.root`` index (``train.compat``).
    """
    weights_io.check_initialisation(cfg.model.encoder)  # a config error: before anything reads the data
    cfg = resolve_run(cfg)
    out_dir = Path(out_dir)
    factory = dataset_factory or default_dataset_factory
    collate = collate_fn or collate_clips
    env = init_distributed(cfg.train.device)
    try:
        dataset = factory(cfg, "train")
        require_occupancy(dataset)
        cfg = with_class_weights(cfg, dataset)
        cfg, _ = resolve_steps(cfg, len(dataset), env.world_size)  # train.epochs -> steps, into config.yaml
        open_run_dir(cfg, out_dir, resume, env.is_main)
        if evaluate is None:
            evaluate = _LazyEvaluator(factory, cfg, collate, env.device)
        model = build_model(cfg)
        result = train(model, dataset, collate, cfg, out_dir, env=env, resume=resume, evaluate=evaluate,
                       epoch_keys=_takes_epoch_keys(dataset))
        metrics: dict[str, float] = {}
        if result.status == "completed" and env.is_main:
            model.eval()
            with torch.no_grad():
                metrics = {k: float(v) for k, v in evaluate(model).items()}
            split = {"split": evaluate.split} if isinstance(evaluate, _LazyEvaluator) else {}
            atomic_write_json(out_dir / "eval.json", {"step": result.step, **split, **metrics})
        barrier(env)
    finally:
        shutdown(env)
    return {"rank": env.rank, "status": result.status, "step": result.step, "skipped_steps": result.skipped_steps,
            "checkpoint": None if result.checkpoint is None else str(result.checkpoint), "eval": metrics,
            "out_dir": str(out_dir)}


class _LazyEvaluator:
    """The default evaluator: the "val" split, built on first use (a run that never evaluates needs none);
    the "train" split, with a warning, where "val" has no clip (a small simulated root)."""

    def __init__(self, factory: DatasetFactory, cfg: RunConfig, collate_fn: Collate, device: torch.device) -> None:
        self.factory, self.cfg, self.collate, self.device = factory, cfg, collate_fn, device
        self.evaluator: OccupancyEvaluator | None = None
        self.split = "val"

    def __call__(self, model: nn.Module) -> dict[str, float]:
        if self.evaluator is None:
            c = self.cfg
            self.split, dataset = eval_split(lambda split: self.factory(c, split))
            self.evaluator = OccupancyEvaluator(dataset, self.collate, self.device, c.data.batch_size,
                                                c.train.eval_clips, resolve_amp(c.train.amp, self.device),
                                                c.data.num_workers)
        return self.evaluator(model)


ENCODER_GROUPS = {"encoder.": "", "prompt.": "prompt."}  # world-model prefix -> exported prefix
EXPORT_FORMATS = ("safetensors", "torchvision", "mmdet")


_CHECKPOINT_FILE = re.compile(r"step_\d+(\.safetensors|\.state\.pt|\.json)|latest")
_RUN_FILES = ("config.yaml", "metrics.jsonl", "eval.json", "eval.md")


def _refuse_inputs(src: Path, is_checkpoint: bool, out: Path) -> None:
    """ConfigError if ``out`` or its sidecar names an existing input: the source file, or for a checkpoint any
    checkpoint file beside it and its run's config.yaml / metrics.jsonl / eval.json / eval.md."""
    inputs = {src.resolve()}
    if is_checkpoint:
        ckpt_dir = src.resolve().parent
        inputs |= {p for p in ckpt_dir.iterdir() if _CHECKPOINT_FILE.fullmatch(p.name)}
        if ckpt_dir.name == "checkpoints":
            inputs |= {ckpt_dir.parent / name for name in _RUN_FILES}
    for path in (out, out.with_suffix(".json")):
        if path.exists() and path.resolve() in inputs:
            raise ConfigError(f"{path}: export-encoder would overwrite its own input ({src}'s run or checkpoint); "
                              "choose another output path, or pass --overwrite")


def export_encoder(ckpt: str | Path, out: str | Path, fmt: str = "safetensors", overwrite: bool = False) -> dict:
    """Write the pre-trained encoder of a checkpoint, in one of ``EXPORT_FORMATS`` (``models.weights``).

    ckpt: a run directory, its ``checkpoints/``, a checkpoint's .safetensors, or a bare state-dict file.
    out: the file to write; the JSON sidecar goes next to it (``.json``). Returns the sidecar.

    safetensors: the whole encoder and task prompt, for ``driveworld finetune --init``: ``encoder.backbone.*``
        becomes ``backbone.*`` (torchvision / mmdet ResNet names under ``backbone.``), and likewise ``neck.*``,
        ``view_transform.*``, ``bev_net.*``, ``prompt.*``.
    torchvision: the backbone as ``torchvision.models.resnetXX(weights=None)`` loads it with strict=True (.pth,
        or .safetensors by suffix), ``fc`` from a fresh init; refused for DCN, caffe-style or narrow backbones.
    mmdet: the backbone as an mmdet3d checkpoint (.pth): ``{"state_dict": {"img_backbone.*"}, "meta"}``, what
        BEVFormer / UniAD read with ``load_from``; ``meta["config"]`` is the matching ``img_backbone`` config.
        A BEVFormer encoder (``view_transform=bevformer``) is written as well, under BEVFormer's
        ``pts_bbox_head.*`` names (``weights.bevformer_mmdet_state``).
    Every format is accepted by ``finetune --init`` (the latter two transfer the backbone only).
    overwrite: allow ``out`` (or its sidecar) to name an input (the checkpoint's files, its run's config.yaml,
    ...); refused with a ConfigError otherwise, before anything is written.
    """
    if fmt not in EXPORT_FORMATS:
        raise ConfigError(f"--format {fmt!r}: expected one of {', '.join(EXPORT_FORMATS)}")
    src, out = Path(ckpt), Path(out)
    if fmt == "mmdet" and out.suffix == ".safetensors":
        raise ConfigError(f"{out}: mmdet reads torch.save files: name it .pth")
    stem = src.with_name(src.name.split(".")[0])
    is_checkpoint = src.is_dir() or stem.with_suffix(".json").exists()
    if is_checkpoint:
        loaded = load_checkpoint(src)
        weights, meta, src = loaded.weights, loaded.meta, loaded.path
    else:
        weights, meta = load_weights(src), {}
    if not overwrite:
        _refuse_inputs(src, is_checkpoint, out)
    exported = {}
    for prefix, new in ENCODER_GROUPS.items():
        exported.update({new + k[len(prefix):]: v for k, v in weights.items() if k.startswith(prefix)})
    if not any(k.startswith("backbone.") for k in exported):
        raise CheckpointError(f"{src}: no 'encoder.backbone.*' weights: not a DriveWorld / occupancy checkpoint")
    enc = from_yaml(meta["config"]).model.encoder if "config" in meta else None
    style = enc.style if enc is not None else "pytorch"  # a bare state dict does not say: torchvision's
    sidecar = {"source": str(src), "step": meta.get("step"), "config_hash": meta.get("config_hash"),
               "source_git_hash": meta.get("git_hash"), "git_hash": git_hash(), "format": fmt}
    if enc is not None:
        sidecar |= {"backbone": {"depth": enc.depth, "base_width": enc.base_width, "dcn": enc.dcn}, "style": style}
    out.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "safetensors":
        groups: dict[str, int] = {}
        for k in exported:
            groups[k.split(".")[0]] = groups.get(k.split(".")[0], 0) + 1
        sidecar |= {"groups": groups, "backbone_naming": "torchvision ResNet under 'backbone.'"}
        data = save({k: v.contiguous() for k, v in exported.items()}, metadata={"source": str(src)})
    else:
        backbone = {k.removeprefix("backbone."): v for k, v in exported.items() if k.startswith("backbone.")}
        provenance = {k: str(v) for k, v in sidecar.items() if v is not None}
        try:
            if fmt == "torchvision":
                state, note = weights_io.torchvision_state(backbone, style)
                data = (save(dict(state), metadata=provenance) if out.suffix == ".safetensors"
                        else weights_io.torch_bytes(state))
            else:
                state, note = weights_io.mmdet_checkpoint(backbone, style, provenance)
                view = {k.removeprefix("view_transform."): v for k, v in exported.items()
                        if k.startswith("view_transform.")}
                if "bev_embedding.weight" in view:  # the BEVFormer encoder: under BEVFormer's names too
                    state["state_dict"].update(weights_io.bevformer_mmdet_state(view))
                    note += "; the BEVFormer encoder under BEVFormer's pts_bbox_head.* names"
                data = weights_io.torch_bytes(state)
        except ValueError as err:
            raise CheckpointError(f"{src}: {err}") from None
        log.info("export-encoder: %d backbone tensors as %s; %s", len(backbone), fmt, note)
        sidecar |= {"tensors": len(state["state_dict"] if fmt == "mmdet" else state), "note": note}
    report_sweep(out.parent, "export-encoder")
    sidecar_text = json.dumps(finite_json(sidecar), indent=2, sort_keys=True, allow_nan=False) + "\n"
    try:  # both files or neither: an encoder beside an old sidecar would describe another export
        atomic_write_all({out: data, out.with_suffix(".json"): sidecar_text.encode()})
    except OSError as err:
        raise OSError(err.errno, f"{out}: export-encoder failed writing it ({err.strerror}); {out} and its "
                                 f"sidecar are as they were") from err
    return sidecar


# --- command line ------------------------------------------------------------------------------------------


def cmd_pretrain(args: argparse.Namespace) -> int:
    return run_training_command(args, "pretrain", lambda cfg, out, resume: run_pretrain(cfg, out, resume=resume))


def cmd_export_encoder(args: argparse.Namespace) -> int:
    try:
        print(json.dumps(export_encoder(args.ckpt, args.out, args.format, overwrite=args.overwrite)))
    except (CheckpointError, ConfigError) as err:
        return fail(err, 2)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``pretrain`` and ``export-encoder`` to the ``driveworld`` command's subparsers."""
    p = subparsers.add_parser("pretrain", help="4D pre-training of the world model (paper Sec. 3)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_run_arguments(p)
    p.set_defaults(func=cmd_pretrain)
    e = subparsers.add_parser(
        "export-encoder", help="write a checkpoint's encoder (for finetune, torchvision or BEVFormer / UniAD)",
        description="examples: driveworld export-encoder runs/pre runs/pre/encoder.safetensors; "
                    "driveworld export-encoder runs/pre runs/pre/r101_dcn_driveworld.pth --format mmdet")
    e.add_argument("ckpt", help="run directory, checkpoints/ directory or checkpoint .safetensors")
    e.add_argument("out", help="output file (a .json sidecar is written next to it)")
    e.add_argument("--format", choices=EXPORT_FORMATS, default="safetensors",
                   help="safetensors: encoder + prompt for `finetune --init` (default); torchvision: the ResNet "
                        "for torchvision.models.resnetXX; mmdet: img_backbone.* .pth for BEVFormer / UniAD")
    e.add_argument("--overwrite", action="store_true",
                   help="allow the output to replace one of the inputs (the checkpoint's own files)")
    e.set_defaults(func=cmd_export_encoder)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m driveworld.pretrain`` (the entry point torchrun launches on every rank)."""
    parser = argparse.ArgumentParser(prog="driveworld.pretrain", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_run_arguments(parser)
    return cmd_pretrain(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
