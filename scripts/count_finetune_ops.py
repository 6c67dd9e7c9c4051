"""Aten ops and FLOPs of one fine-tuning step (forward + backward) at ``experiment.plan.VISIBLE``: detection alone on
one frame (``experiment detection``'s rows) and all tasks temporal (``main``'s), the op counts behind the gpu
budget's launch-bound step estimates (``experiment/plan.py``). The batch is the first train clip of INDEX.

    OMP_NUM_THREADS=1 python scripts/count_finetune_ops.py INDEX      # e.g. the index of `driveworld prepare`
"""

from __future__ import annotations

import argparse

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode

from driveworld.config import apply_overrides, run_preset
from driveworld.data.collate import collate_clips
from driveworld.experiment.plan import VISIBLE
from driveworld.finetune import downstream_dataset
from driveworld.models.downstream import build_downstream
from driveworld.train.compat import resolve_run

VARIANTS = {"detection, single frame": ("downstream.tasks=[detection]", "downstream.temporal=false"),
            "all tasks, temporal": ()}


class OpCount(TorchDispatchMode):
    """Counts the aten ops dispatched inside the mode (each is a kernel launch or more on a GPU)."""

    def __init__(self) -> None:
        super().__init__()
        self.ops = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.ops += 1
        return func(*args, **(kwargs or {}))


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("index", help="a prepared index (index.npz) with a train split")
    args = p.parse_args()
    torch.set_num_threads(1)
    for name, extra in VARIANTS.items():
        cfg = resolve_run(apply_overrides(run_preset("cpu"), [f"data.root={args.index}", *VISIBLE, *extra]))
        batch = collate_clips([downstream_dataset(cfg, "train")[0]])
        model = build_downstream(cfg.model, cfg.downstream)
        model(batch)[0].backward()  # warm-up: lazy initialisation outside the counts
        model.zero_grad(set_to_none=True)
        counter, flops = OpCount(), FlopCounterMode(display=False)
        with counter, flops:
            model(batch)[0].backward()
        print(f"{name}: {counter.ops} aten ops, {flops.get_total_flops() / 1e9:.0f} GFLOP forward + backward")


if __name__ == "__main__":
    main()
