"""Interrupted subprocess runs resumed to the end repeat the uninterrupted run exactly (``kill_resume.py``)."""

from __future__ import annotations

import json

from tests.train import kill_resume


def test_sigkill_at_random_steps_then_resume_is_identical(tmp_path, capsys):
    assert kill_resume.main(["--trials", "2", "--steps", "8", "--work", str(tmp_path)]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["identical"] == 2 and all(t["events"] for t in summary["results"])


def test_sigterm_saves_a_checkpoint_and_exits_zero(tmp_path, capsys):
    # with a data worker in the process group, which must survive the signal until the checkpoint is saved
    assert kill_resume.main(["--trials", "1", "--steps", "8", "--signal", "TERM", "--workers", "1", "--seed", "1",
                             "--work", str(tmp_path)]) == 0
    (event,) = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["results"][0]["events"]
    assert event["returncode"] == 0 and event["checkpoint"] == event["logged"]
