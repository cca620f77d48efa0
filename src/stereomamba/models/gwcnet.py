"""GwcNet baselines (Guo et al., CVPR 2019): ``gwcnet-g`` and ``gwcnet-gc``.

Computes what xy-guo/GwcNet @ 0987074 computes: a PSMNet-style 2D residual tower gives 320
channels at H/4 (layer2, layer3 and layer4 outputs concatenated), a 40-group correlation volume
over max_disp/4 levels (``-gc`` appends a concatenation volume of a 12-channel projection, so the
3D head takes 40 + 24 = 64 channels), then the shared :class:`GwcAggregation` head.

The feature tower runs separately on the left and the right view, as the official code does:
in train mode each BatchNorm then normalises every view with that view's own statistics.
Batching the views together would change train-mode outputs.

Inputs of any H x W are padded at the bottom and right to a multiple of 16 (``config.pad_mode``:
``replicate`` repeats the last row/column, ``zeros`` pads with 0 in the normalised space) and the
disparity is cropped back; padding there never shifts a pixel, so disparities are unaffected
except near the padded border.
"""

from __future__ import annotations

import re
from collections.abc import Mapping

import torch
import torch.nn as nn

from ..checkpoint import check_state_dict
from ..config import ModelConfig
from ..registry import ModelEntry, register_model
from .aggregation import GwcAggregation, build_concat_volume, build_gwc_volume, init_gwc_weights
from .convert import strict_map
from .inputs import PAD_MODES, check_stereo_pair, pad_to_multiple

SIZE_MULTIPLE = 16
GWC_FEATURE_CHANNELS = 320  # 64 (layer2) + 128 (layer3) + 128 (layer4)
# ---------------------------------------------------------------------------------------------
# feature tower (official nesting so keys match: Sequential(conv, bn), blocks conv1.0 / conv2)


def convbn(in_channels: int, out_channels: int, stride: int = 1, dilation: int = 1,
           kernel_size: int = 3) -> nn.Sequential:
    padding = dilation if kernel_size == 3 else 0
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, kernel_size, stride=stride, padding=padding,
                  dilation=dilation, bias=False),
        nn.BatchNorm2d(out_channels),
    )


class BasicBlock(nn.Module):
    """PSMNet residual block: conv-BN-ReLU, conv-BN, + (projected) input, no ReLU after the sum."""

    def __init__(self, in_channels: int, channels: int, stride: int, dilation: int) -> None:
        super().__init__()
        self.conv1 = nn.Sequential(convbn(in_channels, channels, stride, dilation), nn.ReLU(inplace=True))
        self.conv2 = convbn(channels, channels, 1, dilation)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_channels != channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, channels, 1, stride=stride, bias=False), nn.BatchNorm2d(channels)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shortcut = x if self.downsample is None else self.downsample(x)
        return self.conv2(self.conv1(x)) + shortcut


