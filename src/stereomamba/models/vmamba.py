"""VMamba backbone: patch embedding, VSS blocks with SS2D (2-D selective scan), downsampling.

Channel-last (B, H, W, C) tensors throughout, as in the authors' code, so LayerNorm runs over
the last dimension. Parameter shapes follow the authors' state dict exactly (for example the
per-direction projections are stored stacked), which keeps the converter a pure renaming.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..ops import cross_merge, cross_scan, selective_scan

NUM_DIRECTIONS = 4


class DropPath(nn.Module):
    """Stochastic depth: zero a whole residual branch per sample with probability ``rate``.

    Kept samples are scaled by 1/(1-rate) so the expected value is unchanged; identity in eval.
    """

    def __init__(self, rate: float = 0.0) -> None:
        super().__init__()
        if not 0.0 <= rate < 1.0:
            raise ValueError(f"drop-path rate must be in [0, 1), got {rate}")
        self.rate = rate

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.rate == 0.0 or not self.training:
            return x
        keep = 1.0 - self.rate
        mask = x.new_empty((x.shape[0],) + (1,) * (x.ndim - 1)).bernoulli_(keep)
        return x * mask / keep

    def extra_repr(self) -> str:
        return f"rate={self.rate}"


def inverse_softplus(x: torch.Tensor) -> torch.Tensor:
    return x + torch.log(-torch.expm1(-x))


def init_dt_bias(shape: Sequence[int], dt_min: float = 1e-3, dt_max: float = 0.1, floor: float = 1e-4) -> torch.Tensor:
    """Bias whose softplus is a step size drawn log-uniformly in [dt_min, dt_max] (Mamba's init)."""
    u = torch.rand(*shape)
    dt = torch.exp(u * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min)).clamp(min=floor)
    return inverse_softplus(dt)


class SS2D(nn.Module):
    """2-D selective scan over four directions (VMamba's SS2D, ``forward_corev2`` semantics).

    The stacked parameters hold one block per direction k in the cross-scan order
    [row-major, column-major, row-major reversed, column-major reversed]:
    ``x_proj_weight`` rows ``k*(R+2N) : (k+1)*(R+2N)`` give (dt_raw, B, C) of direction k,
    ``dt_proj_weight`` rows ``k*d_inner : (k+1)*d_inner`` lift dt_raw back to d_inner channels.
    """

    def __init__(self, dim: int, d_state: int = 16, ssm_ratio: float = 2.0, dt_rank: int | None = None) -> None:
        super().__init__()
        self.dim = dim
        self.d_inner = int(ssm_ratio * dim)
        self.d_state = d_state
        self.dt_rank = dt_rank if dt_rank is not None else math.ceil(dim / 16)
        k, d, n, r = NUM_DIRECTIONS, self.d_inner, d_state, self.dt_rank
        self.in_proj = nn.Linear(dim, 2 * d, bias=False)
        self.dwconv = nn.Conv2d(d, d, kernel_size=3, padding=1, groups=d, bias=True)
        self.x_proj_weight = nn.Parameter(torch.empty(k * (r + 2 * n), d))
        self.dt_proj_weight = nn.Parameter(torch.empty(k * d, r))
        self.dt_bias = nn.Parameter(torch.empty(k, d))
        self.A_log = nn.Parameter(torch.empty(k * d, n))
        self.D = nn.Parameter(torch.empty(k * d))
        self.out_norm = nn.LayerNorm(d)
        self.out_proj = nn.Linear(d, dim, bias=False)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        k, d, n, r = NUM_DIRECTIONS, self.d_inner, self.d_state, self.dt_rank
        for lin in (self.in_proj, self.out_proj):
            nn.init.trunc_normal_(lin.weight, std=0.02)
        nn.init.trunc_normal_(self.x_proj_weight, std=0.02)
        # Mamba's dt projection init keeps the initial step sizes near the dt_bias values
        bound = r**-0.5
        nn.init.uniform_(self.dt_proj_weight, -bound, bound)
        with torch.no_grad():
            self.dt_bias.copy_(init_dt_bias((k, d)))
            self.A_log.copy_(torch.log(torch.arange(1, n + 1, dtype=torch.float32)).repeat(k * d, 1))
            self.D.fill_(1.0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, H, W, C) -> (B, H, W, C)."""
        b, h, w, _ = x.shape
        x, z = self.in_proj(x).chunk(2, dim=-1)
        z = F.silu(z)
        x = F.silu(self.dwconv(x.permute(0, 3, 1, 2).contiguous()))
        y = self._scan(x).view(b, h, w, self.d_inner)
        return self.out_proj(y * z)

    def _scan(self, x: torch.Tensor) -> torch.Tensor:
        """(B, d_inner, H, W) -> normalised (B, H*W, d_inner); the scan itself runs in float32."""
        b, d, h, w = x.shape
        k, n, r = NUM_DIRECTIONS, self.d_state, self.dt_rank
        length = h * w
        # the authors force float32 here whatever the input dtype; float64 stays float64
        dtype = torch.promote_types(x.dtype, torch.float32)
        xs = cross_scan(x.to(dtype))  # (B, K, d, L)
        x_proj = self.x_proj_weight.to(dtype).view(k, r + 2 * n, d)
        dt_proj = self.dt_proj_weight.to(dtype).view(k, d, r)
        a = -torch.exp(self.A_log.to(dtype)).view(k, d, n)
        skip = self.D.to(dtype).view(k, d)
        bias = self.dt_bias.to(dtype)
        if torch.is_grad_enabled():
            # training: one scan call over all four directions (fewest ops for autograd)
            dt_raw, bs, cs = torch.split(torch.einsum("bkdl,kcd->bkcl", xs, x_proj), [r, n, n], dim=2)
            dts = torch.einsum("bkrl,kdr->bkdl", dt_raw, dt_proj)
            ys = selective_scan(xs.reshape(b, k * d, length), dts.reshape(b, k * d, length), a.reshape(k * d, n),
                                bs.contiguous(), cs.contiguous(),  # (B, K, N, L): one B/C group per direction
                                D=skip.reshape(-1), delta_bias=bias.reshape(-1), delta_softplus=True)
        else:
            # inference: one direction at a time, so the scan's temporaries exist for a quarter of
            # the channels only (the directions are independent: same result)
            ys = torch.empty_like(xs)
            for i in range(k):
                dt_raw, bs, cs = torch.split(torch.einsum("bdl,cd->bcl", xs[:, i], x_proj[i]), [r, n, n], dim=1)
                dts = torch.einsum("brl,dr->bdl", dt_raw, dt_proj[i])
                ys[:, i] = selective_scan(xs[:, i], dts, a[i], bs.contiguous(), cs.contiguous(), D=skip[i],
                                          delta_bias=bias[i], delta_softplus=True)
                del dt_raw, bs, cs, dts
        y = cross_merge(ys.view(b, k, d, h, w))  # (B, d, L)
        del xs, ys
        return self.out_norm(y.transpose(1, 2).to(x.dtype))


class MLP(nn.Module):
    """Linear -> GELU -> Linear -> GELU; the trailing GELU is part of the authors' model."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.gelu(self.fc2(F.gelu(self.fc1(x))))


