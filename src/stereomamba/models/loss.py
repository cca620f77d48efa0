"""Training loss of GwcNet / StereoMamba: weighted smooth-L1 over the valid pixels of every map."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

DEFAULT_WEIGHTS = (0.5, 0.5, 0.7, 1.0)


def valid_mask(gt: torch.Tensor, max_disp: float) -> torch.Tensor:
    """Pixels that supervise: 0 < gt < max_disp (0 marks missing ground truth; NaN is never valid)."""
    return (gt > 0) & (gt < max_disp)


def disparity_loss(preds: Sequence[torch.Tensor] | torch.Tensor, gt: torch.Tensor, max_disp: float,
                   weights: Sequence[float] = DEFAULT_WEIGHTS) -> torch.Tensor:
    """``sum_i w_i * SmoothL1(pred_i[mask], gt[mask])`` (mean over the mask), mask = 0 < gt < max_disp.

    ``preds`` is the list a model returns in train mode, or one map with ``weights=(1.0,)``; each
    must be shaped like ``gt`` (B, H, W), and there must be one weight per map. A batch without
    any valid pixel gives a zero that stays connected to the graph (so a training step can still
    call backward) instead of NaN.
    """
    if isinstance(preds, torch.Tensor):
        preds = [preds]
    preds = list(preds)
    weights = tuple(float(w) for w in weights)
    if len(preds) != len(weights):
        raise ValueError(f"disparity_loss: {len(preds)} prediction(s) but {len(weights)} weight(s) {weights}; "
                         "give one weight per map the model returns")
    if gt.ndim != 3:
        raise ValueError(f"disparity_loss: ground truth must be B x H x W, got {tuple(gt.shape)}")
    for i, pred in enumerate(preds):
        if pred.shape != gt.shape:
            raise ValueError(f"disparity_loss: prediction {i} has shape {tuple(pred.shape)}, "
                             f"ground truth {tuple(gt.shape)}")
    mask = valid_mask(gt, max_disp)
    if not bool(mask.any()):
        # 0 * sum keeps every prediction in the graph with a zero gradient
        return sum(0.0 * p.sum() for p in preds)  # type: ignore[return-value]
    target = gt[mask]
    total = preds[0].new_zeros(())
    for w, pred in zip(weights, preds):
        total = total + w * F.smooth_l1_loss(pred[mask], target, reduction="mean")
    return total
