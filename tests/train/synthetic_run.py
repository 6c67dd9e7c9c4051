"""Pre-train on synthetic clips: the subprocess of the SIGTERM, kill-and-resume and torchrun tests.

    python tests/train/synthetic_run.py --out DIR --steps 12 --set train.ckpt_every=2 [--resume]
    torchrun --standalone --nproc_per_node 2 tests/train/synthetic_run.py --out DIR --dump-weights ...

Prints the run summary as one JSON line (rank 0); ``--dump-weights`` makes every rank write its final weights
to ``DIR/rank<r>.safetensors``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from safetensors.torch import save_file  # noqa: E402

from driveworld import pretrain  # noqa: E402
from driveworld.config import apply_overrides, run_preset  # noqa: E402
from tests.train.synthetic import synthetic_factory  # noqa: E402

# Debug preset without the task prompt (its text encoder takes seconds to load in every process).
FAST = ["model.task_prompt=false"]


def parse(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", required=True)
    p.add_argument("--steps", type=int, default=12)
    p.add_argument("--clips", type=int, default=8)
    p.add_argument("--set", dest="overrides", action="extend", nargs="+", default=[])
    p.add_argument("--resume", action="store_true")
    p.add_argument("--dump-weights", action="store_true")
    return p.parse_args(argv)


def run(args: argparse.Namespace) -> dict:
    cfg = apply_overrides(run_preset("debug"), [*FAST, f"train.steps={args.steps}", *args.overrides])
    models = []
    build = pretrain.build_model

    def keep_model(c):  # every rank's model object, to dump the weights it ends with
        models.append(build(c))
        return models[-1]

    pretrain.build_model = keep_model
    try:
        summary = pretrain.run_pretrain(cfg, Path(args.out), resume=args.resume,
                                        dataset_factory=synthetic_factory(args.clips))
    finally:
        pretrain.build_model = build
    if args.dump_weights:
        out = Path(args.out) / f"rank{os.environ.get('RANK', '0')}.safetensors"
        save_file({k: v.contiguous() for k, v in models[0].state_dict().items()}, str(out))
    return summary


if __name__ == "__main__":
    summary = run(parse())
    if summary["rank"] == 0:
        print(json.dumps(summary))
