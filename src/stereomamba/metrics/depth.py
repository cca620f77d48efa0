"""Depth from disparity and depth error, as the SCARED paper protocol uses them.

depth = fx * B / (d + doffs), with fx in pixels and B in the unit the depth is wanted in (mm for
SCARED). Pixels with no positive disparity (or ``d + doffs <= 0``) have no depth and get 0, the same "fill with 0"
policy as :mod:`stereomamba.metrics.disparity`: a hole in the prediction therefore costs its full
ground-truth depth in the MAE.
"""

from __future__ import annotations

import numpy as np

from ..geometry.projection import disparity_to_depth


def depth_from_disparity(disp: np.ndarray, fx: float, baseline: float, doffs: float = 0.0) -> np.ndarray:
    """Depth map in float64 (0 where there is no positive disparity); the geometry module does the maths."""
    return disparity_to_depth(disp, fx, baseline, doffs, dtype=np.float64)


def disparity_depth_mae(pred: np.ndarray, gt: np.ndarray, fx: float, baseline: float, doffs: float = 0.0,
                        mask: np.ndarray | None = None) -> float:
    """Depth MAE of a disparity map against disparity ground truth, both turned into depth, over the
    pixels with a finite gt > 0 (and in ``mask``); ``pred`` should have its holes filled already."""
    with np.errstate(invalid="ignore"):
        has_gt = np.isfinite(gt) & (gt > 0)  # inf marks "no GT" in Middlebury/ETH3D PFMs
    if mask is not None:
        has_gt &= mask
    return depth_mae(depth_from_disparity(pred, fx, baseline, doffs),
                     depth_from_disparity(np.where(has_gt, gt, 0.0), fx, baseline, doffs), has_gt)


def depth_mae(pred_depth: np.ndarray, gt_depth: np.ndarray, valid: np.ndarray) -> float:
    """Mean absolute depth error over ``valid`` (NaN when nothing is valid)."""
    if pred_depth.shape != gt_depth.shape:
        raise ValueError(f"predicted depth shape {pred_depth.shape} differs from ground truth {gt_depth.shape}")
    if not valid.any():
        return float("nan")
    return float(np.abs(pred_depth[valid] - gt_depth[valid]).mean())
