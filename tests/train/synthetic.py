"""In-memory clips for training tests and scripts: ``make_batch`` clips (batch dim squeezed) in a Dataset."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

import torch
from torch.utils.data import Dataset

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repo root, for scripts run by path

from driveworld import keys  # noqa: E402
from driveworld.config import RunConfig  # noqa: E402
from driveworld.models.build import WorldModelConfig  # noqa: E402
from tests.models.conftest import make_batch  # noqa: E402


class SyntheticClips(Dataset):
    """``num_clips`` clips, clip i = ``make_batch(cfg, 1, seed + i)`` without its batch dim; the clips in
    ``nan_clips`` have NaN images (their loss is NaN)."""

    def __init__(self, cfg: WorldModelConfig, num_clips: int, seed: int = 0, nan_clips: Sequence[int] = ()) -> None:
        self.clips = []
        for i in range(num_clips):
            clip = {k: v[0] for k, v in make_batch(cfg, 1, seed + i).items()}
            if i in nan_clips:
                clip[keys.IMAGES] = torch.full_like(clip[keys.IMAGES], float("nan"))
            self.clips.append(clip)

    def __len__(self) -> int:
        return len(self.clips)

    def __getitem__(self, index: int) -> dict:
        return self.clips[index]


def synthetic_factory(num_clips: int, seed: int = 0, nan_clips: Sequence[int] = ()):
    """A ``dataset_factory`` for ``run_pretrain``: the same clips for "train" and "val"."""

    def factory(cfg: RunConfig, split: str) -> Dataset:
        return SyntheticClips(cfg.model, num_clips, seed, nan_clips)

    return factory
