"""LPIPS, only when the ``lpips`` package and its network weights are already on this machine.

Nothing is ever downloaded: LPIPS needs both its linear heads (shipped in the package) and an
ImageNet trunk (AlexNet/VGG from torchvision's cache). When any part is missing the metric is
reported as ``"skipped: <reason>"`` instead of a number.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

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
        return f"the {e.name} package is not installed (pip install 'stereomamba[lpips]')"
    import torch

    trunk = Path(torch.hub.get_dir()) / "checkpoints" / _TRUNK_FILES[net]
    if not trunk.is_file():
        return f"LPIPS-{net} trunk weights are not present at {trunk} (never downloaded here)"
    return None


def load_lpips(net: str = "alex") -> Callable[[np.ndarray, np.ndarray], float]:
    """A function (a, b) -> LPIPS distance for H x W x 3 RGB images in [-1, 1]."""
    reason = lpips_unavailable_reason(net)
    if reason is not None:
        raise RuntimeError(f"LPIPS unavailable: {reason}")
    import lpips
    import torch

    model = lpips.LPIPS(net=net, verbose=False).eval()

    def distance(a: np.ndarray, b: np.ndarray) -> float:
        ta = torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32)).permute(2, 0, 1)[None]
        tb = torch.from_numpy(np.ascontiguousarray(b, dtype=np.float32)).permute(2, 0, 1)[None]
        with torch.inference_mode():
            return float(model(ta, tb).item())

    return distance
