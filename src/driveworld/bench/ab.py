"""Two or more variants of one training step timed side by side in one process (``scripts/bench_*``): the same
weights and batch, steps alternating, so that a busy machine slows every variant alike; and their numerics, from
one forward + backward each before any optimizer step has changed the weights."""

from __future__ import annotations

import contextlib
import statistics
import time
from collections.abc import Callable

import torch

from driveworld.bench.step import Step

Variant = tuple[Step, Callable[[], contextlib.AbstractContextManager]]  # the step, and what to run it inside


def _grads(step: Step, inside: Callable[[], contextlib.AbstractContextManager]) -> tuple[float, dict]:
    step.optimizer.zero_grad(set_to_none=True)
    torch.manual_seed(0)  # the forward samples (the posterior, SSP's frame): the same draws for every variant
    with inside():
        loss, _ = step.forward(step.batch)
        loss.backward()
    return loss.item(), {n: q.grad.detach().clone() for n, q in step.model.named_parameters() if q.grad is not None}


def compare(variants: dict[str, Variant], rounds: int) -> dict:
    """Median step seconds of each variant over ``rounds`` alternating rounds (after one warm-up round), and each
    variant's first-step loss and whole-gradient differences relative to the first variant's."""
    first = next(iter(variants))
    numerics = {name: _grads(step, inside) for name, (step, inside) in variants.items()}
    ref_loss, ref = numerics[first]
    # relative to the whole gradient's norm: a parameter whose own gradient is near zero (a zero-initialised
    # output layer) would otherwise report its rounding noise as a large relative difference
    total = torch.sqrt(sum(g.pow(2).sum() for g in ref.values()))
    out: dict = {"rounds": rounds, "reference": first, "variants": {}}
    times: dict[str, list[float]] = {name: [] for name in variants}
    for r in range(rounds + 1):
        for name, (step, inside) in variants.items():
            with inside():
                start = time.perf_counter()
                step()
                if r > 0:
                    times[name].append(time.perf_counter() - start)
    for name in variants:
        loss, grads = numerics[name]
        diff = torch.sqrt(sum((grads[n] - g).pow(2).sum() for n, g in ref.items()))
        out["variants"][name] = {"step_s": statistics.median(times[name]),
                                 "loss_rel_diff": abs(loss - ref_loss) / abs(ref_loss),
                                 "grad_rel_diff": (diff / total).item()}
    return out
