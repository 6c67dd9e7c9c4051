"""Self CPU time per op of the cpu preset's pre-training step (fp32), from ``torch.profiler`` over two steps after
two warm-up steps (docs/benchmarks.md, "The step, profiled").

    OMP_NUM_THREADS=1 python scripts/profile_step.py [--threads 1] [--rows 30]
"""

from __future__ import annotations

import argparse

import torch
from torch.profiler import ProfilerActivity, profile

from driveworld.bench.step import make_step
from driveworld.models.build import preset


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rows", type=int, default=30)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    step = make_step(preset("cpu"), 1, torch.device("cpu"), "fp32")
    for _ in range(2):
        step()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(2):
            step()
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.rows, max_name_column_width=45))


if __name__ == "__main__":
    main()
