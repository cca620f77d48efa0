"""Disparity error metrics (data-and-protocols.md section 4).

All functions take full-resolution H x W arrays. A pixel is *valid* when its ground truth is
finite and ``0 < gt < max_disp`` (and, optionally, inside a caller-supplied mask).

Invalid predictions (NaN, inf, negative, e.g. the holes SGBM leaves) are **filled with 0 before
any metric**, so they count as errors of size ``gt`` rather than being dropped: a method cannot
improve its score by refusing to answer. :func:`fill_invalid_predictions` is that policy.
"""

from __future__ import annotations

import numpy as np

BAD_THRESHOLDS: tuple[float, ...] = (1.0, 2.0, 3.0, 5.0)
INVALID_PREDICTION_POLICY = "non-finite or negative predicted disparities are set to 0 and counted as errors"


def as_float_map(array: object, name: str) -> np.ndarray:
    """A 2-D float64 numpy view of ``array`` (numpy or torch), or a ValueError naming it."""
    if hasattr(array, "detach"):
        array = array.detach().cpu().numpy()  # type: ignore[union-attr]
    out = np.asarray(array, dtype=np.float64)
    if out.ndim != 2:
        raise ValueError(f"{name} must be an H x W map, got shape {out.shape}")
    return out


def check_same_shape(pred: np.ndarray, gt: np.ndarray) -> None:
    if pred.shape != gt.shape:
        raise ValueError(f"prediction shape {pred.shape} differs from ground-truth shape {gt.shape}")


def fill_invalid_predictions(pred: np.ndarray) -> np.ndarray:
    """Replace NaN/inf/negative disparities by 0 (see the module docstring)."""
    return np.where(np.isfinite(pred) & (pred >= 0), pred, 0.0)


def valid_disparity_mask(gt: np.ndarray, max_disp: float = 192.0, mask: np.ndarray | None = None) -> np.ndarray:
    """``0 < gt < max_disp`` with finite gt, intersected with ``mask`` when given."""
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(gt) & (gt > 0) & (gt < max_disp)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        check_same_shape(mask, gt)
        valid &= mask
    return valid


def end_point_error(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> float:
    """Mean absolute disparity error over ``valid`` (NaN when nothing is valid)."""
    if not valid.any():
        return float("nan")
    return float(np.abs(pred[valid] - gt[valid]).mean())


def bad_pixel_rate(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray, threshold: float) -> float:
    """Percentage of valid pixels whose absolute error exceeds ``threshold`` px."""
    if not valid.any():
        return float("nan")
    return float(100.0 * (np.abs(pred[valid] - gt[valid]) > threshold).mean())


def d1_rate(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> float:
    """KITTI D1: percentage of valid pixels with error > 3 px **and** > 5 % of the true disparity."""
    if not valid.any():
        return float("nan")
    err = np.abs(pred[valid] - gt[valid])
    return float(100.0 * ((err > 3.0) & (err > 0.05 * gt[valid])).mean())


def disparity_metrics(pred: object, gt: object, max_disp: float = 192.0, mask: np.ndarray | None = None,
                      thresholds: tuple[float, ...] = BAD_THRESHOLDS) -> dict[str, float]:
    """EPE, Bad-K for each threshold, D1 and the number of valid pixels, for one image."""
    pred_map = fill_invalid_predictions(as_float_map(pred, "prediction"))
    gt_map = as_float_map(gt, "ground truth")
    check_same_shape(pred_map, gt_map)
    valid = valid_disparity_mask(gt_map, max_disp, mask)
    out = {"epe": end_point_error(pred_map, gt_map, valid)}
    for k in thresholds:
        out[f"bad{k:g}"] = bad_pixel_rate(pred_map, gt_map, valid, k)
    out["d1"] = d1_rate(pred_map, gt_map, valid)
    out["valid_pixels"] = float(valid.sum())
    return out
