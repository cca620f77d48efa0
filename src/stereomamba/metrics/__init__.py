"""Evaluation metrics: disparity errors, depth error, photometric similarity, named protocols."""

from .depth import depth_from_disparity, depth_mae, disparity_depth_mae
from .disparity import (
    INVALID_PREDICTION_POLICY,
    bad_pixel_rate,
    d1_rate,
    disparity_metrics,
    end_point_error,
    fill_invalid_predictions,
    valid_disparity_mask,
)
from .photometric import (
    psnr,
    psnr_paper,
    quantize_even,
    reconstruct_left,
    ssim,
    ssim_global_paper,
    ssim_map,
    synthesize_right_paper,
)
from .protocols import (
    PROTOCOLS,
    disparity_frame,
    group_of,
    photometric_frame,
    photometric_paper_frame,
    scared_paper_frame,
    summarize,
)

__all__ = [
    "INVALID_PREDICTION_POLICY", "PROTOCOLS", "bad_pixel_rate", "d1_rate", "depth_from_disparity", "depth_mae", "disparity_depth_mae",
    "disparity_frame", "disparity_metrics", "end_point_error", "fill_invalid_predictions", "group_of",
    "photometric_frame", "photometric_paper_frame", "psnr", "psnr_paper", "quantize_even", "reconstruct_left",
    "scared_paper_frame", "ssim", "ssim_global_paper", "ssim_map", "summarize", "synthesize_right_paper",
    "valid_disparity_mask",
]
