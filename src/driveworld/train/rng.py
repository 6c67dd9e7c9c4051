"""Random streams of a run, derived from the seed so that data order and noise are functions of the step.

Every stochastic draw of training comes from a stream seeded by ``fold_seed(seed, *coordinates)``: the clip
order of an epoch, each clip's augmentation, and the model's noise (latent samples, Static Scene Propagation's
frame) for each micro-batch of each step. Nothing depends on how many draws came before, so a resumed run
continues the exact sequence of an uninterrupted one, and a 2-process run draws per micro-batch what a
1-process run with 2 accumulation micro-batches draws. ``capture`` / ``restore`` additionally checkpoint the
process-wide generators for any code outside those streams (user hooks, evaluation).
"""

from __future__ import annotations

import hashlib
import random

import numpy as np
import torch


def fold_seed(seed: int, *coordinates: int | str) -> int:
    """A 63-bit seed from a base seed and coordinates such as ("step", 12, 0); distinct inputs, unrelated seeds."""
    text = "/".join(str(c) for c in (seed, *coordinates)).encode()
    return int.from_bytes(hashlib.blake2b(text, digest_size=8).digest(), "little") >> 1


def seed_all(seed: int) -> None:
    """Seed python's, numpy's and torch's (CPU and CUDA) global generators."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def capture(frame_generator: torch.Generator | None = None) -> dict:
    """The state of every process-wide generator, as tensors and plain containers (``weights_only``-safe)."""
    name, key, pos, has_gauss, gauss = np.random.get_state()
    state = {
        "python": random.getstate(),
        "numpy": {"name": name, "key": torch.from_numpy(key.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "gauss": float(gauss)},
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    if frame_generator is not None:
        state["frame_generator"] = frame_generator.get_state()
    return state


def restore(state: dict, frame_generator: torch.Generator | None = None) -> None:
    """Inverse of ``capture``."""
    random.setstate(state["python"])
    n = state["numpy"]
    np.random.set_state((n["name"], n["key"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    if frame_generator is not None and "frame_generator" in state:
        frame_generator.set_state(state["frame_generator"])
