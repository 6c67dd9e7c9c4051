"""``driveworld experiment`` at the smoke budget: the machinery (worlds, runs, reuse, resume, refusals, report)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
import yaml

from driveworld.cli import main
from driveworld.config import ConfigError
from driveworld.experiment import plan, report, runner
from driveworld.experiment.plan import EXPERIMENTS, resolve_budget
from driveworld.train.compat import resolve_run

SMOKE = resolve_budget("smoke")


@pytest.fixture(scope="module")
def smoke_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("experiment")
    assert main(["--threads", "1", "experiment", "main", "--budget", "smoke", "--seeds", "2", "--out", str(out)]) == 0
    return out


def test_main_runs_every_row_and_seed_and_writes_the_report(smoke_out):
    result = json.loads((smoke_out / "main.json").read_text())
    assert [r["name"] for r in result["rows"]] == ["scratch", "occ_single_frame", "driveworld", "driveworld_ego"]
    for row in result["rows"]:
        assert [f["seed"] for f in row["finetune"]] == [0, 1]
        for f in row["finetune"]:
            assert {"mAP", "NDS", "AMOTA", "IoU_drivable", "minADE", "L2_avg"} <= set(f), f
            # every planning row also drove in closed loop, from its own run directory
            assert f["closed_scenes"] == SMOKE.drive_scenes and 0.0 <= f["closed_pdm_score"] <= 1.0, f
            drive = json.loads((Path(f["run"]) / "drive" / "drive.json").read_text())
            assert drive["policy"].startswith("run:") and drive["aggregate"]["pdm_score"] == f["closed_pdm_score"]
    # the pre-trained rows start from their own pre-training run; scratch from nothing
    assert "pretrain" not in result["rows"][0]
    pre = result["rows"][2]["pretrain"]
    assert pre["steps"] == SMOKE.pretrain_steps and pre["wall_s"] > 0 and "occ_miou_t0" in pre["eval"]
    # the cost names the machine it was measured on, one segment per invocation
    (segment,) = pre["segments"]
    assert segment["steps"] == SMOKE.pretrain_steps and math.isclose(segment["wall_s"], pre["wall_s"])
    assert segment["machine"]["threads"] == 1 and segment["machine"]["cpu"] and "load_avg_1m_end" in \
        segment["machine"]
    assert result["rows"][1]["pretrain"]["run"] != pre["run"] == result["rows"][3]["pretrain"]["run"]
    ego = yaml.safe_load((smoke_out / "finetune" / result["rows"][3]["finetune"][0]["run"].rsplit("/", 1)[1] /
                          "config.yaml").read_text())
    assert ego["downstream"]["use_ego_status"] is True and "_ego_s0" in result["rows"][3]["finetune"][0]["run"]
    for f in result["rows"][2]["finetune"]:
        cfg = yaml.safe_load((smoke_out / "finetune" / f["run"].rsplit("/", 1)[1] / "config.yaml").read_text())
        assert cfg["downstream"]["init"] == pre["run"] and cfg["train"]["seed"] == f["seed"]
    assert result["sizes"]["evaluation"]["split"] == "val" and result["sizes"]["evaluation"]["clips"] > 0
    md = (smoke_out / "main.md").read_text()
    assert "Closed loop: the planner drives" in md and "PDMS↑" in md
    assert "driveworld experiment main --budget smoke --seeds 2" in md
    assert "+ DriveWorld" in md and "Tab. 3" in md and " ± " in md
    assert (smoke_out / "main.png").stat().st_size > 0
    # the label-only baselines are scored on the clips the pre-training runs are scored on
    assert result["baselines"]["val_clips"] == pre["eval"]["val_clips"]
    assert result["baselines"]["all_free_occ_iou_t0"] == 0.0 and "majority_occ_IoU_driveable_surface_t0" in \
        result["baselines"]
    assert "label prior: per-voxel majority" in md and "| driveable_surface |" in md
    assert f"- {pre['run'].rsplit('/', 1)[1]}: {SMOKE.pretrain_steps} steps at " in md
    assert f"on {segment['machine']['cpu']} (cpu, 1 threads of " in md


def test_a_second_invocation_reuses_every_finished_run(smoke_out, capsys):
    evals = sorted(smoke_out.glob("*/*/eval.json"))
    before = {p: p.stat().st_mtime_ns for p in evals}
    assert main(["--threads", "1", "experiment", "main", "--budget", "smoke", "--seeds", "2", "--out",
                 str(smoke_out)]) == 0
    assert "[experiment] fine-tuning" not in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in evals} == before


def test_scale_shares_the_common_runs_and_adds_the_rest(smoke_out, capsys):
    assert main(["--threads", "1", "experiment", "scale", "--budget", "smoke", "--seeds", "1", "--out",
                 str(smoke_out)]) == 0
    printed = capsys.readouterr().out
    assert "pre-training driveworld_half_p3" in printed and "pre-training driveworld_p3 " not in printed
    assert "pre-training driveworld_quarter_p3" in printed
    result = json.loads((smoke_out / "scale.json").read_text())
    fractions = [(r["pretrain_fraction"], r["finetune_fraction"]) for r in result["rows"]]
    assert fractions == [(0.0, 1.0), (0.0, 0.75), (0.25, 1.0), (0.5, 1.0), (1.0, 0.75), (1.0, 1.0)]
    # each share with the scenes it keeps of its world's train split
    pre, ft = result["sizes"]["pretrain"]["scenes"], result["sizes"]["finetune"]["scenes"]
    assert f"| 50% ({math.ceil(pre / 2)} scenes) | 100% ({ft} scenes) |" in (smoke_out / "scale.md").read_text()


def test_report_only_runs_nothing_and_counts_the_seeds_it_has(smoke_out, capsys):
    assert main(["experiment", "main", "--budget", "smoke", "--seeds", "3", "--out", str(smoke_out),
                 "--report-only"]) == 0
    printed = capsys.readouterr().out
    assert "[experiment] fine-tuning" not in printed and not list((smoke_out / "finetune").glob("*_s2"))
    assert " (2/3)" in printed and "--report-only" in (smoke_out / "main.md").read_text()
    # restore the two-seed report the other tests read
    assert main(["experiment", "main", "--budget", "smoke", "--seeds", "2", "--out", str(smoke_out),
                 "--report-only"]) == 0


def test_a_run_of_another_configuration_is_refused_not_overwritten(smoke_out):
    run = next((smoke_out / "finetune").glob("scratch_*_s0"))
    text = (run / "config.yaml").read_text()
    longer = resolve_budget("smoke", finetune_steps=SMOKE.finetune_steps + 1)
    cfg = resolve_run(runner.finetune_config(EXPERIMENTS["main"][0], longer,
                                             smoke_out / "worlds" / "finetune" / "index.npz", "scratch", 0))
    with pytest.raises(ConfigError, match=r"another configuration \(differs in train.steps\)"):
        runner._prepare_run_dir(run, cfg)
    assert (run / "config.yaml").read_text() == text and (run / "eval.json").is_file()


def test_a_world_generated_with_other_arguments_is_refused(smoke_out):
    bigger = plan.Budget(**{**SMOKE.__dict__, "pretrain_scenes": SMOKE.pretrain_scenes + 1})
    with pytest.raises(ConfigError, match="other arguments"):
        runner.ensure_world(bigger, "pretrain", smoke_out)


def test_interrupted_runs_resume_and_unstarted_ones_restart(tmp_path):
    cfg = runner.finetune_config(EXPERIMENTS["main"][0], SMOKE, tmp_path / "index.npz", "scratch", 0)
    empty = tmp_path / "empty"
    (empty / "sub").mkdir(parents=True)
    assert runner._prepare_run_dir(empty, cfg) is False and not empty.exists()
    assert runner._prepare_run_dir(tmp_path / "absent", cfg) is False


def test_a_resumed_run_costs_every_segment_and_names_each_machine(tmp_path):
    run = tmp_path / "pretrain" / "driveworld_p3"
    run.mkdir(parents=True)
    with pytest.raises(runner.ExperimentInterrupted, match="stopped at step 2"):
        runner._timed(run, lambda: {"step": 2, "status": "interrupted"})
    runner._timed(run, lambda: {"step": 3, "status": "completed"})
    cost = json.loads((run / "cost.json").read_text())
    assert [s["steps"] for s in cost["segments"]] == [2, 3] and cost["steps"] == 3
    assert math.isclose(cost["wall_s"], sum(s["wall_s"] for s in cost["segments"]))
    pre = {"run": str(run), **cost}
    text = report.machines_text({"rows": [{"pretrain": pre}]})
    assert text.count("driveworld_p3:") == 1 and "2 steps at " in text and "; then 3 steps at " in text
    # a cost written before segments were recorded is reported as such, not as an unknown machine
    old = {"run": str(run), "wall_s": 60.0, "steps": 3}
    assert "driveworld_p3: machine not recorded" in report.machines_text({"rows": [{"pretrain": old}]})
    assert report.machines_text({"rows": [{"name": "scratch"}]}) == ""
    # resuming such a run keeps its earlier time as a segment of unknown machine
    (run / "cost.json").write_text(json.dumps({"wall_s": 60.0, "steps": 2}))
    runner._timed(run, lambda: {"step": 3, "status": "completed"})
    cost = json.loads((run / "cost.json").read_text())
    assert cost["segments"][0] == {"wall_s": 60.0, "steps": 2, "machine": None} and len(cost["segments"]) == 2
    assert math.isclose(cost["wall_s"], 60.0 + cost["segments"][1]["wall_s"])
    text = report.machines_text({"rows": [{"pretrain": {"run": str(run), **cost}}]})
    assert "to step 2: 1.0 min, machine not recorded; then 3 steps at " in text


def test_a_run_locked_by_another_process_is_waited_for(tmp_path):
    import subprocess
    import sys
    import time

    run = tmp_path / "finetune" / "some_run"
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from pathlib import Path; "
                               "from driveworld.experiment.runner import run_lock\n"
                               f"with run_lock(Path({str(run)!r})):\n print('held', flush=True); time.sleep(1.5)"],
                              stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    said, start = [], time.monotonic()
    with runner.run_lock(run, said.append):
        waited = time.monotonic() - start
    holder.wait()
    assert said and "another process" in said[0] and waited > 0.5


def test_every_ablation_variant_is_a_valid_configuration(tmp_path):
    from driveworld.pretrain import build_model

    for row in EXPERIMENTS["ablation"]:
        if row.pretraining is not None:
            cfg = runner.pretrain_config(row.pretraining, SMOKE, tmp_path / "i.npz")
            assert (cfg.model.latent == "rssm") == row.flags[0]
            assert (cfg.model.ssp.enabled, cfg.model.dmb, cfg.model.mln, cfg.model.task_prompt) == row.flags[1:]
            build_model(cfg)
        ft = runner.finetune_config(row, SMOKE, tmp_path / "i.npz", "scratch", 0)
        assert ft.model.task_prompt == (row.pretraining is None or row.flags[4])


def test_budget_errors_name_the_choice():
    with pytest.raises(ConfigError, match="unknown budget 'huge'"):
        resolve_budget("huge")
    with pytest.raises(ConfigError, match="--finetune-steps must be >= 1"):
        resolve_budget("cpu", finetune_steps=-1)
    assert resolve_budget("cpu", pretrain_steps=7).pretrain_steps == 7


def _fake(values_by_row: dict[str, list[float]], name: str = "ablation") -> dict:
    rows = []
    for row in EXPERIMENTS[name]:
        vals = values_by_row.get(row.name, [])
        rows.append({"name": row.name, "label": row.label, "flags": list(row.flags),
                     "pretrain_fraction": 0.0 if row.pretraining is None else row.pretraining.fraction,
                     "finetune_fraction": row.finetune_fraction, "seeds": list(range(len(vals))),
                     "finetune": [{"seed": i, "mAP": v, "NDS": math.nan} for i, v in enumerate(vals)]})
    return {"experiment": name, "budget": SMOKE.__dict__, "sizes": {}, "rows": rows}


def test_tables_report_mean_and_sample_std_and_dash_for_missing():
    assert report.mean_std([1.0, 2.0, 3.0]) == (2.0, 1.0)
    assert report.cell([0.5]) == "0.500 ± 0.000"
    table = report.ablation_table(_fake({"rssm": [0.1, 0.3], "scratch": [0.2]}))
    lines = table.splitlines()
    assert lines[0].startswith("| RSSM | SSP | DMB | MLN | Task Prompt | mAP↑ | NDS↑")
    assert lines[3].startswith("| ✓ |  |  |  |  | 0.200 ± 0.141 | - |")  # rssm; NaN NDS prints '-'
    assert lines[-1].startswith("|  | ✓ | ✓ | ✓ | ✓ | - |")  # full model, no seeds run


def test_report_files_are_written(tmp_path):
    paths = report.write_report(_fake({"scratch": [0.1, 0.2], "driveworld": [0.3]}, "scale"), tmp_path, "cmd")
    assert json.loads(paths["json"].read_text())["command"] == "cmd"
    assert "| 100% (? scenes) | 75% (? scenes) |" in paths["md"].read_text() and paths["png"].stat().st_size > 0


def test_the_scale_table_counts_the_scenes_each_share_keeps():
    result = _fake({"scratch": [0.1], "driveworld_quarter": [0.2], "driveworld_ft75": [0.3]}, "scale")
    result["sizes"] = {"pretrain": {"scenes": 36}, "finetune": {"scenes": 6}}
    lines = report.scale_table(result).splitlines()
    assert lines[0].startswith("| Pre-train | Fine-tune |")
    assert lines[2].startswith("| 0% (0 scenes) | 100% (6 scenes) | 0.100 ± 0.000 |")
    assert lines[4].startswith("| 25% (9 scenes) | 100% (6 scenes) | 0.200 ± 0.000 |")
    assert lines[6].startswith("| 100% (36 scenes) | 75% (5 scenes) | 0.300 ± 0.000 |")


def test_temporal_compares_single_frame_and_temporal_fine_tuning_without_a_pretraining_world(tmp_path):
    out = tmp_path / "exp"
    assert main(["--threads", "1", "experiment", "temporal", "--budget", "smoke", "--seeds", "1", "--out",
                 str(out)]) == 0
    assert not (out / "worlds" / "pretrain").exists() and not (out / "pretrain").exists()
    result = json.loads((out / "temporal.json").read_text())
    assert [r["name"] for r in result["rows"]] == ["single_frame", "temporal"] and "pretrain" not in result["sizes"]
    for row, temporal in zip(result["rows"], (False, True), strict=True):
        (f,) = row["finetune"]
        assert {"mAP", "mAVE", "minADE", "L2_avg"} <= set(f), f
        cfg = yaml.safe_load((Path(f["run"]) / "config.yaml").read_text())
        assert cfg["downstream"]["temporal"] is temporal and cfg["downstream"]["init"] == "scratch"
    md = (out / "temporal.md").read_text()
    assert "| Temporal (T observed frames) |" in md and "mAVE↓" in md and "Pre-training runs" not in md


def test_probe_trains_heads_on_each_rows_frozen_cached_encoder(smoke_out, capsys):
    from safetensors.torch import load_file

    from driveworld.train.checkpoint import find_latest

    assert main(["--threads", "1", "experiment", "probe", "--budget", "smoke", "--seeds", "2", "--out",
                 str(smoke_out)]) == 0
    printed = capsys.readouterr().out
    assert printed.count("[experiment] caching the frozen") == 3 and "[experiment] pre-training" not in printed
    result = json.loads((smoke_out / "probe.json").read_text())
    assert [r["name"] for r in result["rows"]] == ["scratch", "occ_single_frame", "driveworld"]
    pre = result["rows"][2]["pretrain"]["run"]
    pre_weights = load_file(find_latest(Path(pre) / "checkpoints"))
    for row in result["rows"]:
        assert [f["seed"] for f in row["finetune"]] == [0, 1]
        for f in row["finetune"]:
            assert "/probe/" in f["run"] and f["step"] == SMOKE.probe_steps and {"mAP", "minADE", "L2_avg"} <= set(f)
    runs = [Path(f["run"]) for f in result["rows"][2]["finetune"]]
    probes = [load_file(find_latest(r / "checkpoints")) for r in runs]
    for probe in probes:  # the frozen encoder is the pre-trained one, in every seed
        for k in ("encoder.backbone.conv1.weight", "encoder.view_transform.depth_net.weight", "prompt.generator.seed"):
            if k in pre_weights:
                torch.testing.assert_close(probe[k], pre_weights[k])
        assert sum(k.startswith("encoder.") for k in probe) > 0
    heads = [k for k in probes[0] if k.startswith("heads.detection.")]
    assert any(not torch.equal(probes[0][k], probes[1][k]) for k in heads)  # seeds differ in the heads
    md = (smoke_out / "probe.md").read_text()
    assert "| Random frozen encoder |" in md and "driveworld experiment probe --budget smoke --seeds 2" in md
    assert f"{SMOKE.probe_steps} probe steps" in md


def test_probe_ablation_probes_tab1s_pretrainings_and_shares_the_probe_rows():
    rows = EXPERIMENTS["probe_ablation"]
    ablation = [r for r in EXPERIMENTS["ablation"] if r.pretraining is not None]
    assert rows[0].pretraining is None and [r.pretraining for r in rows[1:]] == [r.pretraining for r in ablation]
    assert [r.flags for r in rows[1:]] == [r.flags for r in ablation]
    probe = {r.name: plan.probe_dir_name(r, SMOKE, 0) for r in EXPERIMENTS["probe"]}
    mine = {r.name: plan.probe_dir_name(r, SMOKE, 0) for r in rows}
    assert mine["scratch"] == probe["scratch"] and mine["driveworld"] == probe["driveworld"]  # the same runs


def test_ablation_verdicts_read_tab1_row_by_row_and_against_the_random_encoder():
    result = _fake({"scratch": [0.10, 0.11, 0.12], "rssm": [0.20, 0.21, 0.22], "mssm_ssp": [0.30, 0.31, 0.32],
                    "mssm_ssp_dmb": [0.30, 0.35, 0.40], "mssm_ssp_dmb_mln": [0.31, 0.32, 0.33],
                    "driveworld": [0.50, 0.51]}, "probe_ablation")
    text = report.ablation_verdicts(result)
    (line,) = [x for x in text.splitlines() if x.startswith("- detection, mAP")]  # NDS is NaN: no line of its own
    parts = line.split(": ", 1)[1].split("; ")
    assert parts[0].startswith("MSSM: SSP vs RSSM: yes (0.100 against 2 std = 0.020)")
    assert parts[1].startswith("MSSM: SSP + DMB vs MSSM: SSP: no (0.040 against 2 std = 0.100)")
    assert parts[-1].startswith("MSSM: SSP + DMB + MLN + Task Prompt vs Random frozen encoder: yes (0.395")
    assert len(parts) == 5
    assert report.ablation_verdicts(_fake({}, "probe_ablation")) == ""


def test_probe_ablation_report_only_runs_nothing_and_writes_tab1s_layout(smoke_out, capsys):
    before = sorted(p.name for p in (smoke_out / "pretrain").iterdir())
    assert main(["--threads", "1", "experiment", "probe_ablation", "--budget", "smoke", "--seeds", "2", "--out",
                 str(smoke_out), "--report-only"]) == 0
    assert sorted(p.name for p in (smoke_out / "pretrain").iterdir()) == before
    assert "[experiment] probing" not in capsys.readouterr().out
    result = json.loads((smoke_out / "probe_ablation.json").read_text())
    assert [r["name"] for r in result["rows"]] == [r.name for r in EXPERIMENTS["probe_ablation"]]
    md = (smoke_out / "probe_ablation.md").read_text()
    assert "| RSSM | SSP | DMB | MLN | Task Prompt | mAP↑ |" in md and f"{SMOKE.probe_steps} probe steps" in md
    assert "| Random frozen encoder |" in md


def test_detection_fine_tunes_mains_initialisations_on_detection_alone_on_its_own_world(smoke_out, capsys):
    pretrained = sorted(p.name for p in (smoke_out / "pretrain").iterdir())
    assert main(["--threads", "1", "experiment", "detection", "--budget", "smoke", "--seeds", "1", "--out",
                 str(smoke_out)]) == 0
    assert "[experiment] pre-training" not in capsys.readouterr().out  # main's pre-trainings, shared
    assert sorted(p.name for p in (smoke_out / "pretrain").iterdir()) == pretrained
    world = json.loads((smoke_out / "worlds" / "detection" / "world.json").read_text())
    sim = world["sim"]
    assert sim[sim.index("--seed") + 1] == "900" and sim[sim.index("--scenes") + 1] == str(SMOKE.detection_scenes)
    assert world["prepare"][world["prepare"].index("--occ") + 1] == "none"
    result = json.loads((smoke_out / "detection.json").read_text())
    assert [r["name"] for r in result["rows"]] == ["scratch", "occ_single_frame", "driveworld"]
    assert result["sizes"]["evaluation"]["world"] == "detection" and result["budget"]["sized_for"] == "detection"
    main_runs = {f["run"] for r in json.loads((smoke_out / "main.json").read_text())["rows"] for f in r["finetune"]}
    for row in result["rows"]:
        (f,) = row["finetune"]
        assert "mAP" in f and "AP_car" in f and "IoU_drivable" not in f and "L2_avg" not in f, f
        assert f["run"] not in main_runs and f["run"].endswith("_det_s0")
        cfg = yaml.safe_load((Path(f["run"]) / "config.yaml").read_text())
        assert cfg["downstream"]["tasks"] == ["detection"] and cfg["downstream"]["temporal"] is False
        assert cfg["train"]["steps"] == SMOKE.detection_steps and "worlds/detection/" in cfg["data"]["root"]
        if row["name"] != "scratch":
            assert cfg["downstream"]["init"] == row["pretrain"]["run"]
    md = (smoke_out / "detection.md").read_text()
    assert f"{SMOKE.detection_steps} fine-tuning steps" in md and "| + DriveWorld |" in md
    assert "mATE↓" in md and "car AP↑" in md and "IoU-road" not in md


def test_detection_report_states_the_verdicts_on_detection_only():
    result = _fake({"scratch": [0.080, 0.085, 0.090], "occ_single_frame": [0.09, 0.10, 0.11],
                    "driveworld": [0.20, 0.21, 0.22]}, "detection")
    md = report.markdown(result, "cmd")
    (line,) = [x for x in md.splitlines() if x.startswith("- detection, mAP")]
    assert "DriveWorld vs scratch: yes (0.125 against 2 std = 0.020)" in line
    assert "single-frame occupancy vs scratch: no (0.015 against 2 std = 0.020)" in line
    assert "DriveWorld vs single-frame occupancy: yes" in line
    assert not [x for x in md.splitlines() if x.startswith("- mapping")]
    assert "| Initialisation | pre-training cost | mAP↑ | NDS↑ | mATE↓ |" in md
