"""StereoMamba: VMamba backbone + feature fusion + Mamba-2 cross attention + GwcNet head.

One class covers every variant; :class:`~stereomamba.config.ModelConfig` selects the paper
form (``stereomamba``), the authors' 2026 release form (``stereomamba-release``), the ablation
without MFF (``stereomamba-base``) and a small CPU configuration (``stereomamba-tiny``).

This module also holds the converters from the authors' state dicts (``convert_paper``,
``convert_release``): an explicit official -> ours renaming applied through
:func:`~stereomamba.models.convert.strict_map`. Our parameters keep the official shapes.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import torch
import torch.nn as nn

from ..checkpoint import CheckpointError
from ..config import ModelConfig
from ..registry import ModelEntry, register_model
from .convert import strict_map, wrapper_prefix_hint
from .cross_attention import CrossAttentionBranch
from .fusion import build_fusion
from .inputs import check_stereo_pair, pad_to_multiple
from .vmamba import VMambaBackbone


@dataclass
class StereoFeatures:
    """Everything up to the cost volume, for one padded pair (kept for tests and inspection)."""

    backbone_left: list[torch.Tensor]
    backbone_right: list[torch.Tensor]
    fused_left: torch.Tensor  # channel-last (B, H/4, W/4, C)
    fused_right: torch.Tensor
    tokens_left: torch.Tensor | None  # cross-branch input, channel-last
    attn_left: torch.Tensor | None  # cross block output, channel-last
    attn_right: torch.Tensor | None
    final_left: torch.Tensor  # (B, C, H/4, W/4): what enters the cost volume
    final_right: torch.Tensor


def _batched(fn: Callable[[torch.Tensor], torch.Tensor], left: torch.Tensor, right: torch.Tensor,
             together: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Apply ``fn`` to both views: in one batched call, or (BatchNorm inside) one call per view,
    so that each view is normalised with its own statistics as in the authors' code."""
    if not together:
        return fn(left), fn(right)
    out = fn(torch.cat([left, right], dim=0))
    return out[: left.shape[0]], out[left.shape[0]:]


