"""The cpu preset's pre-training step with the image backbone's activations in channels-last layout (the default)
against contiguous NCHW, side by side in one process: the same model weights and batch, steps alternating.

    OMP_NUM_THREADS=1 python scripts/bench_channels_last.py [--threads 1] [--rounds 6]

Prints one JSON object (``bench.ab.compare``): the median step seconds of each layout, and the first step's loss
and whole-gradient differences of contiguous NCHW relative to channels-last (the numerics check).
"""

from __future__ import annotations

import argparse
import contextlib
import json

import torch

from driveworld.bench.ab import compare
from driveworld.bench.step import make_step
from driveworld.models.backbone import ResNetBackbone
from driveworld.models.build import preset


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=6)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    variants = {}
    for name, layout in (("channels_last", True), ("contiguous", False)):
        step = make_step(preset("cpu"), 1, torch.device("cpu"), "fp32")
        for m in step.model.modules():
            if isinstance(m, ResNetBackbone):
                m.channels_last = layout
        variants[name] = (step, contextlib.nullcontext)
    print(json.dumps({"threads": args.threads, **compare(variants, args.rounds)}, indent=1))


if __name__ == "__main__":
    main()
