"""Multidimensional feature fusion (MFF): backbone features of several strides -> one map at H/4.

Three forms, chosen by ``ModelConfig.fusion``:

* ``"mff"`` (paper, spec section 1.2): deepest features upsampled x4 and merged with f[0] at
  H/8, that result upsampled x2, merged with f[1] upsampled x4; ReLU after every layer, no norm.
* ``"mff-release"`` (the authors' 2026 code, spec section 3): f[0] x2, f[1] and f[2] x4 with
  transposed convs to ``branch_channels`` each, concatenated, Conv3x3 -> ReLU -> BatchNorm.
  ``shared_upsample`` uses ONE transposed conv for f[1] and f[2] (their current code, layout B);
  off, f[1] and f[2] have their own (their earlier layout B0).
* ``"proj"`` (ablation "without MFF", our definition): f[0] upsampled x2 bilinearly, then a 1x1
  conv + ReLU to the output width; deeper features are ignored.

Inputs are the backbone's channel-last features; every form returns channel-last (B, H/4, W/4, C).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F


def _to_bchw(x: torch.Tensor) -> torch.Tensor:
    return x.permute(0, 3, 1, 2)


class PaperMFF(nn.Module):
    """Spec 1.2; ``feature_channels`` = channels of (f[0], f[1], f[2], f[3]) from a 4-stage backbone."""

    has_batchnorm = False

    def __init__(self, feature_channels: Sequence[int], out_channels: int) -> None:
        super().__init__()
        if len(feature_channels) != 4:
            raise ValueError(f"the paper MFF needs a 4-stage backbone, got {len(feature_channels)} feature maps")
        c0, c1, _c2, c3 = feature_channels
        f = out_channels
        self.upsample_f3 = nn.ConvTranspose2d(c3, f, kernel_size=4, stride=4)  # H/32 -> H/8
        self.fuse_f3_f0 = nn.Conv2d(f + c0, f, kernel_size=3, padding=1)
        self.upsample_fused = nn.ConvTranspose2d(f, f, kernel_size=4, stride=2, padding=1)  # H/8 -> H/4
        self.upsample_f1 = nn.ConvTranspose2d(c1, f, kernel_size=4, stride=4)  # H/16 -> H/4
        self.fuse_out = nn.Conv2d(2 * f, f, kernel_size=3, padding=1)

    def forward(self, features: Sequence[torch.Tensor]) -> torch.Tensor:
        f0, f1, _f2, f3 = (_to_bchw(f) for f in features)
        u3 = F.relu(self.upsample_f3(f3))
        mid = F.relu(self.fuse_f3_f0(torch.cat([u3, f0], dim=1)))
        u0 = F.relu(self.upsample_fused(mid))
        u1 = F.relu(self.upsample_f1(f1))
        return F.relu(self.fuse_out(torch.cat([u1, u0], dim=1))).permute(0, 2, 3, 1)


class ReleaseMFF(nn.Module):
    """Spec 3; ``feature_channels`` = channels of (f[0], f[1], f[2]) from a 3-stage backbone."""

    has_batchnorm = True

    def __init__(self, feature_channels: Sequence[int], out_channels: int, branch_channels: int = 128,
                 shared_upsample: bool = True) -> None:
        super().__init__()
        if len(feature_channels) != 3:
            raise ValueError(f"the release MFF needs a 3-stage backbone, got {len(feature_channels)} feature maps")
        c0, c1, c2 = feature_channels
        if shared_upsample and c1 != c2:
            raise ValueError(f"a shared upsample needs f[1] and f[2] of equal width, got {c1} and {c2}")
        self.upsample_f0 = nn.ConvTranspose2d(c0, branch_channels, kernel_size=2, stride=2)  # H/8 -> H/4
        self.upsample_f1 = nn.ConvTranspose2d(c1, branch_channels, kernel_size=4, stride=4)  # H/16 -> H/4
        # one module applied to f[1] and f[2] (layout B) or a separate one for f[2] (layout B0)
        self.upsample_f2 = (None if shared_upsample
                            else nn.ConvTranspose2d(c2, branch_channels, kernel_size=4, stride=4))
        self.fuse = nn.Conv2d(3 * branch_channels, out_channels, kernel_size=3, padding=1)
        self.bn = nn.BatchNorm2d(out_channels)

    def forward(self, features: Sequence[torch.Tensor]) -> torch.Tensor:
        f0, f1, f2 = (_to_bchw(f) for f in features)
        up_f2 = self.upsample_f2 if self.upsample_f2 is not None else self.upsample_f1
        parts = [F.relu(self.upsample_f0(f0)), F.relu(self.upsample_f1(f1)), F.relu(up_f2(f2))]
        x = self.bn(F.relu(self.fuse(torch.cat(parts, dim=1))))
        return x.permute(0, 2, 3, 1)


class ProjectionFusion(nn.Module):
    """Ablation without MFF: bilinear x2 of f[0] (H/8 -> H/4), then 1x1 conv + ReLU."""

    has_batchnorm = False

    def __init__(self, feature_channels: Sequence[int], out_channels: int) -> None:
        super().__init__()
        self.project = nn.Conv2d(feature_channels[0], out_channels, kernel_size=1)

    def forward(self, features: Sequence[torch.Tensor]) -> torch.Tensor:
        f0 = F.interpolate(_to_bchw(features[0]), scale_factor=2, mode="bilinear", align_corners=False)
        return F.relu(self.project(f0)).permute(0, 2, 3, 1)


def build_fusion(kind: str, feature_channels: Sequence[int], out_channels: int, branch_channels: int,
                 shared_upsample: bool) -> nn.Module:
    if kind == "mff":
        return PaperMFF(feature_channels, out_channels)
    if kind == "mff-release":
        return ReleaseMFF(feature_channels, out_channels, branch_channels, shared_upsample)
    if kind == "proj":
        return ProjectionFusion(feature_channels, out_channels)
    raise ValueError(f"unknown fusion {kind!r}; choose 'mff', 'mff-release' or 'proj'")
