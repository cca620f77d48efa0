"""Input handling shared by every stereo model: validation of the pair and padding to a size multiple."""

from __future__ import annotations

import torch
import torch.nn.functional as F

PAD_MODES = ("replicate", "zeros")


def check_stereo_pair(left: torch.Tensor, right: torch.Tensor, what: str = "model",
                      weights_dtype: torch.dtype | None = None) -> None:
    """Both views B x 3 x H x W (none of them 0), same shape, dtype and device, floating point,
    finite, and (given ``weights_dtype``) of the weights' dtype outside autocast; raise ValueError
    otherwise."""
    for side, img in (("left", left), ("right", right)):
        if not isinstance(img, torch.Tensor):
            raise ValueError(f"{what}: {side} image must be a tensor, got {type(img).__name__}")
        if img.ndim != 4 or img.shape[1] != 3:
            raise ValueError(f"{what}: {side} image must be B x 3 x H x W, got {tuple(img.shape)}")
        if not img.is_floating_point():
            raise ValueError(f"{what}: {side} image must be floating point (normalised), got {img.dtype}")
    if left.shape != right.shape:
        raise ValueError(f"{what}: left {tuple(left.shape)} and right {tuple(right.shape)} images differ in shape")
    if left.dtype != right.dtype or left.device != right.device:
        raise ValueError(f"{what}: left ({left.dtype}, {left.device}) and right ({right.dtype}, {right.device}) "
                         "images must share dtype and device")
    if weights_dtype is not None and left.dtype != weights_dtype and not _autocasting(left.device):
        raise ValueError(f"{what}: the images are {left.dtype} but the weights {weights_dtype}: convert one to the "
                         f"other (e.g. images.to({weights_dtype}) or model.to({left.dtype})), or run under "
                         "torch.autocast")
    if left.shape[0] == 0 or left.shape[2] == 0 or left.shape[3] == 0:
        raise ValueError(f"{what}: empty input {tuple(left.shape)} (batch, height and width must be >= 1)")
    for side, img in (("left", left), ("right", right)):
        if not bool(torch.isfinite(img).all()):
            raise ValueError(f"{what}: {side} image contains NaN or infinite values")


def _autocasting(device: torch.device) -> bool:
    try:
        return torch.is_autocast_enabled(device.type)
    except TypeError:  # a torch without the device argument
        return torch.is_autocast_enabled()


def pad_to_multiple(img: torch.Tensor, multiple: int, mode: str) -> torch.Tensor:
    """Pad bottom and right so H and W become multiples of ``multiple``."""
    h, w = img.shape[-2:]
    pad_h, pad_w = -h % multiple, -w % multiple
    if pad_h == 0 and pad_w == 0:
        return img
    if mode == "replicate":
        return F.pad(img, (0, pad_w, 0, pad_h), mode="replicate")
    if mode == "zeros":
        return F.pad(img, (0, pad_w, 0, pad_h), mode="constant", value=0.0)
    raise ValueError(f"pad_mode must be one of {PAD_MODES}, got {mode!r}")
