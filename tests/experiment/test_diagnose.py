"""The image-pathway diagnostic: clip choice and the label prior it must beat."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import torch

from driveworld import keys
from driveworld.classes import FREE
from driveworld.experiment.diagnose import one_clip_per_scene, prior_scores


class FakeClips:
    def __init__(self, scenes: list[int], occs: list[torch.Tensor]) -> None:
        self.index = SimpleNamespace(arrays={"scene": np.asarray(scenes)})
        self.clips = list(range(len(scenes)))
        self.occs = occs

    def __len__(self) -> int:
        return len(self.clips)

    def __getitem__(self, i: int) -> dict:
        occ = self.occs[self.clips[i]]
        return {keys.IMAGES: torch.zeros(2, 1, 3, 4, 4), keys.OCC: torch.stack([occ, occ, occ]),
                keys.OCC_MASK_CAMERA: torch.ones(3, *occ.shape, dtype=torch.bool)}


def test_one_middle_clip_from_each_scene():
    ds = FakeClips([0, 0, 0, 1, 1, 2, 2, 2, 2], [torch.zeros(1)] * 9)
    assert one_clip_per_scene(ds, 2) == [1, 4]
    assert one_clip_per_scene(ds, 5) == [1, 4, 7]


def test_prior_is_exact_for_identical_frames_and_not_for_different_ones():
    a = torch.full((4, 4, 2), FREE)
    a[:2, :, 0] = 11  # driveable surface under half the grid
    b = torch.full((4, 4, 2), FREE)
    b[2:, :, 0] = 15  # manmade under the other half
    assert prior_scores(FakeClips([0, 1], [a, a]))["prior_occ_iou_t0"] == 1.0
    different = prior_scores(FakeClips([0, 1], [a, b]))  # one prior cannot be right for both frames
    assert different["prior_occ_iou_t0"] < 1.0 and different["prior_occ_miou_t0"] < 1.0
