"""Bilinear resizing as two matrix products, for the decoders' and BEV nets' upsampling.

``bilinear_resize(x, size)`` is ``F.interpolate(x, size, mode="bilinear", align_corners=False)`` (no antialias):
the interpolation is linear and separable, so out = A_y x A_x^T with (H, h) and (W, w) matrices holding PyTorch's
two weights per output row (source coordinate (i + 0.5) * in / out - 0.5, clamped at 0, the upper neighbour
clamped at the edge). Its backward is the transpose, A_y^T g A_x, so nothing but the two small matrices is kept for
it, as with ``upsample_bilinear2d``. On CPU that backward is a scatter-add and the step's slowest pass over the
occupancy logits; the two GEMMs are 2-4x faster forward + backward (docs/benchmarks.md), and equal to
``F.interpolate`` to float rounding (tests/models/test_resize.py).
"""

from __future__ import annotations

from functools import lru_cache

import torch


@lru_cache(maxsize=64)
def _weights(n_in: int, n_out: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """(n_out, n_in) interpolation matrix of ``align_corners=False`` bilinear resizing along one axis."""
    src = ((torch.arange(n_out, dtype=torch.float64) + 0.5) * (n_in / n_out) - 0.5).clamp(min=0.0)
    low = src.floor().long().clamp(max=n_in - 1)
    high = (low + 1).clamp(max=n_in - 1)
    frac = src - low
    rows = torch.arange(n_out)
    m = torch.zeros(n_out, n_in, dtype=torch.float64)
    m.index_put_((rows, low), 1.0 - frac, accumulate=True)
    m.index_put_((rows, high), frac, accumulate=True)  # at the edge low == high: the weights sum to 1 there too
    return m.to(device=device, dtype=dtype)


class _Resize(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, ay: torch.Tensor, ax: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(ay, ax)
        # in x's dtype, as upsample_bilinear2d under autocast: an fp32 input is not rounded to bf16 here
        with torch.autocast(x.device.type, enabled=False):
            return ay @ (x @ ax.mT)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None, None]:
        ay, ax = (m.to(grad.dtype) for m in ctx.saved_tensors)
        return ay.mT @ (grad @ ax), None, None


def bilinear_resize(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(..., h, w) -> (..., H, W) bilinear, ``align_corners=False``; ``x`` itself where the size is already right."""
    h, w = x.shape[-2:]
    out_h, out_w = int(size[0]), int(size[1])
    if (h, w) == (out_h, out_w):
        return x
    ay, ax = _weights(h, out_h, x.device, x.dtype), _weights(w, out_w, x.device, x.dtype)
    return _Resize.apply(x, ay, ax)
