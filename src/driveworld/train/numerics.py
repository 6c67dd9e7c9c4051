"""Mixed precision and non-finite steps.

bf16 autocast keeps fp32 weights, optimiser state and reductions-sensitive ops (softmax, losses) in fp32 and
has fp32's exponent range, so no loss scaling is needed. A step whose loss or gradient norm is NaN/Inf is
skipped: no optimiser update, and the model's buffers (BatchNorm running statistics, which the forward pass
already updated from the bad batch) are put back as they were.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable

import torch
from torch import nn


def native_bf16(device: torch.device) -> bool:
    """Whether ``device`` computes bf16 natively (else bf16 autocast is emulated and slower than fp32)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported(including_emulation=False)
    if device.type == "cpu":
        probes = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
        return any(getattr(torch.cpu, p, lambda: False)() for p in probes)
    return False


def resolve_amp(amp: str, device: torch.device) -> torch.dtype | None:
    """"bf16" -> torch.bfloat16, "fp32" -> None (no autocast), "auto" -> bf16 iff ``native_bf16(device)``."""
    if amp == "fp32":
        return None
    if amp == "bf16" or (amp == "auto" and native_bf16(device)):
        return torch.bfloat16
    if amp == "auto":
        return None
    raise ValueError(f"amp must be 'auto', 'bf16' or 'fp32', got {amp!r}")


def autocast_factory(device: torch.device,
                     dtype: torch.dtype | None) -> Callable[[], contextlib.AbstractContextManager]:
    """A zero-argument factory of the forward pass's autocast context (a no-op context for fp32)."""
    if dtype is None:
        return contextlib.nullcontext
    return lambda: torch.autocast(device_type=device.type, dtype=dtype)


class BufferSnapshot:
    """Copies of a module's buffers, to undo what the forward pass of a skipped step wrote into them."""

    def __init__(self, module: nn.Module) -> None:
        self.saved = [(b, b.detach().clone()) for b in module.buffers()]

    def restore(self) -> None:
        with torch.no_grad():
            for buffer, value in self.saved:
                buffer.copy_(value)


def all_finite(*tensors: torch.Tensor) -> torch.Tensor:
    """() bool tensor: every element of every tensor is finite (stays on the device: no host sync)."""
    return torch.stack([torch.isfinite(t.detach()).all() for t in tensors]).all()