class StereoMamba(nn.Module):
    """``model(left, right)``: normalised B x 3 x H x W images of any size -> disparity.

    Eval mode returns the final disparity (B, H, W); train mode the list of
    ``num_hourglasses + 1`` maps. Inputs are padded (bottom/right, ``config.pad_mode``) to the
    backbone's stride and the outputs cropped back.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        from .aggregation import GwcAggregation

        self.config = config
        _validate(config)
        self.backbone = VMambaBackbone(config.depths, config.dims, config.patch_size, config.d_state,
                                       config.ssm_ratio, config.mlp_ratio, config.drop_path_rate)
        self.fusion = build_fusion(config.fusion, self.backbone.out_channels, config.fusion_channels,
                                   config.fusion_branch_channels, config.fusion_shared_upsample)
        if isinstance(getattr(self.fusion, "bn", None), nn.BatchNorm2d) != config.feature_batchnorm:
            raise ValueError(f"fusion {config.fusion!r} does not fit feature_batchnorm={config.feature_batchnorm} "
                             "('mff-release' has its BatchNorm, the others have none)")
        self.cross = None
        if config.cross_attention:
            self.cross = CrossAttentionBranch(
                config.fusion_channels, config.cross_d_model, config.cross_patch_size, config.feature_batchnorm,
                d_state=config.cross_d_state, headdim=config.cross_headdim, expand=config.cross_expand,
                d_conv=config.cross_d_conv, chunk_size=config.cross_chunk_size,
                right_view_skips_conv=config.right_view_skips_conv)
        self.levels = config.max_disp // 4
        self.head = GwcAggregation(config.num_groups, config.max_disp, config.agg_channels, config.num_hourglasses)

    @property
    def size_multiple(self) -> int:
        # the backbone's stride; the 3D head needs H/4 and W/4 divisible by 4 on top of that
        return max(self.backbone.stride, 16)

    def extract(self, left: torch.Tensor, right: torch.Tensor) -> StereoFeatures:
        """Features of an already padded pair, up to (not including) the cost volume."""
        back_l, back_r = self._backbone_pair(left, right)
        fused_l, fused_r = self._fuse_pair(back_l, back_r)
        if self.cross is None:
            final_l, final_r = fused_l.permute(0, 3, 1, 2), fused_r.permute(0, 3, 1, 2)
            return StereoFeatures(back_l, back_r, fused_l, fused_r, None, None, None, final_l, final_r)
        if self.cross.patch_embed is not None:
            tok_l, tok_r = _batched(self.cross.patch_embed, left, right, together=True)
            tok_l, tok_r = tok_l.permute(0, 2, 3, 1), tok_r.permute(0, 2, 3, 1)
        else:
            tok_l, tok_r = fused_l, fused_r
        attn_l, attn_r = self.cross.attend(tok_l, tok_r)
        if self.cross.bn is None:
            final = self.cross.fuse_view(torch.cat([attn_l, attn_r]), torch.cat([fused_l, fused_r]))
            final_l, final_r = final[: left.shape[0]], final[left.shape[0]:]
        else:
            final_l, final_r = self.cross.fuse_view(attn_l, fused_l), self.cross.fuse_view(attn_r, fused_r)
        return StereoFeatures(back_l, back_r, fused_l, fused_r, tok_l, attn_l, attn_r, final_l, final_r)

    def _backbone_pair(self, left: torch.Tensor, right: torch.Tensor) -> tuple[list[torch.Tensor], ...]:
        # LayerNorm only, so batching both views is exact: it halves the per-op overhead that
        # dominates small inputs; large inputs without autograd go one view at a time (half the peak memory)
        if not torch.is_grad_enabled() and left.shape[-2] * left.shape[-1] > BATCH_VIEWS_MAX_PIXELS:
            return self.backbone(left), self.backbone(right)
        feats = self.backbone(torch.cat([left, right], dim=0))
        b = left.shape[0]
        return [f[:b] for f in feats], [f[b:] for f in feats]

    def _fuse_pair(self, back_l: list[torch.Tensor], back_r: list[torch.Tensor]) -> tuple[torch.Tensor, ...]:
        if getattr(self.fusion, "has_batchnorm", False):
            return self.fusion(back_l), self.fusion(back_r)
        b = back_l[0].shape[0]
        out = self.fusion([torch.cat([fl, fr], dim=0) for fl, fr in zip(back_l, back_r)])
        return out[:b], out[b:]

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor | list[torch.Tensor]:
        from .aggregation import build_gwc_volume

        check_stereo_pair(left, right, "StereoMamba", next(self.parameters()).dtype)
        h, w = left.shape[-2:]
        multiple = self.size_multiple
        left_p = pad_to_multiple(left, multiple, self.config.pad_mode)
        right_p = pad_to_multiple(right, multiple, self.config.pad_mode)
        feats = self.extract(left_p, right_p)
        final_left, final_right = feats.final_left, feats.final_right
        del feats  # the backbone and fusion maps are not needed by the head: free them first
        # the volume travels in a list so that no frame of ours keeps it alive inside the head
        holder = [build_gwc_volume(final_left, final_right, self.levels, self.config.num_groups)]
        del final_left, final_right
        out_size = (left_p.shape[-2], left_p.shape[-1])
        out = self.head(holder.pop(), out_size) if self.training else self.head.infer(holder, out_size)
        if isinstance(out, torch.Tensor):
            return out[:, :h, :w]
        return [o[:, :h, :w] for o in out]


# above this many pixels per image an inference pass runs the backbone on one view at a time
BATCH_VIEWS_MAX_PIXELS = 512 * 512


def _validate(cfg: ModelConfig) -> None:
    if cfg.architecture != "stereomamba":
        raise ValueError(f"StereoMamba builder got architecture {cfg.architecture!r}")
    if cfg.max_disp % 16 or cfg.max_disp <= 0:
        raise ValueError(f"max_disp must be a positive multiple of 16 (D/4 levels, divisible by 4), got {cfg.max_disp}")
    if cfg.pad_mode not in ("replicate", "zeros"):
        raise ValueError(f"pad_mode must be 'replicate' or 'zeros', got {cfg.pad_mode!r}")
    if cfg.fusion_channels % cfg.num_groups:
        raise ValueError(f"fusion_channels {cfg.fusion_channels} is not divisible by num_groups {cfg.num_groups}")
    if cfg.concat_channels:
        raise ValueError("StereoMamba uses the group-wise volume only; concat_channels must be 0")
    if cfg.patch_size != 4:
        raise ValueError(f"the fusion and the head assume features at H/4: patch_size must be 4, got {cfg.patch_size}")


def build_stereomamba(cfg: ModelConfig) -> StereoMamba:
    return StereoMamba(cfg)


# ---------------------------------------------------------------------------------------------
# registry

PAPER = ModelConfig()
RELEASE = ModelConfig(
    depths=(2, 2, 9), dims=(96, 192, 384), fusion="mff-release", fusion_channels=256, fusion_branch_channels=128,
    fusion_shared_upsample=True, feature_batchnorm=True, cross_d_model=256, cross_patch_size=0,
    right_view_skips_conv=True, num_groups=32)
# Ablation without MFF (our definition, docs/models.md): only f[0] is used, so only the backbone up to
# f[0] is built (stage 1 and its downsample; a zero-block last stage). The deeper stages of the paper
# backbone would not change the output at all, so building them would only add dead parameters.
# Its two blocks keep the stochastic-depth rates of §1's first two (0 and 0.1 / 14, of 15 blocks).
BASE = ModelConfig(depths=(2, 0), dims=(96, 192), fusion="proj", drop_path_rate=0.1 / 14)
# Small enough for CPU training: one forward+backward at 256x512, batch 1, in about a second.
TINY = ModelConfig(
    depths=(1, 1, 2, 1), dims=(16, 32, 64, 128), d_state=1, mlp_ratio=2.0, drop_path_rate=0.0,
    fusion_channels=64, cross_d_model=32, cross_d_state=16, cross_headdim=16, num_groups=8, max_disp=64,
    agg_channels=8, num_hourglasses=3)

register_model(ModelEntry(
    "stereomamba", build_stereomamba, PAPER, size_multiple=32,
    description="paper model: VMamba [2,2,9,2] + MFF + Mamba-2 cross attention + GwcNet head (62.5 M)"))
register_model(ModelEntry(
    "stereomamba-release", build_stereomamba, RELEASE, size_multiple=16,
    description="layout of the authors' 2026 released weights (3 stages, BN, right-view quirk on)"))
register_model(ModelEntry(
    "stereomamba-base", build_stereomamba, BASE, size_multiple=16,
    description="ablation without MFF: f[0] upsampled x2 + 1x1 projection to 384 ch"))
register_model(ModelEntry(
    "stereomamba-tiny", build_stereomamba, TINY, size_multiple=32,
    description="small CPU-trainable configuration (d_state 1, max_disp 64, 3D width 8)"))


# ---------------------------------------------------------------------------------------------
# converters from the authors' state dicts

# (official regex, our replacement); the first full match wins
_BACKBONE_RULES: list[tuple[str, str]] = [
    (r"feature_extractor\.patch_embed\.0\.(weight|bias)", r"backbone.patch_embed.proj.\1"),
    (r"feature_extractor\.patch_embed\.2\.(weight|bias)", r"backbone.patch_embed.norm.\1"),
    (r"feature_extractor\.layers\.(\d+)\.downsample\.1\.(weight|bias)", r"backbone.stages.\1.downsample.conv.\2"),
    (r"feature_extractor\.layers\.(\d+)\.downsample\.3\.(weight|bias)", r"backbone.stages.\1.downsample.norm.\2"),
    (r"feature_extractor\.layers\.(\d+)\.blocks\.(\d+)\.norm\.(weight|bias)", r"backbone.stages.\1.blocks.\2.norm1.\3"),
    (r"feature_extractor\.layers\.(\d+)\.blocks\.(\d+)\.norm2\.(weight|bias)", r"backbone.stages.\1.blocks.\2.norm2.\3"),
    (r"feature_extractor\.layers\.(\d+)\.blocks\.(\d+)\.mlp\.(fc[12])\.(weight|bias)",
     r"backbone.stages.\1.blocks.\2.mlp.\3.\4"),
    (r"feature_extractor\.layers\.(\d+)\.blocks\.(\d+)\.op\.A_logs", r"backbone.stages.\1.blocks.\2.ss2d.A_log"),
    (r"feature_extractor\.layers\.(\d+)\.blocks\.(\d+)\.op\.Ds", r"backbone.stages.\1.blocks.\2.ss2d.D"),
    (r"feature_extractor\.layers\.(\d+)\.blocks\.(\d+)\.op\.dt_projs_bias", r"backbone.stages.\1.blocks.\2.ss2d.dt_bias"),
    (r"feature_extractor\.layers\.(\d+)\.blocks\.(\d+)\.op\.x_proj\.weight",
     r"backbone.stages.\1.blocks.\2.ss2d.x_proj_weight"),
    (r"feature_extractor\.layers\.(\d+)\.blocks\.(\d+)\.op\.dt_projs\.weight",
     r"backbone.stages.\1.blocks.\2.ss2d.dt_proj_weight"),
    (r"feature_extractor\.layers\.(\d+)\.blocks\.(\d+)\.op\.conv2d\.(weight|bias)",
     r"backbone.stages.\1.blocks.\2.ss2d.dwconv.\3"),
    (r"feature_extractor\.layers\.(\d+)\.blocks\.(\d+)\.op\.(in_proj|out_proj)\.weight",
     r"backbone.stages.\1.blocks.\2.ss2d.\3.weight"),
    (r"feature_extractor\.layers\.(\d+)\.blocks\.(\d+)\.op\.out_norm\.(weight|bias)",
     r"backbone.stages.\1.blocks.\2.ss2d.out_norm.\3"),
]
_CROSS_RULES: list[tuple[str, str]] = [
    (r"CrossAttn\.cross_attn\.(dt_bias|A_log|D)", r"cross.mamba.\1"),
    (r"CrossAttn\.cross_attn\.(in_proj|out_proj)\.weight", r"cross.mamba.\1.weight"),
    (r"CrossAttn\.cross_attn\.conv1d\.(weight|bias)", r"cross.mamba.conv1d.\1"),
    (r"CrossAttn\.cross_attn\.norm\.weight", r"cross.mamba.norm.weight"),
    (r"CrossAttn\.conv_concat\.0\.(weight|bias)", r"cross.fuse.\1"),
    (r"CrossAttn\.conv_concat\.2\.(weight|bias|running_mean|running_var|num_batches_tracked)", r"cross.bn.\1"),
]
# the 3D head's submodules carry the official names; only the prefix changes
_HEAD_RULES: list[tuple[str, str]] = [(r"disparity_head\.(.+)", r"head.\1")]

_PAPER_RULES = _BACKBONE_RULES + [
    (r"feature_fusion\.upsample_level3\.0\.(weight|bias)", r"fusion.upsample_f3.\1"),
    (r"feature_fusion\.conv_concat\.0\.(weight|bias)", r"fusion.fuse_f3_f0.\1"),
    (r"feature_fusion\.upsample_level0\.0\.(weight|bias)", r"fusion.upsample_fused.\1"),
    (r"feature_fusion\.upsample_level1\.0\.(weight|bias)", r"fusion.upsample_f1.\1"),
    (r"feature_fusion\.fusion_conv\.0\.(weight|bias)", r"fusion.fuse_out.\1"),
    # in the paper code this conv is the image patch embedding of the cross branch (it is used)
    (r"CrossAttn\.cross_attn\.downsample\.(weight|bias)", r"cross.patch_embed.\1"),
] + _CROSS_RULES + _HEAD_RULES

_RELEASE_FUSION_COMMON = [
    (r"feature_fusion\.fusion_conv\.0\.(weight|bias)", r"fusion.fuse.\1"),
    (r"feature_fusion\.fusion_conv\.2\.(weight|bias|running_mean|running_var|num_batches_tracked)", r"fusion.bn.\1"),
]
# layout B: one transposed conv for f[1] and f[2]
_RELEASE_RULES_SHARED = _BACKBONE_RULES + [
    (r"feature_fusion\.upsample_192\.0\.(weight|bias)", r"fusion.upsample_f0.\1"),
    (r"feature_fusion\.upsample_384\.0\.(weight|bias)", r"fusion.upsample_f1.\1"),
] + _RELEASE_FUSION_COMMON + _CROSS_RULES + _HEAD_RULES
# layout B0: upsample_level<i> acts on f[i]
_RELEASE_RULES_SEPARATE = _BACKBONE_RULES + [
    (r"feature_fusion\.upsample_level([012])\.0\.(weight|bias)", r"fusion.upsample_f\1.\2"),
] + _RELEASE_FUSION_COMMON + _CROSS_RULES + _HEAD_RULES

# the 2026 code builds a Conv2d(64 -> d_model, k4, s4) in the cross block and never calls it
_RELEASE_DEAD = re.compile(r"CrossAttn\.cross_attn\.downsample\.(weight|bias)")


def _renamer(rules: list[tuple[str, str]]) -> Callable[[str], str | None]:
    compiled = [(re.compile(pattern), repl) for pattern, repl in rules]

    def rename(key: str) -> str | None:
        for pattern, repl in compiled:
            if pattern.fullmatch(key):
                return pattern.sub(repl, key)
        return None

    return rename


def _require(state: Mapping[str, torch.Tensor], keys: tuple[str, ...], layout: str) -> None:
    missing = [k for k in keys if k not in state]
    if missing:
        raise CheckpointError(f"not a '{layout}' StereoMamba state dict: missing {', '.join(missing)}"
                              f"{wrapper_prefix_hint(list(state))}")


def convert_paper(state: Mapping[str, torch.Tensor]) -> tuple[str, dict[str, torch.Tensor], list[str], dict]:
    """The authors' 2025 (paper-era) state dict -> ``stereomamba`` with their right-view quirk on."""
    _require(state, ("feature_fusion.upsample_level3.0.weight", "CrossAttn.cross_attn.downsample.weight"), "paper")
    ours, dropped = strict_map(state, _renamer(_PAPER_RULES))
    return "stereomamba", ours, dropped, {"right_view_skips_conv": True}


