"""The frozen-encoder probe (``driveworld experiment probe``): representations compared where fine-tuning is too
expensive to separate them.

The standard protocol of representation learning (a linear / MLP probe on frozen features), with the downstream
task heads as the probe. Per initialisation (a row: a random encoder, single-frame occupancy, DriveWorld):

1. the encoder and the Task Prompt network are loaded (or built from seed 0 for the random row) and frozen;
2. the encoder's BEV features of every observed frame of every train and val clip are computed once, in eval
   mode, and cached in memory with the clip's targets (``keys.BEV``; bounded by ``CACHE_MB``) -- the images are
   dropped, so a probe step costs the heads alone;
3. for each seed, the heads (and the temporal fusion, which is downstream-only) train on the cached features
   for many steps with the same training loop, optimiser and schedule as ``finetune``; the frozen encoder and
   prompt network keep the row's weights;
4. every run is scored on the cached val clips with the same metrics as ``finetune`` (``eval.downstream``).

A probe run directory is a fine-tuning run directory (config.yaml, checkpoints, metrics.jsonl, eval.json): its
checkpoint holds the whole downstream model, so ``driveworld evaluate`` scores it from the images too.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch.utils.data import Dataset

from driveworld import keys
from driveworld.config import ConfigError, RunConfig, apply_overrides
from driveworld.data.collate import collate_clips
from driveworld.models.downstream import DownstreamModel, build_downstream
from driveworld.models.temporal import encode_chained, encode_single

log = logging.getLogger(__name__)

# In-memory bound of one row's cache (train + val clips): at the cpu preset a clip's 4 frames of 64 x 50 x 50
# features are 2.6 MB, so the cpu budget's 104 clips take about 270 MB.
CACHE_MB = 4096
FROZEN = ("encoder.", "prompt.")  # what the probe never trains


@dataclass
class ProbeCache:
    """One initialisation's frozen weights and its cached clips.

    frozen: the ``encoder.*`` / ``prompt.*`` tensors every probe run of the row starts from and keeps;
    train / val: clip dicts as ``ClipDataset`` returns them, with ``keys.BEV`` (T, C, Y, X) added and
    ``keys.IMAGES`` an empty (T, 0) placeholder; attribute_names: what ``keys.BOX_ATTRIBUTES`` indexes."""

    frozen: dict[str, torch.Tensor]
    train: list[dict]
    val: list[dict]
    val_split: str
    attribute_names: list[str]

    @property
    def megabytes(self) -> float:
        return sum(c[keys.BEV].numel() * c[keys.BEV].element_size() for c in (*self.train, *self.val)) / 2**20


class CachedClips(Dataset):
    """The cached clips as a map-style dataset for ``train.loop.train`` (no loading, no augmentation)."""

    def __init__(self, clips: Sequence[dict]) -> None:
        self.clips = list(clips)

    def __len__(self) -> int:
        return len(self.clips)

    def __getitem__(self, index: int) -> dict:
        return self.clips[index]


def frozen_bev(model: DownstreamModel, batch: dict) -> torch.Tensor:
    """(B, T, C, Y, X) BEV of every observed frame from the model's encoder, in eval mode without gradients: each
    frame alone (LSS), or the chain of temporal self-attention over the previous frames (BEVFormer class)."""
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            t = batch[keys.IMAGES].shape[1]
            if model.chained:
                return encode_chained(model.encoder, batch, t - 1, tracking=True)
            return encode_single(model.encoder, batch, list(range(t)))
    finally:
        model.train(was_training)


def _single(clips: list[dict]) -> dict:
    return clips[0]


def cache_clips(model: DownstreamModel, dataset: Dataset, limit_mb: float = CACHE_MB, num_workers: int = 0
                ) -> list[dict]:
    """Every clip of ``dataset``, in order, with its frozen BEV (``keys.BEV``) in place of its images; the clips
    load in ``num_workers`` processes (``data.num_workers``) while the encoder runs."""
    from torch.utils.data import DataLoader

    from driveworld.train.loop import to_device

    device = next(model.parameters()).device
    loader = DataLoader(dataset, batch_size=1, shuffle=False, num_workers=num_workers, collate_fn=_single)
    clips, total = [], 0.0
    for i, clip in enumerate(loader):
        bev = frozen_bev(model, to_device(collate_clips([clip]), device))[0].cpu()
        total += bev.numel() * bev.element_size() / 2**20
        if total > limit_mb:
            raise ConfigError(f"the probe's feature cache would exceed {limit_mb:g} MB after {i + 1} of "
                              f"{len(dataset)} clips: probe fewer clips or a smaller BEV")
        clip[keys.BEV] = bev
        clip[keys.IMAGES] = torch.empty(clip[keys.IMAGES].shape[0], 0)
        clips.append(clip)
    return clips


def reference_model(cfg: RunConfig, init: str | Path | None) -> DownstreamModel:
    """The row's frozen parts: built from seed 0 (a random encoder, the same for every seed) and loaded from
    ``init`` where the row is pre-trained."""
    from driveworld.train import rng
    from driveworld.train.checkpoint import load_checkpoint

    path = "scratch" if init is None else load_checkpoint(init).path if Path(init).is_dir() else Path(init)
    cfg = apply_overrides(cfg, [f"downstream.init={path}"])
    rng.seed_all(0)
    return build_downstream(cfg.model, cfg.downstream)  # loads the encoder and prompt from downstream.init


def build_cache(cfg: RunConfig, init: str | Path | None) -> ProbeCache:
    """Freeze the row's encoder and prompt network and cache the train and val clips' BEV features."""
    from driveworld.commands import eval_split
    from driveworld.finetune import downstream_dataset

    model = reference_model(cfg, init)
    train = downstream_dataset(cfg, "train")
    split, val = eval_split(lambda s: downstream_dataset(cfg, s), "val")
    frozen = {k: v.clone() for k, v in model.state_dict().items() if k.startswith(FROZEN)}
    workers = cfg.data.num_workers
    cache = ProbeCache(frozen, cache_clips(model, train, num_workers=workers),
                       cache_clips(model, val, num_workers=workers), split, list(val.index.attribute_names))
    log.info("probe cache: %d train and %d %s clips, %.0f MB", len(cache.train), len(cache.val), split,
             cache.megabytes)
    return cache


def probe_model(cfg: RunConfig, cache: ProbeCache) -> DownstreamModel:
    """A downstream model seeded by ``cfg.train.seed`` whose encoder and prompt network are the cache's, frozen."""
    from driveworld.train import rng

    rng.seed_all(cfg.train.seed)
    model = build_downstream(cfg.model, apply_overrides(cfg, ["downstream.init=scratch"]).downstream)
    missing = [k for k in model.state_dict() if k.startswith(FROZEN) and k not in cache.frozen]
    if missing:
        raise ConfigError(f"the probe cache lacks {len(missing)} frozen tensors of this model ({missing[:3]})")
    model.load_state_dict(cache.frozen, strict=False)
    for name, p in model.named_parameters():
        p.requires_grad_(not name.startswith(FROZEN))
    return model


