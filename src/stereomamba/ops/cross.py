"""VMamba's four-direction cross scan and its adjoint, the cross merge.

Both are pure index permutations (plus a sum), written with view/transpose/flip so that
autograd differentiates them exactly and each one's backward is the other.
"""

from __future__ import annotations

import torch

__all__ = ["cross_merge", "cross_scan"]


def cross_scan(x: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) -> (B, 4, C, H*W): row-major, column-major, and both of those reversed."""
    if x.dim() != 4:
        raise ValueError(f"cross_scan expects x of shape (B, C, H, W), got {tuple(x.shape)}")
    row_major = x.flatten(2)
    col_major = x.transpose(2, 3).flatten(2)
    return torch.stack([row_major, col_major, row_major.flip(-1), col_major.flip(-1)], dim=1)


def cross_merge(y: torch.Tensor) -> torch.Tensor:
    """(B, 4, C, H, W) -> (B, C, H*W): map each direction's sequence back to row-major and sum.

    ``y[:, k]`` holds direction k's sequence of length H*W (only its element count matters,
    H and W give the image size needed to undo the column-major order).
    """
    if y.dim() != 5 or y.shape[1] != 4:
        raise ValueError(f"cross_merge expects y of shape (B, 4, C, H, W), got {tuple(y.shape)}")
    b, _, c, h, w = y.shape
    # unbind, not four indexings: its backward is one stack, where each index's backward would
    # allocate a zero-filled (B, 4, C, H*W) gradient and the four be summed
    forward_rows, forward_cols, reversed_rows, reversed_cols = y.reshape(b, 4, c, h * w).unbind(1)
    row_major = forward_rows + reversed_rows.flip(-1)
    col_major = forward_cols + reversed_cols.flip(-1)
    # a column-major sequence is the (W, H) image transposed
    col_as_rows = col_major.reshape(b, c, w, h).transpose(2, 3).reshape(b, c, h * w)
    return row_major + col_as_rows
