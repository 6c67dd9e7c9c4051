"""Reliability, round two, the run side (docs/reliability.md rows 49-52): a fine-tuning resume that no longer
reads its --init, initialisations of the wrong kind or with NaN values, checkpoint files checked against their
schema before use, and train.compile on CPU."""

from __future__ import annotations

import json
import shutil

import pytest
import torch
from safetensors.torch import load_file, save_file

from driveworld.cli import main
from driveworld.config import ConfigError, apply_overrides, run_preset
from driveworld.train.checkpoint import find_latest
from driveworld.train.logging import read_metrics
from driveworld.train.loop import check_compile, ready_for_compile
from driveworld.train.rundir import open_run_dir

FAST = ["model.task_prompt=false", "train.eval_every=0", "train.eval_clips=1"]


def _one_error(capsys) -> str:
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("driveworld: error: "), lines
    return lines[0]


def _pretrain(world, out, *extra):
    return ["pretrain", "--preset", "debug", "--data", str(world / "index.npz"), "--out", str(out), *extra,
            "--set", *FAST]


def _finetune(world, out, init, *extra):
    return ["finetune", "--preset", "debug", "--data", str(world / "index.npz"), "--out", str(out), "--init",
            str(init), "--tasks", "detection,planning", *extra, "--set", *FAST, "train.ckpt_every=1"]


def _losses(run) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "clips_per_s"} for r in read_metrics(run)]


@pytest.fixture(scope="module")
def pre(tiny_world, tmp_path_factory):
    out = tmp_path_factory.mktemp("pre") / "pre"
    assert main(_pretrain(tiny_world, out, "--steps", "2")) == 0
    return out


def test_finetune_resume_survives_the_init_run_pruning_its_checkpoint(tiny_world, pre, tmp_path, capsys):
    """Row 49: the resumed fine-tuning repeats the uninterrupted one exactly after --init RUN's checkpoint is
    pruned and replaced by a later one, and it never reads --init again."""
    init = tmp_path / "pre"
    shutil.copytree(pre, init)
    reference = tmp_path / "ref"
    assert main(_finetune(tiny_world, reference, init, "--steps", "3")) == 0
    ft = tmp_path / "ft"
    assert main(_finetune(tiny_world, ft, init, "--steps", "2")) == 0
    first = find_latest(init)
    assert main(_pretrain(tiny_world, init, "--steps", "3", "--resume") + ["train.keep_last=1"]) == 0
    assert not first.exists() and find_latest(init).name == "step_0000003.safetensors"  # pruned, replaced
    capsys.readouterr()
    assert main(_finetune(tiny_world, ft, init, "--steps", "3", "--resume")) == 0, capsys.readouterr().err
    assert _losses(ft) == _losses(reference) and len(_losses(ft)) == 3
    a, b = load_file(str(find_latest(ft))), load_file(str(find_latest(reference)))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    shutil.rmtree(init)  # the init run gone altogether: a resume has nothing left to continue, and says so
    assert main(_finetune(tiny_world, ft, init, "--steps", "3", "--resume")) == 0
    assert "finetune completed at step 3" in capsys.readouterr().out


@pytest.mark.parametrize("damage, says", [
    (lambda t: t.to(torch.int8), "is int8, expected a floating-point tensor"),
    (lambda t: t.index_fill(0, torch.tensor([0]), float("nan")), "holds NaN or Inf values"),
])
def test_init_of_the_wrong_dtype_or_with_nan_is_refused(tiny_world, pre, tmp_path, capsys, damage, says):
    """Row 50: through --init FILE (a whole checkpoint's weights) and model.encoder.weights=FILE (a backbone)."""
    weights = load_file(str(find_latest(pre)))
    weights["encoder.backbone.conv1.weight"] = damage(weights["encoder.backbone.conv1.weight"])
    bad = tmp_path / "bad.safetensors"
    save_file(weights, str(bad))
    assert main(_finetune(tiny_world, tmp_path / "ft", bad, "--steps", "1")) == 2
    assert f"{bad}: tensor encoder.backbone.conv1.weight {says}" in _one_error(capsys)
    backbone = {k.removeprefix("encoder.backbone."): v for k, v in weights.items() if k.startswith("encoder.backbone.")}
    save_file(backbone, str(tmp_path / "backbone.safetensors"))
    argv = _pretrain(tiny_world, tmp_path / "pt", "--steps", "1") + [f"model.encoder.weights={tmp_path}/backbone"
                                                                      ".safetensors"]
    assert main(argv) == 2
    assert f"tensor conv1.weight {says}" in _one_error(capsys)
    assert not (tmp_path / "ft" / "checkpoints").exists() and not (tmp_path / "pt" / "checkpoints").exists()