def run_probe(cfg: RunConfig, out_dir: Path, cache: ProbeCache, resume: bool = False) -> dict:
    """Train the heads of a probe model on the cached train clips into ``out_dir`` (as ``finetune`` does, with the
    same loop, checkpoints and resume) and score it on the cached val clips; eval.json last."""
    from driveworld.eval.downstream import evaluate
    from driveworld.finetune import _write_eval
    from driveworld.train.loop import train
    from driveworld.train.rundir import open_run_dir

    cfg = apply_overrides(cfg, ["data.num_workers=0", "data.augment=false"])  # cached tensors: nothing to load
    out_dir = Path(out_dir)
    open_run_dir(cfg, out_dir, resume, True)
    model = probe_model(cfg, cache)
    result = train(model, CachedClips(cache.train), collate_clips, cfg, out_dir, resume=resume, name="probe")
    metrics: dict = {}
    if result.status == "completed":
        size = cfg.data.batch_size
        batches = (collate_clips(cache.val[i:i + size]) for i in range(0, len(cache.val), size))
        with torch.no_grad():
            scores = evaluate(model, batches, cfg.downstream.tasks, attribute_names=cache.attribute_names)
        metrics = {"step": result.step, "split": cache.val_split, "clips": len(cache.val), **scores}
        _write_eval(out_dir, metrics, f"probe of {out_dir.name}")
    return {"status": result.status, "step": result.step, "eval": metrics, "out_dir": str(out_dir)}
