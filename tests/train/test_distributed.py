"""2-process gloo DDP (torchrun) against 1 process holding the same global batch.

DDP averages the gradients of per-rank batches, each normalised by its own BatchNorm statistics (there is
no SyncBatchNorm on CPU), and each rank draws its own latent noise: that is exactly 1 process accumulating the
same micro-batches (``train.grad_accum=2``), which the sampler and the per-micro-batch seeds make identical.
A 1-process batch of 2 normalises both clips together, so its losses differ by design.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from driveworld.train.logging import read_metrics
from tests.train.synthetic_run import parse, run

SCRIPT = Path(__file__).with_name("synthetic_run.py")
ARGS = ["--steps", "3", "--clips", "4", "--dump-weights", "--set", "train.eval_clips=1"]
BUFFERS = ("running_mean", "running_var", "num_batches_tracked")


def test_two_process_gloo_matches_one_process(tmp_path):
    # Every process on 1 thread (conftest): another thread count would sum in another order.
    ddp = tmp_path / "ddp"
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           str(SCRIPT), "--out", str(ddp), *ARGS], capture_output=True, text=True, timeout=110)
    assert proc.returncode == 0, proc.stderr[-3000:]
    single = tmp_path / "single"
    run(parse(["--out", str(single), *ARGS, "train.grad_accum=2"]))

    w0, w1 = load_file(ddp / "rank0.safetensors"), load_file(ddp / "rank1.safetensors")
    params = [k for k in w0 if not k.endswith(BUFFERS)]  # BN statistics are per rank; rank 0's are saved
    assert all(torch.equal(w0[k], w1[k]) for k in params)
    ws = load_file(single / "rank0.safetensors")
    assert max((w0[k] - ws[k]).abs().max().item() for k in params) < 1e-5
    a, b = read_metrics(ddp), read_metrics(single)
    assert [r["step"] for r in a] == [1, 2, 3]
    for x, y in zip(a, b, strict=True):
        assert x["loss"] == pytest.approx(y["loss"], rel=1e-5)
        assert x["occ"] == pytest.approx(y["occ"], rel=1e-5)

    # Elastic resume: the 2-process checkpoint continues in 1 process accumulating 2 micro-batches (same global
    # batch), as the 1-process run continues itself.
    more = ["--steps", "5", "--clips", "4", "--resume", "--set", "train.eval_clips=1", "train.grad_accum=2"]
    run(parse(["--out", str(ddp), *more]))
    run(parse(["--out", str(single), *more]))
    a, b = read_metrics(ddp), read_metrics(single)
    assert [r["step"] for r in a] == [1, 2, 3, 4, 5]
    assert [r["loss"] for r in a] == pytest.approx([r["loss"] for r in b], rel=1e-5)