def _edit_json(path, edit):
    meta = json.loads(path.read_text())
    edit(meta)
    path.write_text(json.dumps(meta))


def test_checkpoint_files_are_checked_against_their_schema(tiny_world, pre, tmp_path, capsys):
    """Row 51: a sidecar without config / global_batch, of the wrong type or of another step; a state file
    without optimizer or rng; weights missing, extra or of another shape: one line naming the file and field,
    for resume, evaluate, visualize and export-encoder, and the run's files are left as they were."""
    run = tmp_path / "run"
    shutil.copytree(pre, run)
    ckpt = find_latest(run)
    sidecar, state_file = ckpt.with_suffix(".json"), ckpt.with_name("step_0000002.state.pt")
    resume = _pretrain(tiny_world, run, "--steps", "3", "--resume")
    originals = {p: p.read_bytes() for p in (sidecar, state_file, ckpt, run / "metrics.jsonl", run / "config.yaml")}

    def refused(argv, *says, written=()):
        damaged = {p: p.read_bytes() for p in originals if p not in written}
        assert main(argv) == 2
        line = _one_error(capsys)
        assert all(s in line for s in says), line
        for path, data in originals.items():
            assert path in written or path.read_bytes() == damaged[path], path  # nothing rewritten
            path.write_bytes(data)

    for key in ("config", "global_batch"):
        _edit_json(sidecar, lambda m, key=key: m.pop(key))
        refused(resume, f"{sidecar}: the sidecar lacks the field '{key}'")
    _edit_json(sidecar, lambda m: m.update(global_batch="4"))
    refused(resume, f"{sidecar}: field 'global_batch' is a string ('4'), expected an integer")
    _edit_json(sidecar, lambda m: m.update(step=1))
    refused(resume, f"{sidecar}: field 'step' is 1, but the file is the checkpoint of step 2")
    _edit_json(sidecar, lambda m: m.update(config="train: [1"))
    refused(resume, f"{sidecar}: field 'config' is not a run config")
    for key in ("optimizer", "rng"):
        state = torch.load(state_file, weights_only=True)
        state.pop(key)
        torch.save(state, state_file)
        refused(resume, f"{state_file}: the training state lacks '{key}'")
    weights = load_file(str(ckpt))
    name = "encoder.backbone.conv1.weight"
    for damaged, says in (({k: v for k, v in weights.items() if k != name}, f"1 missing (e.g. ['{name}'])"),
                          ({**weights, "extra.weight": torch.zeros(1)}, "1 unexpected (e.g. ['extra.weight'])"),
                          ({**weights, name: torch.zeros(1)}, "1 of another shape")):
        for argv in (resume, ["visualize", str(run), "--out", str(tmp_path / "viz")]):
            save_file(damaged, str(ckpt))
            # checked against the model once it is built: the resume's config.yaml (--steps 3) is written by then
            refused(argv, f"{ckpt}: the weights do not fit the ", says, written=(run / "config.yaml",))
    _edit_json(sidecar, lambda m: m.update(step="2"))
    refused(["export-encoder", str(run), str(tmp_path / "enc.safetensors")], "field 'step' is a string")
    _edit_json(sidecar, lambda m: m.update(step="2"))
    refused(["evaluate", str(run)], "field 'step' is a string")
    assert main(resume) == 0  # undamaged, the run continues


def test_compile_is_refused_on_cpu_before_anything_is_written(tmp_path, monkeypatch):
    """Row 52: train.compile=true on CPU is a ConfigError before config.yaml; on CUDA the prompt's text
    embeddings are filled eagerly first, so dynamo never traces the text encoder."""
    cfg = apply_overrides(run_preset("debug"), ["train.compile=true", "train.device=cpu"])
    with pytest.raises(ConfigError, match="train.compile=true: torch.compile is for CUDA runs"):
        open_run_dir(cfg, tmp_path / "r", False, True)
    assert not (tmp_path / "r" / "config.yaml").exists()
    check_compile(apply_overrides(cfg, ["train.compile=false"]))  # the default passes

    from driveworld.models import prompt

    calls = []
    monkeypatch.setattr(prompt, "text_encoder_available", lambda: True)
    monkeypatch.setattr(prompt, "encode_sentences", lambda s: calls.append(list(s)) or torch.ones(len(s), 384))
    model = torch.nn.Sequential(prompt.TaskPrompt(8, (4, 4), 8, 1))
    ready_for_compile(model)
    assert bool(model[0].embeddings_ready) and torch.equal(model[0].embeddings, torch.ones(len(calls[0]), 384))
    ready_for_compile(model)  # filled once: the text encoder is not run again
    assert len(calls) == 1
