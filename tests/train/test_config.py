from __future__ import annotations

import pytest

from driveworld.config import (
    PRESETS,
    ConfigError,
    apply_overrides,
    config_hash,
    from_yaml,
    load_config,
    run_preset,
    to_yaml,
)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_round_trip_through_yaml(name, tmp_path):
    cfg = run_preset(name)
    path = tmp_path / "config.yaml"
    path.write_text(to_yaml(cfg))
    again = load_config(path)
    assert again == cfg
    assert config_hash(again) == config_hash(cfg)
    assert cfg.data.observe_steps == cfg.model.observe_steps and cfg.data.occ_size == cfg.model.occ_size


def test_paper_preset_is_the_published_recipe():
    cfg = run_preset("paper")
    assert cfg.train.lr == 2e-4 and cfg.train.steps == 69_690
    assert cfg.model.encoder.depth == 101 and cfg.model.encoder.dcn and cfg.model.occ_size == (200, 200, 16)


def test_overrides_are_typed_and_change_the_hash():
    cfg = run_preset("debug")
    new = apply_overrides(cfg, ["train.lr=1e-4", "model.latent=rssm", "model.ssp.enabled=false", "model.dmb=false",
                                "model.mln=false", "model.encoder.depth_bins=[1, 45, 1]", "data.root=2024",
                                "model.grid.nx=30", "model.observe_steps=3"])
    assert new.train.lr == 1e-4 and isinstance(new.train.lr, float)
    assert new.model.latent == "rssm" and new.model.ssp.enabled is False
    assert new.model.encoder.depth_bins == (1.0, 45.0, 1.0)
    assert new.data.root == "2024"  # a str field keeps the text even when YAML reads a number
    assert new.model.grid.nx == 30 and new.model.grid.ny == cfg.model.grid.ny
    assert new.data.observe_steps == 3  # the data window follows the model
    assert config_hash(new) != config_hash(cfg) and cfg.train.lr == 1e-3  # the input is not modified


@pytest.mark.parametrize("override, message", [
    ("train.lrr=1", "unknown key 'train.lrr'; did you mean 'train.lr'?"),
    ("model.encoder.depht=50", "did you mean 'model.encoder.depth'?"),
    ("modle.latent=rssm", "did you mean 'model'?"),
    ("train.lr=fast", "train.lr: expected float, got 'fast'"),
    ("train.steps=1.5", "train.steps: expected int, got 1.5"),
    ("train.compile=yes please", "train.compile: expected bool"),
    ("train.amp=bf61", "did you mean 'bf16'?"),
    ("model.image_size=[1, 2, 3]", "model.image_size: expected 2 values"),
    ("train.lr.x=1", "'train.lr' is a value"),
    ("model.latent=rssm", "also set ssp.enabled=False"),
    ("data.observe_steps=7", "data.observe_steps=7 but model.observe_steps=2"),
    ("train.keep_last=0", "train.keep_last=0"),
    ("lr", "must look like key.path=value"),
])
def test_bad_overrides_name_the_key(override, message):
    with pytest.raises(ConfigError, match=None) as err:
        apply_overrides(run_preset("debug"), [override])
    assert message in str(err.value)


def test_yaml_unknown_key_and_wrong_type():
    with pytest.raises(ConfigError, match=r"unknown key 'train.warmup'; did you mean 'train.warmup_steps'\?"):
        from_yaml("train:\n  warmup: 3\n")
    with pytest.raises(ConfigError, match=r"model.encoder.depth: expected int, got 'fifty'"):
        from_yaml("model:\n  encoder:\n    depth: fifty\n")


def test_unknown_preset_suggests():
    with pytest.raises(ConfigError, match="did you mean 'debug'"):
        run_preset("debgu")


def test_command_line_resolution_and_errors(tmp_path, capsys):
    import argparse

    from driveworld.commands import resolve_cli_config
    from driveworld.pretrain import cmd_pretrain, register

    parser = argparse.ArgumentParser(prog="driveworld")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["pretrain", "--preset", "debug", "--data", "/data/idx", "--out", str(tmp_path),
                              "--steps", "7", "--seed", "3", "--set", "train.lr=1e-4", "model.ssp.enabled=false"])
    cfg = resolve_cli_config(args)
    assert (cfg.data.root, cfg.train.steps, cfg.train.seed, cfg.model.seed) == ("/data/idx", 7, 3, 3)
    assert cfg.train.lr == 1e-4 and cfg.model.ssp.enabled is False and args.func is cmd_pretrain
    bad = parser.parse_args(["pretrain", "--preset", "debug", "--data", "x", "--out", str(tmp_path),
                             "--set", "train.lrr=1"])
    assert bad.func(bad) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "did you mean 'train.lr'" in err
    export = parser.parse_args(["export-encoder", str(tmp_path / "none"), str(tmp_path / "enc.safetensors")])
    assert export.func(export) == 2 and "no such file" in capsys.readouterr().err


def test_config_show_prints_the_resolved_yaml(capsys):
    from driveworld.cli import main

    assert main(["config", "show", "--preset", "debug", "--set", "train.lr=1e-4", "model.ssp.frame=own"]) == 0
    shown = from_yaml(capsys.readouterr().out)
    assert shown == apply_overrides(run_preset("debug"), ["train.lr=1e-4", "model.ssp.frame=own"])
    assert main(["config", "show", "--preset", "debug", "--set", "model.ssp.fram=own"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "did you mean 'model.ssp.frame'" in err[0]


def test_a_stored_lss_config_drops_the_retired_cross_attention_keys_and_a_bevformer_one_is_refused():
    from driveworld.config import ConfigError, from_yaml, run_preset, to_yaml

    text = to_yaml(run_preset("debug"))
    old = text.replace("  encoder:\n", "  encoder:\n    sca_heights: 4\n    sca_layers: 1\n", 1)
    assert "sca_heights" in old and from_yaml(old) == run_preset("debug")  # an earlier LSS run.yaml still reads
    bevformer = old.replace("view_transform: lss", "view_transform: bevformer")
    with pytest.raises(ConfigError, match=r"model.encoder: \['sca_heights', 'sca_layers'\]: a run of an earlier"):
        from_yaml(bevformer)
