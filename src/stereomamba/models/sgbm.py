"""The classical baseline: OpenCV StereoSGBM wrapped as a parameter-free ``nn.Module``.

It takes the same normalised B x 3 x H x W tensors as every registered model (so ``--model sgbm``
works in predict / evaluate / benchmark), undoes the normalisation with ``config.mean/std``,
converts each view to uint8 grayscale (or keeps its three colour channels, ``sgbm_color``) and
runs ``cv2.StereoSGBM``. Pixels SGBM cannot match
(occlusions, the left border, uniqueness or speckle rejects) are returned as 0, the value every
metric in :mod:`stereomamba.metrics` treats as "no answer" and counts as an error.

``sgbm-filled`` (``sgbm_fill="background"``) is the dense variant for a like-for-like comparison
with networks: every hole takes the smaller, i.e. farther, of the nearest valid disparities on its
row (KITTI's development kit fills sparse submissions the same way, because holes are mostly
occlusions, which belong to the background), then along its column for rows with no match at all.
"""

from __future__ import annotations

import warnings

import cv2
import numpy as np
import torch
import torch.nn as nn

from ..config import ModelConfig
from ..registry import ModelEntry, register_model
from .inputs import check_stereo_pair

_MODES = {
    "sgbm": cv2.StereoSGBM_MODE_SGBM,
    "sgbm_3way": cv2.StereoSGBM_MODE_SGBM_3WAY,
    "hh": cv2.StereoSGBM_MODE_HH,
    "hh4": cv2.StereoSGBM_MODE_HH4,
}


