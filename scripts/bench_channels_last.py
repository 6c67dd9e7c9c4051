"""The cpu preset's pre-training step with the image backbone's activations in channels-last layout (the default)
against contiguous NCHW, side by side in one process: the same model weights and batch, steps alternating.

    OMP_NUM_THREADS=1 python scripts/bench_channels_last.py [--threads 1] [--rounds 6]

Prints one JSON object: the median step seconds of each layout, their ratio, and the largest relative difference
of the first step's loss and of every first-step gradient between the layouts (the numerics check).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from driveworld.bench.step import make_step
from driveworld.models.backbone import ResNetBackbone
from driveworld.models.build import preset


def _layout(step, channels_last: bool) -> None:
    for m in step.model.modules():
        if isinstance(m, ResNetBackbone):
            m.channels_last = channels_last


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=6)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    cfg = preset("cpu")
    steps = {layout: make_step(cfg, 1, torch.device("cpu"), "fp32") for layout in (True, False)}
    for layout, step in steps.items():
        _layout(step, layout)
    # numerics: one forward + backward of each, before any optimizer step has changed the weights
    grads, losses = {}, {}
    for layout, step in steps.items():
        step.optimizer.zero_grad(set_to_none=True)
        torch.manual_seed(0)  # the forward samples (the posterior, SSP's frame): the same draws for both
        loss, _ = step.forward(step.batch)
        loss.backward()
        losses[layout] = loss.item()
        grads[layout] = {n: q.grad.detach().clone() for n, q in step.model.named_parameters() if q.grad is not None}
    # relative to the whole gradient's norm: a parameter whose own gradient is near zero (a zero-initialised
    # output layer) would otherwise report its rounding noise as a large relative difference
    total = torch.sqrt(sum(g.pow(2).sum() for g in grads[False].values()))
    diff = torch.sqrt(sum((grads[True][n] - g).pow(2).sum() for n, g in grads[False].items()))
    rel = (diff / total).item()
    worst = max(grads[False], key=lambda n: ((grads[True][n] - grads[False][n]).norm()
                                             / grads[False][n].norm().clamp_min(1e-12)).item())
    print("largest per-parameter relative difference:", worst, grads[False][worst].norm().item())
    times: dict[bool, list[float]] = {True: [], False: []}
    for r in range(args.rounds + 1):
        for layout, step in steps.items():
            start = time.perf_counter()
            step()
            if r > 0:  # the first round warms both up
                times[layout].append(time.perf_counter() - start)
    nhwc, nchw = statistics.median(times[True]), statistics.median(times[False])
    print(json.dumps({"threads": args.threads, "rounds": args.rounds, "step_s_channels_last": nhwc,
                      "step_s_contiguous": nchw, "speedup": nchw / nhwc,
                      "loss_rel_diff": abs(losses[True] - losses[False]) / abs(losses[False]),
                      "grad_rel_diff": rel}, indent=1))


if __name__ == "__main__":
    main()
