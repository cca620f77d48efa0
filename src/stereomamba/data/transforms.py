"""Normalisation and augmentation on the sample-dict format.

A sample is ``{"left", "right": float 3×H×W in [0, 1], "disparity": float H×W (0 invalid),
"valid": bool H×W, "name": str, ...}``. Geometric transforms keep every per-pixel entry aligned;
photometric ones touch only the images. Randomness comes from an explicit
``numpy.random.Generator`` so that data pipelines are reproducible.
"""

from __future__ import annotations

import zlib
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


def random_crop(sample: Sample, size: tuple[int, int], rng: np.random.Generator) -> Sample:
    """A uniformly placed ``size`` = (H, W) crop; smaller samples are padded first (padding invalid)."""
    height, width = size
    sample = pad_to(sample, height, width)
    h, w = sample["left"].shape[-2:]
    top = int(rng.integers(0, h - height + 1))
    left = int(rng.integers(0, w - width + 1))
    return crop(sample, top, left, height, width)


# ---------------------------------------------------------------------------------------------
# photometry


def _adjust(img: torch.Tensor, gain: float, bias: float, gamma: float, saturation: float) -> torch.Tensor:
    grey = img.mean(dim=-3, keepdim=True)
    img = grey + (img - grey) * saturation
    img = img.clamp(0, 1) ** gamma
    return (img * gain + bias).clamp(0, 1)


def color_augment(sample: Sample, rng: np.random.Generator, asymmetric: bool = False,
                  strength: float = 1.0) -> Sample:
    """Random gain, bias, gamma, saturation and per-channel tint, shared by both views.

    With ``asymmetric`` the right view gets its own, smaller extra change, mimicking the
    left/right brightness and colour differences of real stereo endoscopes.
    """
    def draw(scale: float) -> tuple[float, float, float, float, torch.Tensor]:
        s = strength * scale
        return (float(np.exp(rng.normal(0, 0.15 * s))), float(rng.normal(0, 0.05 * s)),
                float(np.exp(rng.normal(0, 0.15 * s))), float(np.clip(1 + rng.normal(0, 0.2 * s), 0, 2)),
                torch.as_tensor(np.exp(rng.normal(0, 0.05 * s, size=3)), dtype=torch.float32).view(3, 1, 1))

    gain, bias, gamma, sat, tint = draw(1.0)
    out = dict(sample)
    out["left"] = _adjust(sample["left"] * tint, gain, bias, gamma, sat)
    out["right"] = _adjust(sample["right"] * tint, gain, bias, gamma, sat)
    if asymmetric:
        g2, b2, gm2, s2, t2 = draw(0.4)
        out["right"] = _adjust(out["right"] * t2, g2, b2, gm2, s2)
    return out


class TrainAugment:
    """Random crop (+ optional shared / asymmetric colour changes) for training samples."""

    def __init__(self, crop_size: tuple[int, int] | None, color: bool = True, asymmetric: bool = True,
                 seed: int = 0) -> None:
        self.crop_size = crop_size
        self.color = color
        self.asymmetric = asymmetric
        self.seed = seed
        self.calls = 0

    def __call__(self, sample: Sample) -> Sample:
        # a fresh stream per call, keyed by the sample's name too: DataLoader workers each hold a
        # copy of this object (and its counter), and must not replay each other's augmentations
        rng = np.random.default_rng([self.seed, zlib.crc32(str(sample.get("name", "")).encode()), self.calls])
        self.calls += 1
        if self.crop_size is not None:
            sample = random_crop(sample, self.crop_size, rng)
        if self.color:
            sample = color_augment(sample, rng, asymmetric=self.asymmetric)
        return sample