def residual_layer(in_channels: int, channels: int, blocks: int, stride: int, dilation: int) -> nn.Sequential:
    layers = [BasicBlock(in_channels, channels, stride, dilation)]
    layers += [BasicBlock(channels, channels, 1, dilation) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


class GwcFeatures(nn.Module):
    """Image (B, 3, H, W) -> ``(gwc, concat)``: 320 ch at H/4, and the concat projection or None."""

    def __init__(self, concat_channels: int = 0) -> None:
        super().__init__()
        self.firstconv = nn.Sequential(
            convbn(3, 32, stride=2), nn.ReLU(inplace=True),
            convbn(32, 32), nn.ReLU(inplace=True),
            convbn(32, 32), nn.ReLU(inplace=True),
        )
        self.layer1 = residual_layer(32, 32, 3, 1, 1)
        self.layer2 = residual_layer(32, 64, 16, 2, 1)
        self.layer3 = residual_layer(64, 128, 3, 1, 1)
        self.layer4 = residual_layer(128, 128, 3, 1, 2)
        self.lastconv: nn.Module | None = None
        if concat_channels > 0:
            self.lastconv = nn.Sequential(
                convbn(GWC_FEATURE_CHANNELS, 128), nn.ReLU(inplace=True),
                nn.Conv2d(128, concat_channels, 1, bias=False),
            )

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        l2 = self.layer2(self.layer1(self.firstconv(x)))
        l3 = self.layer3(l2)
        l4 = self.layer4(l3)
        gwc = torch.cat((l2, l3, l4), dim=1)
        return gwc, (None if self.lastconv is None else self.lastconv(gwc))


# ---------------------------------------------------------------------------------------------
# the network


class GwcNet(nn.Module):
    """``model(left, right)``: normalised B x 3 x H x W views -> B x H x W (eval) or a list (train)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        _validate_config(cfg)
        self.config = cfg
        self.max_disp = cfg.max_disp
        self.num_groups = cfg.num_groups
        self.concat_channels = cfg.concat_channels
        self.pad_mode = cfg.pad_mode
        self.feature_extraction = GwcFeatures(cfg.concat_channels)
        init_gwc_weights(self.feature_extraction)
        self.disparity_head = GwcAggregation(cfg.num_groups + 2 * cfg.concat_channels, cfg.max_disp,
                                             channels=cfg.agg_channels, num_hourglasses=cfg.num_hourglasses)

    def cost_volume(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        """The volume the head consumes, for padded inputs; each view through the tower on its own."""
        gwc_l, concat_l = self.feature_extraction(left)
        gwc_r, concat_r = self.feature_extraction(right)
        levels = self.max_disp // 4
        volume = build_gwc_volume(gwc_l, gwc_r, levels, self.num_groups)
        if concat_l is not None and concat_r is not None:
            volume = torch.cat((volume, build_concat_volume(concat_l, concat_r, levels)), dim=1)
        return volume

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor | list[torch.Tensor]:
        check_stereo_pair(left, right, type(self).__name__, next(self.parameters()).dtype)
        h, w = left.shape[-2:]
        left_p = pad_to_multiple(left, SIZE_MULTIPLE, self.pad_mode)
        right_p = pad_to_multiple(right, SIZE_MULTIPLE, self.pad_mode)
        out = self.disparity_head(self.cost_volume(left_p, right_p), left_p.shape[-2:])
        if isinstance(out, list):
            return [m[:, :h, :w] for m in out]
        return out[:, :h, :w]


def _validate_config(cfg: ModelConfig) -> None:
    if cfg.architecture not in ("gwcnet-g", "gwcnet-gc"):
        raise ValueError(f"GwcNet builds architectures gwcnet-g / gwcnet-gc, not {cfg.architecture!r}")
    if cfg.max_disp < 16 or cfg.max_disp % 16:
        raise ValueError(f"model.max_disp must be a positive multiple of 16 for GwcNet (the volume has "
                         f"max_disp/4 levels halved twice), got {cfg.max_disp}")
    if cfg.num_groups < 1 or GWC_FEATURE_CHANNELS % cfg.num_groups:
        raise ValueError(f"model.num_groups must divide the {GWC_FEATURE_CHANNELS} feature channels, got {cfg.num_groups}")
    if cfg.architecture == "gwcnet-g" and cfg.concat_channels != 0:
        raise ValueError(f"gwcnet-g has no concatenation volume: model.concat_channels must be 0, got {cfg.concat_channels}")
    if cfg.architecture == "gwcnet-gc" and cfg.concat_channels < 1:
        raise ValueError(f"gwcnet-gc needs model.concat_channels >= 1, got {cfg.concat_channels}")
    if cfg.pad_mode not in PAD_MODES:
        raise ValueError(f"model.pad_mode must be one of {PAD_MODES}, got {cfg.pad_mode!r}")


def build_gwcnet(cfg: ModelConfig) -> GwcNet:
    return GwcNet(cfg)


# ---------------------------------------------------------------------------------------------
# official weights


_HEAD_KEY = re.compile(r"^(dres\d+|classif\d+)\.")


def _convert(state: Mapping[str, torch.Tensor], name: str) -> tuple[str, dict[str, torch.Tensor], list[str]]:
    """Official GwcNet keys -> ours: ``feature_extraction.*`` unchanged, the head under ``disparity_head.``.

    Any key our ``name`` model does not have (for example ``lastconv`` offered to gwcnet-g) is
    rejected by name, and so is every missing or mis-shaped tensor.
    """
    from ..registry import create_model

    with torch.device("meta"):
        reference = create_model(name)
    expected = set(reference.state_dict())

    def rename(key: str) -> str | None:
        if key.startswith("feature_extraction."):
            new = key
        elif _HEAD_KEY.match(key):
            new = "disparity_head." + key
        else:
            return None
        return new if new in expected else None

    ours, dropped = strict_map(state, rename)
    check_state_dict(reference, ours, source=f"official {name} state dict (converted)")
    return name, ours, dropped


def convert_gwcnet_g(state: Mapping[str, torch.Tensor]) -> tuple[str, dict[str, torch.Tensor], list[str]]:
    return _convert(state, "gwcnet-g")


def convert_gwcnet_gc(state: Mapping[str, torch.Tensor]) -> tuple[str, dict[str, torch.Tensor], list[str]]:
    return _convert(state, "gwcnet-gc")


# ---------------------------------------------------------------------------------------------
# registry

for _name, _concat, _about in (
    ("gwcnet-g", 0, "GwcNet-g baseline: 40-group correlation volume (6,518,560 parameters)"),
    ("gwcnet-gc", 12, "GwcNet-gc baseline: group-wise + 24-channel concatenation volume (6,909,728 parameters)"),
):
    register_model(ModelEntry(
        name=_name,
        builder=build_gwcnet,
        default_config=ModelConfig(architecture=_name, max_disp=192, num_groups=40, concat_channels=_concat),
        description=_about,
        size_multiple=SIZE_MULTIPLE,
        tags=("baseline", "gwcnet"),
    ))
