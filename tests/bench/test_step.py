import argparse
import dataclasses
import json
import math

import pytest
import torch

from driveworld.bench.cli import register
from driveworld.bench.step import count_flops, enable_checkpointing, make_step
from driveworld.models.build import preset

CPU = torch.device("cpu")


def _bench(capsys: pytest.CaptureFixture, *argv: str) -> tuple[int, str, str]:
    parser = argparse.ArgumentParser(prog="driveworld")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["bench", *argv])
    code = args.func(args)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_bench_json_has_the_contract_keys_with_finite_values(capsys):
    code, out, _ = _bench(capsys, "--preset", "debug", "--dtype", "fp32", "--steps", "2", "--warmup", "1",
                          "--no-data", "--json")
    assert code == 0
    report = json.loads(out)
    for key in ("mfu", "step_s", "clips_per_s", "peak_mem_gb"):
        assert math.isfinite(report[key]) and report[key] > 0, key
    assert report["mfu"] < 1.0
    assert report["clips_per_s"] == pytest.approx(1 / report["step_s"])
    modules = report["runs"]["fp32"]["breakdown"]["modules"]
    assert {"backbone", "neck", "view_transform", "mssm", "decoders", "prompts", "loss"} <= set(modules)
    assert sum(m["share"] for m in modules.values()) == pytest.approx(1.0, abs=1e-6)
    assert modules["backbone"]["forward_s"] > 0 and modules["backbone"]["backward_s"] > 0
    assert report["bev_pool"]["model_max_abs_diff"] < 1e-5
    assert report["targets"]["bev_pool_share"]["value"] == pytest.approx(report["bev_pool"]["model_share_of_step"])


def test_bad_options_exit_2_with_one_line(capsys):
    code, out, err = _bench(capsys, "--preset", "nope")
    assert code == 2 and out == "" and err.count("\n") == 1 and "--preset" in err
    code, _, err = _bench(capsys, "--preset", "debug", "--image-size", "big")
    assert code == 2 and "HEIGHTxWIDTH" in err


def test_flops_are_positive_and_scale_with_batch():
    cfg = preset("debug")
    one, per_module = count_flops(make_step(cfg, 1, CPU, "fp32"))
    two, _ = count_flops(make_step(cfg, 2, CPU, "fp32"))
    assert one > 0 and per_module["backbone"] > 0
    # Everything but the task-prompt maps (computed once per batch) scales with the batch.
    assert 2 * one - per_module["prompts"] * 3 <= two <= 2 * one


@pytest.mark.parametrize("view_transform", ["lss", "bevformer"])
def test_checkpointing_changes_memory_not_the_math(view_transform):
    cfg = preset("debug")
    cfg = dataclasses.replace(cfg, encoder=dataclasses.replace(cfg.encoder, view_transform=view_transform))
    plain, ckpt = make_step(cfg, 1, CPU, "fp32"), make_step(cfg, 1, CPU, "fp32")
    assert enable_checkpointing(ckpt.model)
    for step in (plain, ckpt):
        torch.manual_seed(1)
        loss, _ = step.model(step.batch)
        loss.backward()
        step.loss = loss.detach()
    torch.testing.assert_close(ckpt.loss, plain.loss)
    backbone = dict(ckpt.model.encoder.backbone.named_parameters())
    grad = plain.model.encoder.backbone.layer1[0].conv1.weight.grad
    torch.testing.assert_close(backbone["layer1.0.module.conv1.weight"].grad, grad)
    view = dict(ckpt.model.encoder.view_transform.named_parameters())
    for name, p in plain.model.encoder.view_transform.named_parameters():
        torch.testing.assert_close(view[name.replace("depth_net.", "depth_net.module.")].grad, p.grad)
