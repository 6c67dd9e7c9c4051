"""The frozen-encoder probe's feature cache (``experiment.probe``): a model fed a clip's cached BEVs predicts what it
predicts from the clip's images, and the probe model trains its heads alone."""

from __future__ import annotations

import torch

from driveworld import keys
from driveworld.experiment.probe import FROZEN, frozen_bev
from driveworld.experiment.report import separated
from driveworld.models.downstream import DownstreamConfig, build_downstream
from tests.downstream.conftest import make_downstream_batch


def _cached(model, batch: dict) -> dict:
    cached = dict(batch)
    cached[keys.BEV] = frozen_bev(model, batch)
    cached[keys.IMAGES] = torch.empty(*batch[keys.IMAGES].shape[:2], 0)
    return cached


def test_cached_features_give_the_predictions_of_the_images(debug_cfg):
    torch.manual_seed(0)
    model = build_downstream(debug_cfg, DownstreamConfig(tasks=("detection", "tracking", "planning"))).eval()
    torch.nn.init.normal_(model.fusion.out.weight, std=0.1)  # let the previous frames count
    batch = make_downstream_batch(debug_cfg, batch_size=2)
    cached = _cached(model, batch)
    assert cached[keys.BEV].shape[:2] == (2, debug_cfg.observe_steps)
    direct, from_cache = model.predict(batch), model.predict(cached)
    torch.testing.assert_close(from_cache["plan"], direct["plan"])
    for a, b in zip(from_cache["detections"], direct["detections"], strict=True):
        torch.testing.assert_close(a.boxes, b.boxes)
        torch.testing.assert_close(a.scores, b.scores)
    loss_direct, _ = model(batch)
    loss_cached, _ = model(cached)
    torch.testing.assert_close(loss_cached, loss_direct)


def test_a_probe_step_trains_the_heads_and_leaves_the_frozen_parts(debug_cfg):
    torch.manual_seed(0)
    model = build_downstream(debug_cfg, DownstreamConfig(tasks=("detection", "planning")))
    for name, p in model.named_parameters():
        p.requires_grad_(not name.startswith(FROZEN))
    cached = _cached(model, make_downstream_batch(debug_cfg, batch_size=2))
    loss, _ = model(cached)
    loss.backward()
    grads = {n: p.grad for n, p in model.named_parameters()}
    assert all(g is None for n, g in grads.items() if n.startswith(FROZEN))
    assert any(g is not None and g.abs().sum() > 0 for n, g in grads.items() if n.startswith("heads.detection."))


def test_two_std_separation_rule():
    assert separated([1.0, 1.1, 0.9], [0.0, 0.1, -0.1], higher=True)[0]
    ok, gain, bar = separated([1.0, 1.2, 0.8], [0.9, 1.0, 0.8], higher=True)
    assert not ok and abs(gain - 0.1) < 1e-9 and abs(bar - 0.4) < 1e-9
    assert separated([1.0, 1.1], [2.0, 2.1], higher=False)[0]  # lower is better: 1.05 beats 2.05
    assert not separated([1.0], [0.0, 0.1], higher=True)[0]  # one seed: never separated


def test_verdicts_are_in_the_tables_units():
    from driveworld.experiment.report import verdicts

    def row(name, iou):
        return {"name": name, "finetune": [{"IoU_drivable": v} for v in iou]}

    text = verdicts({"rows": [row("scratch", [0.43, 0.44, 0.435]), row("occ_single_frame", [0.55, 0.54, 0.548]),
                              row("driveworld", [0.46, 0.47, 0.465])]})
    assert "mapping, IoU-road %↑: DriveWorld vs scratch: yes (3.0 against 2 std = 1.0)" in text
    assert "DriveWorld vs single-frame occupancy: no (-8.1 against 2 std = 1.1)" in text


class _Clips(torch.utils.data.Dataset):
    """Single clips (batch dims dropped) of a stand-in batch, as ``ClipDataset`` returns them."""

    def __init__(self, cfg, n: int) -> None:
        self.clips = [{k: v[0] if isinstance(v, torch.Tensor) else v for k, v in
                       make_downstream_batch(cfg, seed=i).items()} for i in range(n)]

    def __len__(self) -> int:
        return len(self.clips)

    def __getitem__(self, i: int) -> dict:
        return dict(self.clips[i])


def test_the_cache_is_the_same_loaded_in_worker_processes_and_refuses_past_its_bound(debug_cfg):
    import pytest

    from driveworld.config import ConfigError
    from driveworld.experiment.probe import cache_clips

    torch.manual_seed(0)
    model = build_downstream(debug_cfg, DownstreamConfig(tasks=("detection",)))
    clips = _Clips(debug_cfg, 3)
    inline, workers = cache_clips(model, clips), cache_clips(model, clips, num_workers=2)
    assert len(inline) == len(workers) == 3
    for i, (a, b) in enumerate(zip(inline, workers, strict=True)):  # in the dataset's order
        torch.testing.assert_close(a[keys.BEV], frozen_bev(model, _batched(clips[i]))[0])
        torch.testing.assert_close(b[keys.BEV], a[keys.BEV])
        assert a[keys.IMAGES].numel() == 0 and torch.equal(b[keys.BOXES], clips[i][keys.BOXES])
    mb = inline[0][keys.BEV].numel() * 4 / 2**20
    with pytest.raises(ConfigError, match="would exceed .* MB after 2 of 3 clips"):
        cache_clips(model, clips, limit_mb=1.5 * mb)


def _batched(clip: dict) -> dict:
    from driveworld.data.collate import collate_clips

    return collate_clips([clip])