def convert_release(state: Mapping[str, torch.Tensor]) -> tuple[str, dict[str, torch.Tensor], list[str], dict]:
    """The authors' 2026 state dict (layout B, or the earlier B0 names) -> ``stereomamba-release``.

    B shares ``upsample_384`` between f[1] and f[2]; B0 has ``upsample_level0/1/2``. Ours
    represents that by ``fusion_shared_upsample`` (True for B, False for B0). The dead cross
    block conv is dropped and reported.
    """
    if "feature_fusion.upsample_384.0.weight" in state:
        rules, overrides = _RELEASE_RULES_SHARED, {"fusion_shared_upsample": True}
    elif "feature_fusion.upsample_level2.0.weight" in state:
        rules, overrides = _RELEASE_RULES_SEPARATE, {"fusion_shared_upsample": False}
    else:
        raise CheckpointError("not a 'release' StereoMamba state dict: found neither "
                              "feature_fusion.upsample_384 (2026 layout) nor feature_fusion.upsample_level2 "
                              f"(earlier 2026 layout){wrapper_prefix_hint(list(state))}")
    ours, dropped = strict_map(state, _renamer(rules), dropped=lambda k: bool(_RELEASE_DEAD.fullmatch(k)))
    return "stereomamba-release", ours, dropped, overrides
