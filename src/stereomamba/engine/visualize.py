"""Validation pictures: left image, prediction, ground truth and error map in one PNG."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch


def _colorize(values: np.ndarray, vmax: float, colormap: int) -> np.ndarray:
    scaled = np.clip(values / max(vmax, 1e-6), 0.0, 1.0)
    return cv2.applyColorMap((scaled * 255).astype(np.uint8), colormap)


def validation_panel(left: torch.Tensor, pred: torch.Tensor, gt: torch.Tensor, max_error: float = 3.0,
                     vmax: float | None = None) -> np.ndarray:
    """A 2x2 BGR uint8 grid: left | prediction / ground truth | |error| (black where gt is invalid).

    ``left`` is 3xHxW in [0, 1]; ``pred`` and ``gt`` are HxW (gt 0 = invalid). Prediction and ground
    truth share one colour scale so that they can be compared by eye: ``vmax``, by default the
    ground truth's largest value, so that one frame is drawn in the same colours at every
    validation whatever the model predicts (the prediction's 99th percentile only without GT).
    Errors saturate at ``max_error``.
    """
    left_np = (left.detach().float().clamp(0, 1).permute(1, 2, 0).cpu().numpy() * 255).astype(np.uint8)
    pred_np = pred.detach().float().cpu().numpy()
    gt_np = gt.detach().float().cpu().numpy()
    valid = gt_np > 0
    if vmax is None:
        vmax = float(gt_np[valid].max()) if valid.any() else float(np.percentile(pred_np, 99))
    vmax = max(vmax, 1.0)
    error = np.where(valid, np.abs(pred_np - gt_np), 0.0)
    err_img = _colorize(error, max_error, cv2.COLORMAP_INFERNO)
    err_img[~valid] = 0
    gt_img = _colorize(gt_np, vmax, cv2.COLORMAP_JET)
    gt_img[~valid] = 0
    top = np.concatenate([cv2.cvtColor(left_np, cv2.COLOR_RGB2BGR), _colorize(pred_np, vmax, cv2.COLORMAP_JET)], 1)
    bottom = np.concatenate([gt_img, err_img], 1)
    return np.concatenate([top, bottom], 0)


def write_validation_png(path: Path, left: torch.Tensor, pred: torch.Tensor, gt: torch.Tensor) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), validation_panel(left, pred, gt)):
        raise RuntimeError(f"could not write validation image {path}")
