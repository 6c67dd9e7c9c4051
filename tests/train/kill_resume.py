"""Kill-and-resume trials: training must continue exactly where an uninterrupted run would be.

    python tests/train/kill_resume.py --trials 20                  # SIGKILL at random steps, 20 trials
    python tests/train/kill_resume.py --trials 3 --kills 3         # three kills per trial before finishing
    python tests/train/kill_resume.py --trials 1 --signal TERM     # graceful stop: exit 0 and a checkpoint

Each trial runs ``synthetic_run.py`` in a subprocess, sends the signal once the run has logged a random step
(plus a random fraction of a step, so some signals land while a checkpoint is being written), resumes in a
new subprocess for every further kill, finally resumes in this process to the end, and compares every logged
value but the timing with an uninterrupted run in this process. Prints one JSON summary; exit status 0 iff every
trial is identical.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from driveworld.train.checkpoint import find_latest  # noqa: E402
from driveworld.train.logging import read_metrics  # noqa: E402
from tests.train.synthetic_run import parse, run  # noqa: E402

SCRIPT = Path(__file__).with_name("synthetic_run.py")
TIMING = ("clips_per_s",)


def history(out: Path) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in TIMING} for r in read_metrics(out)]


def _last_step(out: Path) -> int:
    records = read_metrics(out)
    return records[-1]["step"] if records else 0


def interrupt(out: Path, run_args: list[str], at_step: int, sig: signal.Signals, rng: random.Random,
              resume: bool, timeout: float = 300.0) -> dict:
    """Start a run in a subprocess, send ``sig`` once it has logged ``at_step``; returns what happened."""
    cmd = [sys.executable, str(SCRIPT), "--out", str(out), *run_args, *(["--resume"] if resume else [])]
    with open(out.parent / f"{out.name}.log", "a") as log:
        # A session of its own: the signal goes to the process group, data workers included, as a terminal's
        # Ctrl-C or a cluster scheduler's preemption would.
        proc = subprocess.Popen(cmd, stdout=log, stderr=log, start_new_session=True)
        deadline = time.monotonic() + timeout
        while proc.poll() is None and _last_step(out) < at_step:
            if time.monotonic() > deadline:
                proc.kill()
                raise TimeoutError(f"{cmd} did not reach step {at_step} in {timeout:.0f} s")
            time.sleep(0.01)
        if proc.poll() is None:
            time.sleep(rng.uniform(0.0, 0.15))
            os.killpg(proc.pid, sig)
        rc = proc.wait(timeout=timeout)
    latest = find_latest(out)
    return {"signal_after_step": at_step, "logged": _last_step(out), "returncode": rc,
            "checkpoint": None if latest is None else int(latest.name[5:12])}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--kills", type=int, default=1, help="interruptions per trial")
    p.add_argument("--signal", choices=["KILL", "TERM", "INT"], default="KILL")
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--ckpt-every", type=int, default=2)
    p.add_argument("--clips", type=int, default=6)
    p.add_argument("--workers", type=int, default=0, help="data loader workers")
    p.add_argument("--seed", type=int, default=0, help="seed of the interruption points")
    p.add_argument("--work", default=None, help="directory for the runs (default: a temporary one)")
    args = p.parse_args(argv)
    sig = signal.Signals[f"SIG{args.signal}"]
    run_args = ["--steps", str(args.steps), "--clips", str(args.clips), "--set",
                f"train.ckpt_every={args.ckpt_every}", "train.eval_clips=1",
                f"data.num_workers={args.workers}"]
    rng = random.Random(args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(args.work or tmp)
        reference = work / "reference"
        run(parse(["--out", str(reference), *run_args]))
        expected = history(reference)
        trials = []
        for i in range(args.trials):
            out = work / f"trial{i:03d}"
            events = []
            # A graceful signal must land before the last step ends: afterwards the run is complete and the
            # default handler is back (the final evaluation is simply redone on resume).
            last = args.steps - (1 if sig == signal.SIGKILL else 3)
            for k in range(args.kills):
                if _last_step(out) + 1 > last:
                    break
                at = rng.randint(_last_step(out) + 1, last)
                events.append(interrupt(out, run_args, at, sig, rng, resume=k > 0))
            run(parse(["--out", str(out), *run_args, "--resume"]))
            graceful = sig != signal.SIGKILL
            clean = all(e["returncode"] == 0 and e["checkpoint"] == e["logged"] for e in events) if graceful else True
            trials.append({"trial": i, "events": events, "identical": history(out) == expected,
                           "clean_exit": clean})
    ok = all(t["identical"] and t["clean_exit"] for t in trials)
    print(json.dumps({"signal": args.signal, "trials": len(trials), "steps": args.steps,
                      "identical": sum(t["identical"] for t in trials), "ok": ok, "results": trials}))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
