"""The cpu preset's pre-training step with some functions or methods taken from an earlier source tree, against the
current code, side by side in one process: the same weights and batch, steps alternating.

    git archive <commit> src | tar -x -C /tmp/before
    OMP_NUM_THREADS=1 python scripts/bench_step_ab.py --before /tmp/before/src \\
        --swap driveworld.models.losses:occupancy_ce --swap driveworld.models.decoders:OccupancyHead._to_grid

Each ``--swap module:name`` loads that module's file from the earlier tree under another module name (its imports
resolve to the current package) and, around every "before" step, puts its ``name`` (a function, or a class's
method) in place of the current one. Prints one JSON object (``bench.ab.compare``): each variant's median step
seconds and the "before" step's loss and gradient differences relative to the current code's.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.util
import json
import sys
from collections.abc import Iterator
from pathlib import Path

import torch

from driveworld.bench.ab import compare
from driveworld.bench.step import make_step
from driveworld.models.build import preset


def _earlier(src: Path, module: str):
    name = "before_" + module.replace(".", "_")
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, src / (module.replace(".", "/") + ".py"))
        loaded = importlib.util.module_from_spec(spec)
        sys.modules[name] = loaded
        spec.loader.exec_module(loaded)
    return sys.modules[name]


def _swaps(src: Path, specs: list[str]) -> list[tuple[object, str, object]]:
    """(owner, attribute, earlier value) per ``module:name``: the owner is the current module or class."""
    out = []
    for spec in specs:
        module, _, qualname = spec.partition(":")
        owner, earlier = importlib.import_module(module), _earlier(src, module)
        *path, attr = qualname.split(".")
        for part in path:
            owner, earlier = getattr(owner, part), getattr(earlier, part)
        out.append((owner, attr, getattr(earlier, attr)))
    return out


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--before", type=Path, required=True, help="the earlier tree's src/ folder")
    p.add_argument("--swap", action="append", required=True, metavar="MODULE:NAME")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=6)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    swaps = _swaps(args.before, args.swap)

    @contextlib.contextmanager
    def before() -> Iterator[None]:
        current = [(owner, attr, owner.__dict__[attr]) for owner, attr, _ in swaps]
        for owner, attr, value in swaps:
            setattr(owner, attr, value)
        try:
            yield
        finally:
            for owner, attr, value in current:
                setattr(owner, attr, value)

    variants = {"now": (make_step(preset("cpu"), 1, torch.device("cpu"), "fp32"), contextlib.nullcontext),
                "before": (make_step(preset("cpu"), 1, torch.device("cpu"), "fp32"), before)}
    print(json.dumps({"threads": args.threads, "swaps": args.swap, **compare(variants, args.rounds)}, indent=1))


if __name__ == "__main__":
    main()
