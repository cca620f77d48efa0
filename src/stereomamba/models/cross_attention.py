"""The cross-attention branch: a Mamba-2 block whose two views exchange keys and values.

Each view projects its tokens to (z, xBC, dt) as in mamba_ssm's ``Mamba2Simple``; the state
space of view s then runs with its *own* decay dt_s and query C_s but the *other* view's keys
B and values x (the paper's Eq. for Y^l):

    y_l = SSD(x_r, dt_l, A, B_r, C_l) + D * x_r
    y_r = SSD(x_l, dt_r, A, B_l, C_r) + D * x_l

followed by the gated RMSNorm ``RMSNorm(y * SiLU(z_s)) * w`` and an output projection.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..ops import ssd
from .vmamba import init_dt_bias


class GatedRMSNorm(nn.Module):
    """``RMSNorm(x * SiLU(z)) * weight`` over the whole channel dimension (norm after the gate)."""

    def __init__(self, dim: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        x = x * F.silu(z)
        return x * torch.rsqrt(x.pow(2).mean(dim=-1, keepdim=True) + self.eps) * self.weight


class CrossMamba2(nn.Module):
    """Mamba-2 style cross block over two token sequences (B, L, d_model) of the same length.

    ``right_view_skips_conv`` reproduces the authors' code, in which the right view's xBC is the
    raw projection (no causal conv1d, no SiLU); off, both views are treated alike.
    """

    def __init__(self, d_model: int, d_state: int = 64, headdim: int = 16, expand: int = 2, d_conv: int = 4,
                 chunk_size: int = 256, right_view_skips_conv: bool = False) -> None:
        super().__init__()
        self.d_model = d_model
        self.d_inner = expand * d_model
        if self.d_inner % headdim:
            raise ValueError(f"d_inner {self.d_inner} is not a multiple of headdim {headdim}")
        self.headdim = headdim
        self.nheads = self.d_inner // headdim
        self.d_state = d_state
        self.chunk_size = chunk_size
        self.right_view_skips_conv = right_view_skips_conv
        conv_dim = self.d_inner + 2 * d_state  # x, B, C (one group shared by all heads)
        self.in_proj = nn.Linear(d_model, self.d_inner + conv_dim + self.nheads, bias=False)
        self.conv1d = nn.Conv1d(conv_dim, conv_dim, kernel_size=d_conv, groups=conv_dim, padding=d_conv - 1)
        self.dt_bias = nn.Parameter(init_dt_bias((self.nheads,)))
        self.A_log = nn.Parameter(torch.log(torch.empty(self.nheads).uniform_(1.0, 16.0)))
        self.D = nn.Parameter(torch.ones(self.nheads))
        self.norm = GatedRMSNorm(self.d_inner)
        self.out_proj = nn.Linear(self.d_inner, d_model, bias=False)
        for lin in (self.in_proj, self.out_proj):
            nn.init.kaiming_uniform_(lin.weight, a=math.sqrt(5))

    def _project(self, tokens: torch.Tensor, use_conv: bool) -> tuple[torch.Tensor, ...]:
        """tokens (B, L, d_model) -> z, x (B, L, h, P), B, C (B, L, 1, N), dt (B, L, h)."""
        b, length, _ = tokens.shape
        z, xbc, dt = torch.split(self.in_proj(tokens), [self.d_inner, self.d_inner + 2 * self.d_state, self.nheads],
                                 dim=-1)
        if use_conv:
            xbc = F.silu(self._causal_conv(xbc))
        x, bmat, cmat = torch.split(xbc, [self.d_inner, self.d_state, self.d_state], dim=-1)
        x = x.reshape(b, length, self.nheads, self.headdim)
        return z, x, bmat.unsqueeze(2), cmat.unsqueeze(2), dt

    def _causal_conv(self, xbc: torch.Tensor) -> torch.Tensor:
        """The depthwise causal conv1d over tokens (B, L, C) -> (B, L, C): pad d_conv-1 on both
        sides, keep the first L outputs."""
        length = xbc.shape[1]
        channels_first = xbc.transpose(1, 2)
        conv = self.conv1d
        if torch.is_grad_enabled() and (xbc.requires_grad or conv.weight.requires_grad):
            out = conv(channels_first)
        else:
            # without autograd the same convolution as a 2D one of height 1: PyTorch's CPU depthwise
            # 1D path is far slower than oneDNN's 2D one (81,920 tokens x 96 channels: 143 vs 5.8 ms
            # forward, 2026-12-16); its backward is no faster, so training keeps conv1d
            out = F.conv2d(channels_first.unsqueeze(2), conv.weight.unsqueeze(2), conv.bias,
                           padding=(0, conv.padding[0]), groups=conv.groups).squeeze(2)
        return out[..., :length].transpose(1, 2)

    def _mix(self, x_other: torch.Tensor, b_other: torch.Tensor, c_own: torch.Tensor, dt_own: torch.Tensor,
             z_own: torch.Tensor) -> torch.Tensor:
        a = -torch.exp(self.A_log.to(x_other.dtype))
        y = ssd(x_other, dt_own, a, b_other, c_own, chunk_size=self.chunk_size, D=self.D, dt_bias=self.dt_bias,
                dt_softplus=True)
        y = y.reshape(y.shape[0], y.shape[1], self.d_inner)
        return self.out_proj(self.norm(y, z_own))

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if left.shape != right.shape:
            raise ValueError(f"cross block: left tokens {tuple(left.shape)} and right {tuple(right.shape)} differ")
        z_l, x_l, b_l, c_l, dt_l = self._project(left, use_conv=True)
        z_r, x_r, b_r, c_r, dt_r = self._project(right, use_conv=not self.right_view_skips_conv)
        out_l = self._mix(x_r, b_r, c_l, dt_l, z_l)
        out_r = self._mix(x_l, b_l, c_r, dt_r, z_r)
        return out_l, out_r


class CrossAttentionBranch(nn.Module):
    """Cross block on a token map, then fusion with the self-attention features.

    ``patch_size > 0``: tokens come from a Conv(3 -> d_model, k=p, s=p) of the image (paper);
    ``patch_size == 0``: tokens are the fused backbone features themselves (2026 code, where
    d_model equals the feature width). Output: ReLU(Conv3x3(cat[attn, features])) [+ BatchNorm].
    """

    def __init__(self, feature_channels: int, d_model: int, patch_size: int, batchnorm: bool, **mamba_kw) -> None:
        super().__init__()
        if patch_size == 0 and d_model != feature_channels:
            raise ValueError(f"cross branch on features needs d_model == feature channels "
                             f"({d_model} != {feature_channels})")
        self.patch_embed = nn.Conv2d(3, d_model, patch_size, stride=patch_size) if patch_size > 0 else None
        self.mamba = CrossMamba2(d_model, **mamba_kw)
        self.fuse = nn.Conv2d(d_model + feature_channels, feature_channels, kernel_size=3, padding=1)
        self.bn = nn.BatchNorm2d(feature_channels) if batchnorm else None

    def tokens(self, image: torch.Tensor | None, features: torch.Tensor) -> torch.Tensor:
        """Channel-last token map (B, h, w, d_model) for one view (or both, batched)."""
        if self.patch_embed is None:
            return features
        assert image is not None
        return self.patch_embed(image).permute(0, 2, 3, 1)

    def attend(self, tok_left: torch.Tensor, tok_right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, h, w, d) token maps -> the Mamba block outputs, channel-last (B, h, w, d)."""
        b, h, w, d = tok_left.shape
        out_l, out_r = self.mamba(tok_left.reshape(b, h * w, d), tok_right.reshape(b, h * w, d))
        return out_l.view(b, h, w, d), out_r.view(b, h, w, d)

    def fuse_view(self, attn: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """attn, features channel-last -> fused features (B, C, h, w); call once per view (BatchNorm)."""
        x = torch.cat([attn, features], dim=-1).permute(0, 3, 1, 2)
        x = F.relu(self.fuse(x))
        return self.bn(x) if self.bn is not None else x
