"""Opening a run directory removes the temporaries a killed run left in it, and says so (docs/reliability.md row 54)."""

from __future__ import annotations

import os
import subprocess
import sys

from driveworld.config import run_preset
from driveworld.files import TEMP_PREFIX
from driveworld.train.rundir import open_run_dir


def test_opening_a_run_sweeps_a_killed_runs_temporaries(tmp_path, capsys):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    pid = int(dead.stdout)  # a process that has exited: its temporaries are stale
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    stale = [run / f"{TEMP_PREFIX}{pid}-0123abcd-config.yaml",
             run / "checkpoints" / f"{TEMP_PREFIX}{pid}-89abcdef-step_0000002.safetensors"]
    live = run / f"{TEMP_PREFIX}{os.getpid()}-0123abcd-metrics.jsonl"  # this process: still writing
    for path in (*stale, live):
        path.write_bytes(b"partial")
    open_run_dir(run_preset("debug"), run, resume=False, is_main=True)
    assert not any(p.exists() for p in stale) and live.exists()
    err = capsys.readouterr().err
    assert err.count("driveworld run: 1 temporary file(s) left in") == 2 and "config.yaml" in err
    assert (run / "config.yaml").is_file()
