import dataclasses
import logging
import math

import pytest
import torch
from safetensors.torch import save_file

from driveworld import keys
from driveworld.eval.downstream import Evaluator, evaluate, markdown_tables
from driveworld.models.build import build_occ_pretrain_model, build_world_model
from driveworld.models.downstream import DownstreamConfig, build_downstream, load_pretrained
from driveworld.models.heads.detection import Detections

EXPECTED_METRICS = (
    "mAP", "NDS", "mATE", "mASE", "mAOE", "mAVE", "mAAE", "AMOTA", "AMOTP", "recall", "IDS", "IoU_lanes",
    "IoU_drivable", "IoU_divider", "IoU_crossing", "minADE", "minFDE", "MR", "EPA", "IoU_n", "IoU_f", "VPQ_n",
    "VPQ_f", *(f"{m}_{h}{s}" for m in ("L2", "col") for h in ("1s", "2s", "3s", "avg") for s in ("", "_stp3")),
)


def _model(cfg, seed=0, **kwargs):
    torch.manual_seed(seed)
    return build_downstream(cfg, DownstreamConfig(**kwargs))


def test_load_pretrained_driveworld_checkpoint(debug_cfg, tmp_path, caplog):
    torch.manual_seed(1)
    world = build_world_model(debug_cfg)
    path = tmp_path / "world.safetensors"
    save_file(world.state_dict(), str(path))
    model = _model(debug_cfg, seed=2)
    with caplog.at_level(logging.INFO, logger="driveworld.models.downstream"):
        report = load_pretrained(model, path)
    own, theirs = set(model.state_dict()), set(world.state_dict())
    transferable = {k for k in own if k.startswith(("encoder.", "prompt."))}
    assert set(report.loaded) == transferable == theirs & own
    # The heads and the temporal fusion module are downstream-only.
    assert set(report.missing) == own - transferable
    assert all(k.startswith(("heads.", "fusion.")) for k in report.missing)
    assert set(report.unexpected) == theirs - transferable
    assert any(k.startswith("mssm.") for k in report.unexpected)
    assert any(k.startswith("occupancy_head.") for k in report.unexpected)
    for name, value in world.encoder.state_dict().items():
        torch.testing.assert_close(model.encoder.state_dict()[name], value, rtol=0, atol=0)
    for name, value in world.prompt.state_dict().items():
        torch.testing.assert_close(model.prompt.state_dict()[name], value, rtol=0, atol=0)
    assert f"loaded {len(transferable)} tensors" in caplog.text and "missing" in caplog.text
    assert "unexpected" in caplog.text
    via_config = build_downstream(debug_cfg, DownstreamConfig(init=str(path)))
    torch.testing.assert_close(via_config.encoder.state_dict(), world.encoder.state_dict(), rtol=0, atol=0)


def test_load_pretrained_occupancy_baseline_and_exported_encoder(debug_cfg, tmp_path):
    occ = build_occ_pretrain_model(debug_cfg)
    save_file(occ.state_dict(), str(tmp_path / "occ.safetensors"))
    report = load_pretrained(_model(debug_cfg, tasks=("mapping",)), tmp_path / "occ.safetensors")
    assert report.unexpected and all(k.startswith("occupancy_head.") for k in report.unexpected)
    save_file(occ.encoder.state_dict(), str(tmp_path / "encoder.safetensors"))
    model = _model(debug_cfg, tasks=("mapping",))
    report = load_pretrained(model, tmp_path / "encoder.safetensors")
    assert set(report.loaded) == {f"encoder.{k}" for k in occ.encoder.state_dict()} and not report.unexpected
    assert any(k.startswith("prompt.") for k in report.missing)
    torch.testing.assert_close(model.encoder.state_dict(), occ.encoder.state_dict(), rtol=0, atol=0)
    wider = dataclasses.replace(debug_cfg, encoder=dataclasses.replace(debug_cfg.encoder, channels=48))
    with pytest.raises(ValueError, match="other shapes"):
        load_pretrained(_model(wider, tasks=("mapping",)), tmp_path / "encoder.safetensors")


def test_planning_with_perfect_prediction_has_zero_l2(debug_cfg, downstream_batch):
    batch = downstream_batch(debug_cfg, batch_size=2)
    evaluator = Evaluator(("planning",), debug_cfg.grid)
    evaluator.update({"plan": batch[keys.EGO_FUTURE].clone()}, batch)
    metrics = evaluator.compute()
    assert all(metrics[f"L2_{h}{s}"] == 0.0 for h in ("1s", "2s", "3s", "avg") for s in ("", "_stp3"))
    assert all(metrics[f"col_{h}"] == 0.0 for h in ("1s", "2s", "3s", "avg"))


def test_scene_sequences_chain_clips_of_a_scene(debug_cfg, downstream_batch):
    full = downstream_batch(debug_cfg, batch_size=1)
    t = debug_cfg.observe_steps
    evaluator = Evaluator(("tracking",), debug_cfg.grid, tracking_sequence="scene")
    for start in (0, 1):  # two clips of one scene, stride 1
        clip = {k: full[k][:, start:] for k in (keys.BOXES, keys.BOX_LABELS, keys.BOX_IDS, keys.TIMESTAMPS,
                                                keys.EGO2GLOBAL)}
        clip[keys.IMAGES], clip[keys.SCENE] = full[keys.IMAGES], full[keys.SCENE]
        valid = [clip[keys.BOX_LABELS][0, f] >= 0 for f in range(t)]
        perfect = [Detections(clip[keys.BOXES][0, f][v], torch.ones(int(v.sum())), clip[keys.BOX_LABELS][0, f][v])
                   for f, v in enumerate(valid)]
        evaluator.update({"tracking": [perfect]}, clip)
    scene = full[keys.SCENE][0]
    assert list(evaluator.pred_tracks) == [scene] and len(evaluator.pred_tracks[scene]) == t + 1
    metrics = evaluator.compute()
    assert metrics["AMOTA"] == pytest.approx(1.0) and metrics["IDS"] == 0


def test_evaluate_end_to_end_returns_every_metric(debug_cfg, downstream_batch):
    model = _model(debug_cfg)
    batches = [downstream_batch(debug_cfg, batch_size=2, seed=s) for s in (0, 1)]
    model.train()
    metrics = evaluate(model, batches)
    assert model.training
    missing = [k for k in EXPECTED_METRICS if k not in metrics]
    assert not missing, missing
    assert 0.0 <= metrics["mAP"] <= 1.0 and math.isfinite(metrics["L2_1s"])
    tables = markdown_tables(metrics)
    assert all(f"Tab. {n}" in tables for n in range(3, 9))
    assert "| DriveWorld (this run) |" in tables
    assert markdown_tables({"mAP": 0.5}).count("**") == 2  # only the tables with metrics
