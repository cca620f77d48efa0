"""Normalisation and augmentation on the sample-dict format.

A sample is ``{"left", "right": float 3×H×W in [0, 1], "disparity": float H×W (0 invalid),
"valid": bool H×W, "name": str, ...}``. Geometric transforms keep every per-pixel entry aligned;
photometric ones touch only the images. Randomness comes from an explicit
``numpy.random.Generator`` so that data pipelines are reproducible.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

Sample = dict[str, Any]
PIXEL_KEYS = ("disparity", "valid", "occluded")


def _stats(values: Sequence[float], like: torch.Tensor, name: str) -> torch.Tensor:
    t = torch.as_tensor(values, dtype=like.dtype, device=like.device)
    if t.shape != (3,):
        raise ValueError(f"{name} must have 3 values (RGB), got {tuple(values)}")
    channel_dim = like.dim() - 3
    if channel_dim < 0 or like.shape[channel_dim] != 3:
        raise ValueError(f"expected an image of shape (..., 3, H, W), got {tuple(like.shape)}")
    return t.view(3, 1, 1)


def normalize(img: torch.Tensor, mean: Sequence[float], std: Sequence[float]) -> torch.Tensor:
    """``(img - mean) / std`` per channel for 3×H×W or B×3×H×W images in [0, 1]."""
    s = _stats(std, img, "std")
    if (s <= 0).any():
        raise ValueError(f"std must be positive, got {tuple(std)}")
    return (img - _stats(mean, img, "mean")) / s


def denormalize(img: torch.Tensor, mean: Sequence[float], std: Sequence[float]) -> torch.Tensor:
    """Inverse of :func:`normalize`."""
    return img * _stats(std, img, "std") + _stats(mean, img, "mean")


def normalize_for(img: torch.Tensor, config: Any) -> torch.Tensor:
    """Normalise with the statistics a model carries (``model.config`` or a ModelConfig)."""
    cfg = getattr(config, "config", config)
    if not (hasattr(cfg, "mean") and hasattr(cfg, "std")):
        raise ValueError(f"normalize_for: {type(config).__name__} carries no mean/std statistics")
    return normalize(img, cfg.mean, cfg.std)


def normalize_sample(sample: Sample, mean: Sequence[float], std: Sequence[float]) -> Sample:
    out = dict(sample)
    out["left"] = normalize(sample["left"], mean, std)
    out["right"] = normalize(sample["right"], mean, std)
    return out


# ---------------------------------------------------------------------------------------------
# geometry


def crop(sample: Sample, top: int, left: int, height: int, width: int) -> Sample:
    """Crop every per-pixel entry of ``sample`` to the given window (must lie inside)."""
    h, w = sample["left"].shape[-2:]
    if top < 0 or left < 0 or top + height > h or left + width > w:
        raise ValueError(f"crop window ({top}, {left}, {height}, {width}) does not fit a {h}×{w} sample")
    out = dict(sample)
    for key in ("left", "right", *PIXEL_KEYS):
        if key in sample and sample[key] is not None:
            out[key] = sample[key][..., top:top + height, left:left + width]
    return out


def pad_to(sample: Sample, height: int, width: int) -> Sample:
    """Pad at the bottom/right up to ``height``×``width``; padded pixels are invalid, images 0."""
    h, w = sample["left"].shape[-2:]
    ph, pw = max(height - h, 0), max(width - w, 0)
    if ph == 0 and pw == 0:
        return sample
    out = dict(sample)
    for key in ("left", "right", *PIXEL_KEYS):
        value = sample.get(key)
        if value is None:
            continue
        fill = True if key == "occluded" else 0
        padded = torch.full((*value.shape[:-2], h + ph, w + pw), fill, dtype=value.dtype)
        padded[..., :h, :w] = value
        out[key] = padded
    return out


def random_crop(sample: Sample, size: tuple[int, int], rng: np.random.Generator, pad: bool = True) -> Sample:
    """A uniformly placed ``size`` = (H, W) crop. A smaller sample is padded first (padding
    invalid), or with ``pad=False`` refused: training crops must not learn from padding."""
    height, width = size
    h, w = sample["left"].shape[-2:]
    if not pad and (h < height or w < width):
        raise ValueError(f"sample {sample.get('name', '?')!r} is {h}x{w}, smaller than the crop {height}x{width}")
    sample = pad_to(sample, height, width)
    h, w = sample["left"].shape[-2:]
    top = int(rng.integers(0, h - height + 1))
    left = int(rng.integers(0, w - width + 1))
    return crop(sample, top, left, height, width)


# ---------------------------------------------------------------------------------------------
# photometry


def photometric_jitter(img: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
    """Brightness, contrast and gamma in [0.8, 1.2] and a per-channel gain in [0.95, 1.05]: the
    jitter of GwcNet-style recipes, on a 3 x H x W image in [0, 1]."""
    brightness = rng.uniform(0.8, 1.2)
    contrast = rng.uniform(0.8, 1.2)
    gamma = rng.uniform(0.8, 1.2)
    gain = torch.from_numpy(rng.uniform(0.95, 1.05, size=(3, 1, 1)).astype(np.float32))
    mean = img.mean()
    out = ((img - mean) * contrast + mean) * brightness * gain
    return out.clamp(0.0, 1.0) ** gamma


def jitter_views(sample: Sample, key: Sequence[int], asymmetric: bool = True) -> Sample:
    """The training colour augmentation: :func:`photometric_jitter` on each view.

    The draws come from generators seeded by ``key`` (the trainer's ``(seed, epoch, index)``), so a
    sample's augmentation does not depend on the DataLoader worker, the rank or what ran before it.
    ``asymmetric`` gives the right view its own jitter (real stereo endoscopes differ in brightness
    and colour between views); otherwise both views share the left's.
    """
    key = [int(k) for k in key]
    out = dict(sample)
    out["left"] = photometric_jitter(torch.as_tensor(sample["left"], dtype=torch.float32),
                                     np.random.default_rng([*key, 1]))
    out["right"] = photometric_jitter(torch.as_tensor(sample["right"], dtype=torch.float32),
                                      np.random.default_rng([*key, 2 if asymmetric else 1]))
    return out
