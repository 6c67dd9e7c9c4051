"""``driveworld experiment {main,ablation,scale,probe,probe_ablation,detection,temporal}``: the paper's relative
claims, on the embedded world.

    driveworld experiment main --budget cpu --seeds 3 --out runs/exp        # Tabs. 3-8: scratch / 3D occ / DriveWorld
    driveworld experiment ablation --budget cpu --seeds 3 --out runs/exp    # Tab. 1
    driveworld experiment scale --budget cpu --seeds 3 --out runs/exp       # Tab. 2
    driveworld experiment probe --budget cpu --seeds 3 --out runs/exp       # main's rows, encoders frozen
    driveworld experiment probe_ablation --budget cpu --seeds 3 --out runs/exp   # Tab. 1's rows, encoders frozen
    driveworld experiment detection --budget cpu --seeds 3 --out runs/exp   # main's rows on detection, 128 scenes
    driveworld experiment temporal --budget cpu --seeds 3 --out runs/exp    # temporal vs single-frame fine-tuning
    driveworld experiment ablation --budget cpu --pretrain-steps 200 --seeds 2 --out runs/exp   # a smaller budget
    driveworld experiment main --budget gpu --seeds 3 --out runs/exp_gpu    # one H100 + 16 cores, minutes
    driveworld experiment probe --budget gpu --dry-run --out runs/dry       # its path at CI sizes, on a CPU

The three share worlds and the runs they have in common when given the same ``--out``; running a command again
resumes interrupted runs and skips finished ones, so an experiment can be stopped (Ctrl-C, SIGTERM) and
continued; ``--report-only`` writes the tables from what has finished so far. ``--dry-run`` runs the budget's
code path (model preset and overrides, report) at smoke sizes (``plan.dry_run``); its report says so. Writes
``<experiment>.json``, ``.md`` (the tables, with the command that made them) and ``.png``. See ``plan`` for the
budgets, variants and data splits and ``report`` for the tables.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from driveworld.config import ConfigError
from driveworld.data import DataError
from driveworld.experiment.plan import BUDGETS, EXPERIMENTS, resolve_budget
from driveworld.experiment.report import write_report
from driveworld.experiment.runner import ExperimentInterrupted, run_experiment


def cmd_experiment(args: argparse.Namespace) -> int:
    try:
        budget = resolve_budget(args.budget, args.pretrain_steps, args.finetune_steps, args.probe_steps,
                                dry=args.dry_run, experiment=args.name)
        result = run_experiment(args.name, budget, list(range(args.seeds)), args.out, report_only=args.report_only)
    except (ConfigError, DataError, FileExistsError) as err:
        print(f"driveworld experiment: error: {err}", file=sys.stderr)
        return 2
    except ExperimentInterrupted as err:  # a graceful stop, as `driveworld pretrain` on SIGTERM: exit 0
        print(f"[experiment] interrupted: {err}", flush=True)
        return 0
    command = shlex.join(["driveworld", "experiment", args.name, "--budget", args.budget, "--seeds", str(args.seeds),
                          "--out", str(args.out),
                          *(["--pretrain-steps", str(args.pretrain_steps)] if args.pretrain_steps else []),
                          *(["--finetune-steps", str(args.finetune_steps)] if args.finetune_steps else []),
                          *(["--probe-steps", str(args.probe_steps)] if args.probe_steps else []),
                          *(["--report-only"] if args.report_only else []),
                          *(["--dry-run"] if args.dry_run else [])])
    paths = write_report(result, Path(args.out), command)
    print(f"[experiment] {args.name}: tables {paths['md']}, results {paths['json']}, plot {paths['png']}")
    print(paths["md"].read_text())
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("experiment", help="pre-training variants x fine-tuning seeds -> the paper's tables",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("name", choices=sorted(EXPERIMENTS))
    p.add_argument("--budget", choices=sorted(BUDGETS), default="cpu")
    p.add_argument("--seeds", type=int, default=3, help="fine-tuning seeds 0..N-1 per row")
    p.add_argument("--out", default="runs/experiment")
    p.add_argument("--pretrain-steps", type=int, default=None, help="override the budget's pre-training steps")
    p.add_argument("--finetune-steps", type=int, default=None,
                   help="override the budget's fine-tuning steps (detection: its detection steps)")
    p.add_argument("--probe-steps", type=int, default=None, help="override the budget's probe steps (probe)")
    p.add_argument("--report-only", action="store_true",
                   help="run nothing: write the tables from the runs finished so far (counts seeds per cell)")
    p.add_argument("--dry-run", action="store_true",
                   help="the budget's code path at smoke sizes (CI, on a CPU): its numbers are no results")
    p.set_defaults(func=cmd_experiment)