def _num_disparities(max_disp: int) -> int:
    # OpenCV requires a positive multiple of 16; round up so the requested range is covered
    return max(16, -(-int(max_disp) // 16) * 16)


def searched_range(cfg: ModelConfig) -> float:
    """The largest disparity SGBM can answer: OpenCV searches ``numDisparities`` (``max_disp``
    rounded up to 16) from ``minDisparity``, so it can exceed the ``max_disp`` asked for."""
    return float(cfg.sgbm_min_disparity + _num_disparities(cfg.max_disp))


def build_matcher(cfg: ModelConfig) -> cv2.StereoSGBM:
    """A StereoSGBM object from the ``sgbm_*`` fields of ``cfg`` (validated)."""
    if cfg.sgbm_mode not in _MODES:
        raise ValueError(f"sgbm_mode must be one of {sorted(_MODES)}, got {cfg.sgbm_mode!r}")
    bs = cfg.sgbm_block_size
    if bs < 1 or bs % 2 == 0:
        raise ValueError(f"sgbm_block_size must be a positive odd number, got {bs}")
    p1 = cfg.sgbm_p1 or 8 * 3 * bs * bs
    p2 = cfg.sgbm_p2 or 32 * 3 * bs * bs
    if p2 <= p1:
        raise ValueError(f"StereoSGBM needs P2 > P1, got P1={p1}, P2={p2}")
    return cv2.StereoSGBM_create(
        minDisparity=cfg.sgbm_min_disparity, numDisparities=_num_disparities(cfg.max_disp), blockSize=bs,
        P1=p1, P2=p2, disp12MaxDiff=cfg.sgbm_disp12_max_diff, preFilterCap=cfg.sgbm_pre_filter_cap,
        uniquenessRatio=cfg.sgbm_uniqueness_ratio, speckleWindowSize=cfg.sgbm_speckle_window_size,
        speckleRange=cfg.sgbm_speckle_range, mode=_MODES[cfg.sgbm_mode])


FILL_MODES = ("none", "background")


def _fill_rows_background(disp: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fill each row's holes with min(previous valid, next valid); a run at a row's end takes its one
    neighbour. Rows without any valid pixel stay holes. Returns (filled, valid after filling)."""
    h, w = disp.shape
    cols = np.broadcast_to(np.arange(w), (h, w))
    prev_idx = np.maximum.accumulate(np.where(valid, cols, -1), axis=1)
    next_idx = np.minimum.accumulate(np.where(valid, cols, w)[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(h)[:, None]
    prev_val = np.where(prev_idx >= 0, disp[rows, np.clip(prev_idx, 0, w - 1)], np.inf)
    next_val = np.where(next_idx < w, disp[rows, np.clip(next_idx, 0, w - 1)], np.inf)
    fill = np.minimum(prev_val, next_val)
    has = np.isfinite(fill)
    return np.where(valid, disp, np.where(has, fill, 0.0)).astype(disp.dtype), valid | has


def fill_holes_background(disp: np.ndarray) -> np.ndarray:
    """Dense disparity from a sparse one (holes <= 0 or non-finite): background interpolation along
    rows, then along columns for rows that had no valid pixel. An image with no valid pixel stays 0."""
    disp = np.asarray(disp, dtype=np.float32)
    if disp.ndim != 2:
        raise ValueError(f"fill_holes_background: expected an H×W map, got shape {disp.shape}")
    valid = np.isfinite(disp) & (disp > 0)
    filled, valid = _fill_rows_background(np.where(valid, disp, 0.0).astype(np.float32), valid)
    if not valid.all():
        filled_t, _ = _fill_rows_background(filled.T, valid.T)
        filled = filled_t.T
    return np.ascontiguousarray(filled)


class SGBM(nn.Module):
    """StereoSGBM with the ``nn.Module`` interface of our networks (eval only, no parameters)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        if cfg.sgbm_fill not in FILL_MODES:
            raise ValueError(f"sgbm_fill must be one of {FILL_MODES}, got {cfg.sgbm_fill!r}")
        self.config = cfg
        self.matcher = build_matcher(cfg)
        self.register_buffer("_mean", torch.tensor(cfg.mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("_std", torch.tensor(cfg.std).view(1, 3, 1, 1), persistent=False)

    def _to_uint8(self, images: torch.Tensor) -> np.ndarray:
        """B×H×W grayscale (default) or B×H×W×3 colour uint8 images, as StereoSGBM takes them."""
        rgb = (images.float() * self._std.to(images.device) + self._mean.to(images.device)).clamp(0, 1)
        rgb8 = (rgb * 255.0 + 0.5).to(torch.uint8).permute(0, 2, 3, 1).cpu().numpy()
        if self.config.sgbm_color:
            # the matching cost sums over channels, so RGB and BGR order give the same result
            return np.ascontiguousarray(rgb8)
        return np.stack([cv2.cvtColor(np.ascontiguousarray(im), cv2.COLOR_RGB2GRAY) for im in rgb8])

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        if self.training:
            raise RuntimeError("sgbm is a classical matcher with nothing to train; call .eval() first")
        check_stereo_pair(left, right, "sgbm")
        search = self.matcher.getNumDisparities() + self.matcher.getMinDisparity()
        if left.shape[-1] <= search:
            # OpenCV would fail with a bogus allocation error: say what is wrong instead
            raise ValueError(f"sgbm: image width {left.shape[-1]} must exceed minDisparity + numDisparities "
                             f"= {search}; lower max_disp (--max-disp where the command has it) or use wider images")
        if 2 * search > left.shape[-1] and not getattr(self, "_border_warned", False):
            # a range searched but not in the data costs SGBM its left border: said once per model
            self._border_warned = True
            filled = " (sgbm-filled fills them from their neighbours)" if self.config.sgbm_fill != "none" else ""
            warnings.warn(f"sgbm searches {search} px, so the left {search} of these {left.shape[-1]} columns get no "
                          f"match{filled}: its search runs past the image's left edge there; if the data's "
                          "disparities are smaller, give sgbm their range (--max-disp N, or max_disp= in Python)",
                          stacklevel=2)
        views_left, views_right = self._to_uint8(left), self._to_uint8(right)
        out = []
        for gl, gr in zip(views_left, views_right):
            raw = self.matcher.compute(gl, gr)  # int16, 16 x disparity, (minDisparity - 1) * 16 = invalid
            disp = raw.astype(np.float32) / 16.0
            disp[raw < self.config.sgbm_min_disparity * 16] = 0.0
            disp[disp < 0] = 0.0
            if self.config.sgbm_fill == "background":
                disp = fill_holes_background(disp)
            out.append(torch.from_numpy(disp))
        return torch.stack(out).to(left.device)


def _build(cfg: ModelConfig) -> nn.Module:
    return SGBM(cfg)


register_model(ModelEntry(
    name="sgbm", builder=_build, default_config=ModelConfig(architecture="sgbm"),
    description="OpenCV StereoSGBM baseline (3-way, 192 disparities; holes returned as 0)",
    size_multiple=1, tags=("baseline", "classical")))
register_model(ModelEntry(
    name="sgbm-filled", builder=_build, default_config=ModelConfig(architecture="sgbm", sgbm_fill="background"),
    description="OpenCV StereoSGBM with holes filled from the background neighbours (dense, KITTI devkit style)",
    size_multiple=1, tags=("baseline", "classical")))
