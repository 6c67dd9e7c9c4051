"""Reliability, round two, continued (docs/reliability.md rows 40-48): sim's sizes and --out checked before
anything is simulated, a directory or a symlink loop where a table or the root should be, a damaged
metrics.jsonl, an unknown evaluate --split, resume checks (--steps, --preset, a torn config.yaml), and paths
from tables or an index that would read outside the dataset root."""

from __future__ import annotations

import json
import shutil
import zipfile
from pathlib import Path

import pytest

from driveworld import cli
from driveworld.cli import main
from driveworld.data import DataError
from driveworld.data.index import ClipIndex
from driveworld.train.logging import read_metrics


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A one-scene nuScenes-format root and its index."""
    root = tmp_path_factory.mktemp("errors2") / "world"
    assert main(["sim", "--preset", "tiny", "--scenes", "1", "--keyframes", "8", "--seed", "1", "--out",
                 str(root), "--quiet"]) == 0
    assert main(["prepare", "--dataroot", str(root), "--version", "v1.0-trainval", "--occ", "occ3d", "--out",
                 str(root / "index.npz")]) == 0
    return root


@pytest.fixture(scope="module")
def run(world, tmp_path_factory):
    """A two-step debug pre-training run on ``world`` (checkpoint at step 2), and its command line."""
    out = tmp_path_factory.mktemp("errors2run") / "run"
    args = ["pretrain", "--preset", "debug", "--data", str(world / "index.npz"), "--out", str(out)]
    assert main([*args, "--steps", "2", "--set", "model.task_prompt=false", "train.eval_every=0",
                 "train.eval_clips=1"]) == 0
    return out, args


def _one_error(capsys) -> str:
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("driveworld: error: "), lines
    return lines[0]


def _prepare(root: Path, out: Path) -> list[str]:
    return ["prepare", "--dataroot", str(root), "--version", "v1.0-trainval", "--occ", "occ3d", "--out", str(out)]


@pytest.mark.parametrize("extra, says", [
    (["--keyframes", "0"], "--keyframes 0: expected 1 to 1,000"),
    (["--keyframes", "1001"], "--keyframes 1001"),
    (["--scenes", "0"], "--scenes 0: expected 1 to 10,000"),
    (["--scenes", "10001"], "--scenes 10001"),
    (["--size", "1500x1500"], "2,250,000 pixels per camera; expected at most 2,000,000"),
    (["--size", "16x5000"], "4096 per side"),
    (["--out", "."], "is the working directory or one above it"),
    (["--out", "..", "--overwrite"], "is the working directory or one above it"),
    (["--out", "a_file"], "exists and is not a directory"),
])
def test_sim_arguments_are_refused_before_anything_is_simulated(extra, says, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "a_file").write_text("mine")
    monkeypatch.setattr(cli, "generate_world", lambda *a, **k: pytest.fail("simulated before the check"))
    argv = ["sim", "--preset", "tiny", "--scenes", "1", *extra]
    assert main(argv + ([] if "--out" in extra else ["--out", "w"])) == 2
    assert says in _one_error(capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"] and (tmp_path / "a_file").read_text() == "mine"


def test_directory_table_and_symlink_loop_root(world, tmp_path, capsys):
    copy = tmp_path / "copy"
    shutil.copytree(world / "v1.0-trainval", copy / "v1.0-trainval")
    (copy / "v1.0-trainval" / "sample.json").unlink()
    (copy / "v1.0-trainval" / "sample.json").mkdir()
    (copy / "gts").mkdir()
    assert main(_prepare(copy, tmp_path / "i.npz")) == 2
    assert "v1.0-trainval/sample.json: is a directory, expected the JSON table sample.json" in _one_error(capsys)
    (tmp_path / "loop_a").symlink_to(tmp_path / "loop_b")
    (tmp_path / "loop_b").symlink_to(tmp_path / "loop_a")
    assert main(_prepare(tmp_path / "loop_a", tmp_path / "i.npz")) == 2
    assert "loop_a: cannot resolve the dataset root" in _one_error(capsys)
    assert not (tmp_path / "i.npz").exists()


def test_metrics_jsonl_damage_names_the_line(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_bytes(b'{"step": 1}\n{"step": 2}\n{"step": 3, "lo')  # torn by a kill mid-write: skipped
    assert [r["step"] for r in read_metrics(path)] == [1, 2]
    assert [r["step"] for r in read_metrics(tmp_path)] == [1, 2]  # the run directory names the same file
    for body, says in ((b'{"step": 1}\n{"st\n{"step": 3}\n', "line 2 is not a JSON record (JSONDecodeError"),
                       (b'{"step": 1}\n\xff\xfe\n', "line 2 is not a JSON record (UnicodeDecodeError"),
                       (b'{"step": 1}\n\n[1, 2]\n', "line 3 is a JSON list, expected an object"),
                       (b'{"step": 1}\n7', "line 2 is a JSON int")):
        path.write_bytes(body)
        with pytest.raises(DataError, match=r"metrics\.jsonl: ") as err:
            read_metrics(path)
        assert says in str(err.value) and "\n" not in str(err.value)


def test_resume_refuses_steps_below_the_checkpoint_and_torn_configs(run, capsys):
    out, args = run
    saved, metrics = (out / "config.yaml").read_text(), (out / "metrics.jsonl").read_bytes()
    assert main([*args, "--steps", "1", "--resume"]) == 2
    assert "it is at step 2, past train.steps=1 (--steps); pass --steps 2 or more" in _one_error(capsys)
    assert (out / "config.yaml").read_text() == saved and (out / "metrics.jsonl").read_bytes() == metrics
    try:
        for torn, says in (("", "the run's config is torn or unreadable (empty)"),
                           (saved[: len(saved) // 2].rsplit("\n", 1)[0] + "\n", "the run's config is torn (it lacks"),
                           ("- a\n- b\n", "torn or unreadable (not a YAML mapping)")):
            (out / "config.yaml").write_text(torn)
            assert main([args[0], *args[3:], "--resume"]) == 2
            line = _one_error(capsys)
            assert f"{out / 'config.yaml'}: " in line and says in line and "differs" not in line, line
    finally:
        (out / "config.yaml").write_text(saved)
    lines = metrics.decode().splitlines(keepends=True)
    (out / "metrics.jsonl").write_text("".join([lines[0], "[]\n", *lines[1:]]))
    try:
        assert main([*args, "--steps", "2", "--resume"]) == 2
        assert "metrics.jsonl: line 2 is a JSON list" in _one_error(capsys)
    finally:
        (out / "metrics.jsonl").write_bytes(metrics)
    assert (out / "config.yaml").read_text() == saved  # the refused resumes wrote nothing


def test_preset_on_resume_warns_and_the_run_config_is_used(run, caplog):
    out, args = run
    saved = (out / "config.yaml").read_text()
    assert main([*args[:2], "cpu", *args[3:], "--resume"]) == 0  # at its last step already: nothing to train
    warned = [r.getMessage() for r in caplog.records if "is not used on --resume" in r.getMessage()]
    assert len(warned) == 1 and warned[0].startswith("--preset cpu is not used on --resume: the run's "
                                                     f"{out / 'config.yaml'} is, and differs from it in data.")
    assert (out / "config.yaml").read_text() == saved  # the run's config, not cpu's
    caplog.clear()
    assert main([*args, "--resume", "--set", "model.task_prompt=false", "train.eval_every=0",
                 "train.eval_clips=1"]) == 0
    assert not [r for r in caplog.records if "is not used on --resume" in r.getMessage()]  # the same config


def test_evaluate_refuses_an_unknown_split(world, run, capsys):
    out, _ = run
    splits = sorted({scene["split"] for scene in ClipIndex.load(world / "index.npz").scenes})
    assert main(["evaluate", str(out), "--split", "foo"]) == 2
    line = _one_error(capsys)
    assert "--split 'foo': " in line and f"has no such split; its splits are {splits}" in line
    assert not (out / "eval.json").exists() or json.loads((out / "eval.json").read_text()).get("split") != "foo"
    # a known split gets past the check (this pre-training checkpoint is then refused as not a fine-tuned model)
    assert main(["evaluate", str(out), "--split", "val"]) == 2
    assert "the weights do not fit a fine-tuned downstream model" in _one_error(capsys)  # row 51


def _edit_table(root: Path, name: str, edit) -> None:
    path = root / "v1.0-trainval" / f"{name}.json"
    records = json.loads(path.read_text())
    edit(records)
    path.write_text(json.dumps(records))


def test_table_paths_outside_the_root_name_the_record(world, tmp_path, capsys):
    copy = tmp_path / "copy"
    shutil.copytree(world, copy, ignore=shutil.ignore_patterns("index.npz"))
    (tmp_path / "outside.jpg").write_bytes((copy / json.loads(
        (copy / "v1.0-trainval" / "sample_data.json").read_text())[0]["filename"]).read_bytes())
    cams = [r for r in json.loads((copy / "v1.0-trainval" / "sample_data.json").read_text())
            if r["filename"].startswith("samples/CAM_")]
    token = cams[0]["token"]

    def escape(records):
        for r in records:
            if r["token"] == token:
                r["filename"] = "../outside.jpg"

    _edit_table(copy, "sample_data", escape)
    assert main(_prepare(copy, tmp_path / "i.npz")) == 2
    line = _one_error(capsys)
    assert f"sample_data.json record {token}" in line and "'../outside.jpg' leads outside the dataset root" in line
    shutil.rmtree(copy / "v1.0-trainval")
    shutil.copytree(world / "v1.0-trainval", copy / "v1.0-trainval")
    _edit_table(copy, "scene", lambda records: records[0].update(name="../../elsewhere"))
    assert main(_prepare(copy, tmp_path / "i.npz")) == 2
    assert "scene.json name '../../elsewhere'" in _one_error(capsys)
    assert not (tmp_path / "i.npz").exists()


def test_index_paths_outside_the_root_are_refused_on_load(world, tmp_path):
    with zipfile.ZipFile(world / "index.npz") as src:
        members = {info.filename: src.read(info) for info in src.infolist()}
    for field, value in (("cams", "/etc/hostname"), ("occ", "gts/../../labels.npz"), ("flow", "~/flow.npz")):
        meta = json.loads(members["index.json"])
        sample = meta["samples"][1]
        sample[field] = [value, *sample["cams"][1:]] if field == "cams" else value
        edited = tmp_path / f"{field}.npz"
        with zipfile.ZipFile(edited, "w") as dst:
            for name, data in members.items():
                dst.writestr(name, json.dumps(meta) if name == "index.json" else data)
        with pytest.raises(DataError, match="leads outside the dataset root") as err:
            ClipIndex.load(edited)
        assert f"{edited}: sample {sample['token']}: path {value!r}" in str(err.value)
