"""Clip order: a seeded permutation per epoch, cut into global batches, sharded across ranks.

For optimiser step ``s`` (0-based) of a run with ``steps_per_epoch = N // G`` (N clips, global batch
G = batch_size x grad_accum x world_size):

    epoch, position = divmod(s, steps_per_epoch)
    batch           = permutation(seed, epoch)[position * G : (position + 1) * G]
    rank r, micro a = batch[(r * grad_accum + a) * batch_size : ... + batch_size]

so the data a step sees is a pure function of (seed, step) -- resuming needs only the step -- and splitting the
global batch over ranks or accumulation micro-batches does not change which clips it holds. The clips that do
not fill a last global batch are left out of that epoch (a different set each epoch).

Each index is yielded with its epoch and its own seed, ``fold_seed(seed, "clip", epoch, index)``;
``SeededClips`` seeds the worker's generators with it before loading the clip (and can hand the dataset the
``(epoch, index)`` key ``driveworld.data.ClipDataset`` seeds its augmentation from), so random augmentation is
identical whichever worker loads the clip and whether or not the run was resumed.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
from torch.utils.data import Dataset, Sampler

from driveworld.train.rng import fold_seed, seed_all


class ShardedBatchSampler(Sampler[list[tuple[int, int, int]]]):
    """Endless batch sampler from optimiser step ``start_step`` on: yields this rank's ``grad_accum``
    micro-batches of ``batch_size`` (epoch, index, clip seed) keys per step."""

    def __init__(self, num_clips: int, batch_size: int, grad_accum: int = 1, rank: int = 0, world_size: int = 1,
                 seed: int = 0, start_step: int = 0) -> None:
        super().__init__()
        self.global_batch = batch_size * grad_accum * world_size
        if num_clips < self.global_batch:
            raise ValueError(f"the dataset has {num_clips} clips, fewer than one global batch of "
                             f"{self.global_batch} (batch_size {batch_size} x grad_accum {grad_accum} x "
                             f"world size {world_size})")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside world size {world_size}")
        self.num_clips, self.batch_size, self.grad_accum = num_clips, batch_size, grad_accum
        self.rank, self.seed, self.start_step = rank, seed, start_step
        self.steps_per_epoch = num_clips // self.global_batch

    def position(self, step: int) -> tuple[int, int]:
        """(epoch, global batch index within the epoch) of 0-based optimiser step ``step``."""
        return divmod(step, self.steps_per_epoch)

    def epoch_order(self, epoch: int) -> torch.Tensor:
        """(N,) permutation of the clip indices for ``epoch``."""
        g = torch.Generator().manual_seed(fold_seed(self.seed, "epoch", epoch))
        return torch.randperm(self.num_clips, generator=g)

    def __iter__(self) -> Iterator[list[tuple[int, int, int]]]:
        step, order_epoch, order = self.start_step, None, None
        per_rank = self.batch_size * self.grad_accum
        while True:
            epoch, position = self.position(step)
            if epoch != order_epoch:
                order_epoch, order = epoch, self.epoch_order(epoch).tolist()
            first = position * self.global_batch + self.rank * per_rank
            for a in range(self.grad_accum):
                chunk = order[first + a * self.batch_size: first + (a + 1) * self.batch_size]
                yield [(epoch, i, fold_seed(self.seed, "clip", epoch, i)) for i in chunk]
            step += 1


class SeededClips(Dataset):
    """Wraps a map-style dataset of clips: key ``(epoch, index, seed)`` seeds python / numpy / torch, then
    loads ``dataset[index]``, or ``dataset[(epoch, index)]`` with ``epoch_keys``."""

    def __init__(self, dataset: Dataset, epoch_keys: bool = False) -> None:
        self.dataset, self.epoch_keys = dataset, epoch_keys

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key: tuple[int, int, int]) -> dict:
        epoch, index, seed = key
        seed_all(seed)
        return self.dataset[(epoch, index) if self.epoch_keys else index]
