"""cross_scan / cross_merge: the four VMamba orders, adjointness, gradients."""

from __future__ import annotations

import pytest
import torch

from stereomamba.ops import cross_merge, cross_scan


def test_cross_scan_orders_by_index():
    b, c, h, w = 1, 2, 3, 4
    x = torch.arange(b * c * h * w, dtype=torch.float64).reshape(b, c, h, w)
    ys = cross_scan(x)
    assert ys.shape == (b, 4, c, h * w)
    for ch in range(c):
        row = [x[0, ch, i, j] for i in range(h) for j in range(w)]
        col = [x[0, ch, i, j] for j in range(w) for i in range(h)]
        assert ys[0, 0, ch].tolist() == row
        assert ys[0, 1, ch].tolist() == col
        assert ys[0, 2, ch].tolist() == row[::-1]
        assert ys[0, 3, ch].tolist() == col[::-1]


@pytest.mark.parametrize("shape", [(2, 3, 5, 7), (1, 1, 1, 1), (1, 2, 4, 1), (3, 1, 1, 6)])
def test_cross_merge_is_adjoint_of_cross_scan(shape):
    b, c, h, w = shape
    x = torch.randn(*shape, dtype=torch.float64)
    y = torch.randn(b, 4, c, h, w, dtype=torch.float64)
    lhs = (cross_scan(x) * y.reshape(b, 4, c, h * w)).sum()
    rhs = (x.reshape(b, c, h * w) * cross_merge(y)).sum()
    torch.testing.assert_close(lhs, rhs, rtol=1e-12, atol=1e-12)


def test_merge_of_scan_is_four_times_identity():
    x = torch.randn(2, 3, 4, 5)
    merged = cross_merge(cross_scan(x).reshape(2, 4, 3, 4, 5))
    torch.testing.assert_close(merged, 4 * x.reshape(2, 3, 20))


def test_gradcheck():
    x = torch.randn(1, 2, 3, 4, dtype=torch.float64, requires_grad=True)
    y = torch.randn(1, 4, 2, 3, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(cross_scan, (x,))
    assert torch.autograd.gradcheck(cross_merge, (y,))


def test_bad_shapes():
    with pytest.raises(ValueError, match=r"\(B, C, H, W\)"):
        cross_scan(torch.zeros(2, 3, 4))
    with pytest.raises(ValueError, match=r"\(B, 4, C, H, W\)"):
        cross_merge(torch.zeros(1, 3, 2, 2, 2))