class VSSBlock(nn.Module):
    """Pre-norm residual block: x + DropPath(SS2D(LN(x))), then x + DropPath(MLP(LN(x)))."""

    def __init__(self, dim: int, d_state: int, ssm_ratio: float, mlp_ratio: float, drop_path: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.ss2d = SS2D(dim, d_state=d_state, ssm_ratio=ssm_ratio)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = MLP(dim, int(dim * mlp_ratio))
        self.drop_path = DropPath(drop_path)
        for lin in (self.mlp.fc1, self.mlp.fc2):
            nn.init.trunc_normal_(lin.weight, std=0.02)
            nn.init.zeros_(lin.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.drop_path(self.ss2d(self.norm1(x)))
        return x + self.drop_path(self.mlp(self.norm2(x)))


class PatchEmbed(nn.Module):
    """Conv(k=p, stride=p) then LayerNorm over channels; returns channel-last."""

    def __init__(self, in_channels: int, dim: int, patch_size: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(in_channels, dim, kernel_size=patch_size, stride=patch_size)
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(self.proj(x).permute(0, 2, 3, 1))


class Downsample(nn.Module):
    """Channel-last Conv2d(C -> C', k2, s2) + LayerNorm(C')."""

    def __init__(self, dim: int, out_dim: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(dim, out_dim, kernel_size=2, stride=2)
        self.norm = nn.LayerNorm(out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(self.conv(x.permute(0, 3, 1, 2)).permute(0, 2, 3, 1))


class Stage(nn.Module):
    def __init__(self, blocks: list[VSSBlock], downsample: Downsample | None) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(blocks)
        self.downsample = downsample if downsample is not None else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for block in self.blocks:
            x = block(x)
        return self.downsample(x)


class VMambaBackbone(nn.Module):
    """Patch embedding + ``len(depths)`` stages; every stage but the last ends in a 2x downsample.

    ``forward`` returns each stage's output *after* its downsample (channel-last), as the
    authors' code hands them on: stage i gives ``dims[i+1]`` channels at stride 4*2^(i+1),
    the last stage ``dims[-1]`` channels at the same stride as its input.
    """

    def __init__(self, depths: Sequence[int], dims: Sequence[int], patch_size: int = 4, d_state: int = 16,
                 ssm_ratio: float = 2.0, mlp_ratio: float = 4.0, drop_path_rate: float = 0.0) -> None:
        super().__init__()
        if len(depths) != len(dims) or not depths:
            raise ValueError(f"depths {tuple(depths)} and dims {tuple(dims)} must be non-empty and of equal length")
        self.dims = tuple(dims)
        self.patch_size = patch_size
        self.patch_embed = PatchEmbed(3, dims[0], patch_size)
        total = sum(depths)
        # stochastic depth rises linearly from 0 to drop_path_rate over all blocks
        rates = [drop_path_rate * i / max(total - 1, 1) for i in range(total)]
        stages = []
        for i, (depth, dim) in enumerate(zip(depths, dims)):
            start = sum(depths[:i])
            blocks = [VSSBlock(dim, d_state, ssm_ratio, mlp_ratio, rates[start + j]) for j in range(depth)]
            down = Downsample(dim, dims[i + 1]) if i + 1 < len(dims) else None
            stages.append(Stage(blocks, down))
        self.stages = nn.ModuleList(stages)

    @property
    def out_channels(self) -> tuple[int, ...]:
        return tuple(self.dims[1:]) + (self.dims[-1],)

    @property
    def stride(self) -> int:
        return self.patch_size * 2 ** (len(self.dims) - 1)

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        x = self.patch_embed(image)
        features = []
        for stage in self.stages:
            x = stage(x)
            features.append(x)
        return features
