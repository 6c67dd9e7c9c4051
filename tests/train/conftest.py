"""Shared pieces of the training tests: the debug run config and synthetic clip datasets."""

from __future__ import annotations

import pytest
import torch

from driveworld.config import RunConfig, apply_overrides, run_preset
from tests.train.synthetic import SyntheticClips, synthetic_factory
from tests.train.synthetic_run import FAST


def debug_config(*overrides: str) -> RunConfig:
    """The debug preset without the task prompt's text encoder, plus ``overrides``."""
    return apply_overrides(run_preset("debug"), [*FAST, *overrides])


@pytest.fixture(scope="package", autouse=True)
def one_thread_per_process():
    """Training tests and their subprocesses run on 1 thread: the debug model gains nothing from 2, and on
    shared cores OpenMP's spinning barriers slowed 2-thread runs up to 20x. Resumed and subprocess runs compare
    bit for bit with in-process ones, so every process must use the same thread count anyway."""
    threads = torch.get_num_threads()
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("OMP_NUM_THREADS", "1")
        torch.set_num_threads(1)
        yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def clips() -> SyntheticClips:
    return SyntheticClips(debug_config().model, 8)


__all__ = ["debug_config", "synthetic_factory"]
