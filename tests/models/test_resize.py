"""``models.resize.bilinear_resize``: F.interpolate's bilinear (align_corners=False) as two matrix products."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from driveworld.models.resize import bilinear_resize


@pytest.mark.parametrize(("src", "dst"), [((50, 50), (100, 100)), ((13, 7), (25, 25)), ((28, 40), (56, 80)),
                                          ((100, 60), (50, 33)), ((1, 5), (4, 9)), ((6, 6), (6, 12))])
def test_equals_interpolate_forward_and_backward(src, dst):
    torch.manual_seed(0)
    x = torch.randn(2, 3, 4, *src, dtype=torch.float64, requires_grad=True)  # any leading dims
    ref = F.interpolate(x.flatten(0, 1), size=dst, mode="bilinear", align_corners=False).view(2, 3, 4, *dst)
    out = bilinear_resize(x, dst)
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    g = torch.randn_like(ref)
    (g_ref,) = torch.autograd.grad(ref, x, g)
    (g_out,) = torch.autograd.grad(out, x, g)
    torch.testing.assert_close(g_out, g_ref, rtol=1e-12, atol=1e-12)


def test_float32_is_within_rounding_and_the_same_size_is_the_input():
    x = torch.randn(8, 16, 50, 50, requires_grad=True)
    ref = F.interpolate(x, size=(100, 100), mode="bilinear", align_corners=False)
    torch.testing.assert_close(bilinear_resize(x, (100, 100)), ref, rtol=1e-5, atol=1e-6)
    assert bilinear_resize(x, (50, 50)) is x
    assert torch.autograd.gradcheck(bilinear_resize, (torch.randn(1, 2, 3, 4, dtype=torch.float64,
                                                                  requires_grad=True), (5, 7)))


def test_keeps_the_input_dtype_under_autocast_as_interpolate():
    with torch.autocast("cpu", dtype=torch.bfloat16):
        for dtype in (torch.float32, torch.bfloat16):
            x = torch.randn(1, 2, 4, 4, dtype=dtype, requires_grad=True)
            y = bilinear_resize(x, (8, 8))
            assert y.dtype == dtype == F.interpolate(x, size=(8, 8), mode="bilinear", align_corners=False).dtype
            y.sum().backward()
            assert x.grad.dtype == dtype
