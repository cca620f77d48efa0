"""LPIPS, only when the ``lpips`` package and its network weights are already on this machine.

Nothing is ever downloaded: LPIPS needs both its linear heads (shipped in the package) and an
ImageNet trunk (AlexNet/VGG from torchvision's cache). When any part is missing the metric is
reported as ``"skipped: <reason>"`` instead of a number.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np


class LpipsDistance(Protocol):
    def __call__(self, a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float: ...


# file names torchvision uses for the ImageNet trunks LPIPS builds on
_TRUNK_FILES = {"alex": "alexnet-owt-7be5be79.pth", "vgg": "vgg16-397923af.pth"}


def lpips_unavailable_reason(net: str = "alex") -> str | None:
    """None when LPIPS-``net`` can run offline, else why it cannot."""
    if net not in _TRUNK_FILES:
        raise ValueError(f"LPIPS network must be one of {sorted(_TRUNK_FILES)}, got {net!r}")
    try:
        import lpips  # noqa: F401
        import torchvision  # noqa: F401
    except ImportError as e:
        return (f"the {e.name} package is not installed (pip install lpips, plus the torchvision release "
                "that matches your torch, so that pip does not replace torch)")
    import torch

    trunk = Path(torch.hub.get_dir()) / "checkpoints" / _TRUNK_FILES[net]
    if not trunk.is_file():
        return f"LPIPS-{net} trunk weights are not present at {trunk} (never downloaded here)"
    return None


def load_lpips(net: str = "alex") -> LpipsDistance:
    """A function ``(a, b, mask=None) -> LPIPS distance`` for H x W x 3 RGB images in [-1, 1].

    Without a mask it is LPIPS's own image-level distance (the per-layer spatial means, summed).
    With an H x W boolean mask it is the mean of LPIPS's per-pixel distance map (``spatial=True``,
    each layer's map upsampled to the image) over the masked pixels, so that pixels a protocol
    excludes do not count.
    """
    reason = lpips_unavailable_reason(net)
    if reason is not None:
        raise RuntimeError(f"LPIPS unavailable: {reason}")
    import lpips
    import torch

    whole = lpips.LPIPS(net=net, verbose=False).eval()
    per_pixel = None

    def tensor(img: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(img, dtype=np.float32)).permute(2, 0, 1)[None]

    def distance(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
        nonlocal per_pixel
        with torch.inference_mode():
            if mask is None:
                return float(whole(tensor(a), tensor(b)).item())
            mask = np.asarray(mask, dtype=bool)
            if mask.shape != a.shape[:2]:
                raise ValueError(f"LPIPS mask shape {mask.shape} does not match the image {a.shape[:2]}")
            if not mask.any():
                return float("nan")
            if per_pixel is None:
                per_pixel = lpips.LPIPS(net=net, spatial=True, verbose=False).eval()
            dist_map = per_pixel(tensor(a), tensor(b))[0, 0].numpy()
            return float(dist_map[mask].mean())

    return distance
