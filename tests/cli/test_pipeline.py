"""The whole command line on a generated world: sim -> prepare -> pretrain -> finetune -> evaluate -> visualize."""

from __future__ import annotations

import json

import pytest

from driveworld.cli import main
from tests.cli.conftest import make_world


@pytest.fixture(scope="module")
def index(tmp_path_factory):
    return make_world(tmp_path_factory.mktemp("pipeline") / "world", scenes=2, seed=2) / "index.npz"


def test_pretrain_finetune_evaluate_visualize(index, tmp_path, capsys):
    pre, ft = tmp_path / "pre", tmp_path / "ft"
    common = ["--preset", "debug", "--data", str(index), "--steps", "3", "--set", "train.eval_clips=2"]
    assert main(["pretrain", "--out", str(pre), *common]) == 0
    pre_eval = json.loads((pre / "eval.json").read_text())
    assert {"occ_miou_t0", "occ_miou_t+1", "action_l1_speed_future", "action_l1_steering_observed"} <= set(pre_eval)
    assert main(["finetune", "--out", str(ft), "--init", str(pre), "--tasks", "detection,mapping,planning",
                 *common]) == 0
    metrics = json.loads((ft / "eval.json").read_text())
    for key in ("mAP", "NDS", "IoU_drivable", "L2_1s", "col_1s", "L2_1s_stp3"):
        assert key in metrics, key
    capsys.readouterr()
    assert main(["evaluate", str(ft)]) == 0
    assert "Tab. 3" in capsys.readouterr().out
    viz = tmp_path / "viz"
    assert main(["visualize", str(pre), "--out", str(viz)]) == 0
    for name in ("occupancy_now.png", "occupancy_future.gif", "cameras.png", "prompt_features.png", "curves.png"):
        assert (viz / name).stat().st_size > 0, name


def test_finetune_evaluates_every_eval_every_steps(index, tmp_path):
    """train.eval_every scores the first train.eval_clips val clips during fine-tuning, as in pre-training."""
    run = tmp_path / "ft"
    assert main(["finetune", "--preset", "debug", "--data", str(index), "--out", str(run), "--init", "scratch",
                 "--tasks", "detection,mapping", "--steps", "2",
                 "--set", "train.eval_every=1", "train.eval_clips=1", "train.log_every=1"]) == 0
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    evaluated = [r for r in records if "eval/mAP" in r]
    assert [r["step"] for r in evaluated] == [1, 2]
    assert all({"eval/NDS", "eval/IoU_drivable"} <= set(r) for r in evaluated)
    assert not any(k.startswith("eval/") and "occ_miou" in k for r in records for k in r)


def test_finetune_rejects_unknown_tasks_and_bad_fraction(index, tmp_path, capsys):
    assert main(["finetune", "--preset", "debug", "--data", str(index), "--out", str(tmp_path / "a"),
                 "--tasks", "detection,dancing"]) == 2
    assert "dancing" in capsys.readouterr().err
    assert main(["finetune", "--preset", "debug", "--data", str(index), "--out", str(tmp_path / "b"),
                 "--fraction", "1.5", "--steps", "1"]) == 2
    assert "fraction" in capsys.readouterr().err
    assert main(["finetune", "--preset", "debug", "--data", str(index), "--out", str(tmp_path / "c"),
                 "--steps", "1", "--set", f"data.extra_train=[{index}]"]) == 2
    assert "extra_train" in capsys.readouterr().err


def test_fifty_steps_on_the_tiny_world_lower_the_loss(index, tmp_path):
    run = tmp_path / "pre50"
    assert main(["pretrain", "--preset", "debug", "--data", str(index), "--out", str(run), "--steps", "50",
                 "--set", "train.eval_clips=1", "train.ckpt_every=50", "data.augment=false"]) == 0
    losses = [json.loads(line)["loss"] for line in (run / "metrics.jsonl").read_text().splitlines()
              if "loss" in json.loads(line)]
    assert len(losses) >= 40
    first, last = sum(losses[:10]) / 10, sum(losses[-10:]) / 10
    assert last < 0.9 * first, (first, last)


def test_occupancy_baselines_score_free_as_zero(index):
    from driveworld.tools.baselines import occupancy_baselines

    scores = occupancy_baselines(str(index), preset="debug", train_every=3, split="train")
    assert scores["all_free_occ_iou_t0"] == 0.0
    assert 0.0 < scores["majority_occ_iou_t0"] <= 1.0 and "majority_occ_miou_t+1" in scores


def test_score_run_puts_a_run_next_to_the_prior_on_the_same_clips(index, tmp_path, capsys):
    from driveworld.tools import diagnose
    from driveworld.tools.baselines import occupancy_baselines

    run = tmp_path / "pre"
    assert main(["pretrain", "--preset", "debug", "--data", str(index), "--out", str(run), "--steps", "2",
                 "--set", "train.eval_clips=1"]) == 0
    result = diagnose.score_split(run, str(index), "train", every=2)
    every_clip = occupancy_baselines(str(index), preset="debug", split="train")
    every_other = occupancy_baselines(str(index), preset="debug", split="train", every=2)
    assert result["clips"] == every_other["val_clips"] == -(-every_clip["val_clips"] // 2)
    assert result["prior_occ_miou_t0"] == every_other["majority_occ_miou_t0"]
    assert 0.0 <= result["occ_miou_t0"] <= 1.0 and "occ_miou_t+1" in result and "prior_occ_iou_t+1" in result
    capsys.readouterr()
    assert diagnose.main([str(index), "--score-run", str(run), "--split", "train", "--every", "2"]) == 0
    assert json.loads(capsys.readouterr().out)["clips"] == result["clips"]
    with pytest.raises(ValueError, match="every"):
        diagnose.score_split(run, str(index), "train", every=0)
    # zeros in place of the state BEV: a DriveWorld model whose decoder reads m(h~, s) scores differently
    zeroed = diagnose.score_split(run, str(index), "train", every=2, zero_state=True)
    assert zeroed["zero_state"] and not result["zero_state"] and zeroed["clips"] == result["clips"]
    assert zeroed["prior_occ_miou_t0"] == result["prior_occ_miou_t0"]
    assert any(zeroed[k] != result[k] for k in result if k.startswith("occ_miou"))
    single = tmp_path / "single"
    assert main(["pretrain", "--preset", "debug", "--data", str(index), "--out", str(single), "--steps", "1",
                 "--set", "train.eval_clips=1", "objective=occ_single_frame"]) == 0
    with pytest.raises(ValueError, match="zero-state needs a DriveWorld run"):
        diagnose.score_split(single, str(index), "train", every=2, zero_state=True)
    # a run trained on more indices is scored on the given one alone
    more = tmp_path / "more"
    assert main(["pretrain", "--preset", "debug", "--data", str(index), "--out", str(more), "--steps", "1",
                 "--set", "train.eval_clips=1", f"data.extra_train=[{index}]"]) == 0
    assert diagnose.score_split(more, str(index), "train", every=2)["clips"] == result["clips"]
