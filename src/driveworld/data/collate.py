"""Batching clips: ``collate_clips`` and ``make_loader`` (shuffling, DistributedSampler, epochs, worker seeding).

Every tensor of a clip has a fixed shape (boxes are padded to ``max_boxes`` by the dataset), so tensors stack
along a new batch dimension B. Strings stay Python lists: SCENE becomes a list of B names, SAMPLE_TOKENS a list
of B lists of T + L tokens (torch's default_collate would transpose the nested lists).
"""

from __future__ import annotations

import random
from collections.abc import Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Sampler


def collate_clips(clips: Sequence[dict]) -> dict:
    """List of B clips -> one batch: tensors stacked to (B, ...), strings and string lists kept as lists."""
    if not clips:
        raise ValueError("cannot collate an empty list of clips")
    batch = {}
    for key in clips[0]:
        values = [clip[key] for clip in clips]
        if isinstance(values[0], torch.Tensor):
            shapes = {tuple(v.shape) for v in values}
            if len(shapes) > 1:
                raise ValueError(f"cannot batch {key!r}: clips have shapes {sorted(shapes)}")
            batch[key] = torch.stack(values)
        else:
            batch[key] = list(values)
    return batch


def seed_worker(worker_id: int) -> None:
    """Seed numpy and random in a DataLoader worker from torch's per-worker seed (base seed + worker id)."""
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
    random.seed(seed)


class EpochSampler(Sampler):
    """Wraps a DistributedSampler and yields ``(epoch, index)`` keys for ``ClipDataset``.

    Persistent workers hold their own copy of the dataset, so an epoch stored on the dataset would never reach
    them; passing it with every key makes the augmentation of clip i in epoch e the same in any process.
    """

    def __init__(self, sampler: DistributedSampler) -> None:
        self.sampler = sampler
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)
        self.sampler.set_epoch(epoch)

    def __iter__(self):
        return ((self.epoch, int(i)) for i in self.sampler)

    def __len__(self) -> int:
        return len(self.sampler)


def make_loader(dataset: Dataset, batch_size: int, num_workers: int = 0, shuffle: bool = True,
                distributed: bool = False, seed: int = 0, drop_last: bool = False) -> DataLoader:
    """A DataLoader over a ``ClipDataset`` whose batches depend on ``seed`` and the epoch, not on the workers.

    Call ``loader.sampler.set_epoch(epoch)`` before each epoch: it reshuffles (permutation seeded by seed +
    epoch, as DistributedSampler does) and reseeds augmentation. distributed: shard over the initialised
    process group; otherwise one replica holds every clip. Memory is pinned when CUDA is available; workers
    persist across epochs when ``num_workers > 0``.
    """
    replicas = {} if distributed else {"num_replicas": 1, "rank": 0}
    sampler = EpochSampler(DistributedSampler(dataset, shuffle=shuffle, seed=seed, drop_last=drop_last, **replicas))
    return DataLoader(dataset, batch_size=batch_size, sampler=sampler, num_workers=num_workers,
                      collate_fn=collate_clips, pin_memory=torch.cuda.is_available(), drop_last=drop_last,
                      persistent_workers=num_workers > 0, worker_init_fn=seed_worker,
                      generator=torch.Generator().manual_seed(seed))
