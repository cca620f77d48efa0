"""Cost volumes, the GwcNet 3D aggregation head and soft-argmin disparity regression.

Shared by StereoMamba (group-wise volume only) and GwcNet (-g: group-wise, -gc: group-wise +
concatenation). Submodule names follow the official ``disparity_head`` / GwcNet keys (``dres0``,
``dres1``, ``dres2``.., ``classif0``..) so converting official weights is a prefix rename.

Regression: each classifier gives logits of shape (B, 1, D/4, H/4, W/4); they are upsampled
trilinearly (align_corners=False) to (max_disp, H, W), soft-maxed over disparity and reduced to
``sum_k k * p_k``. This is done in row tiles with the separable form of the interpolation, so
in eval mode the full max_disp x H x W volume never exists at once (at 1024x1280 it would be
1 GB in float32 per image). On CPU the width and disparity axes, the softmax and the expectation
are one fused C++ kernel that recomputes the columns and levels instead of storing them, in
training as well.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

# Largest number of upsampled volume elements one eval tile may hold (16 MiB in float32).
DEFAULT_TILE_ELEMENTS = 1 << 22


# ---------------------------------------------------------------------------------------------
# cost volumes


def _check_feature_pair(left: torch.Tensor, right: torch.Tensor, levels: int, what: str) -> None:
    if left.ndim != 4 or right.ndim != 4:
        raise ValueError(f"{what}: features must be B x C x H x W, got left {tuple(left.shape)} "
                         f"and right {tuple(right.shape)}")
    if left.shape != right.shape:
        raise ValueError(f"{what}: left {tuple(left.shape)} and right {tuple(right.shape)} features differ in shape")
    if left.dtype != right.dtype or left.device != right.device:
        raise ValueError(f"{what}: left ({left.dtype}, {left.device}) and right ({right.dtype}, {right.device}) "
                         "features differ in dtype or device")
    if isinstance(levels, bool) or not isinstance(levels, int) or levels < 1:
        raise ValueError(f"{what}: levels must be a positive integer, got {levels!r}")


def build_gwc_volume(left: torch.Tensor, right: torch.Tensor, levels: int, num_groups: int) -> torch.Tensor:
    """Group-wise correlation volume (B, G, levels, H, W).

    ``V[b, g, d, y, x]`` is the mean over the channels of group ``g`` of
    ``left[b, :, y, x] * right[b, :, y, x - d]``, and 0 where ``x < d``.
    On CPU (float32/64, C++ kernel built) one fused kernel that returns the volume
    channels-last-3d, the 3D head's layout: the tiny model's volume (16 levels, 64x128, 64
    channels) takes 12-14 instead of 147-188 ms forward + backward (2026-12-16). Elsewhere a loop over disparities,
    faster and far lighter than one broadcast product.
    """
    _check_feature_pair(left, right, levels, "build_gwc_volume")
    b, c, h, w = left.shape
    if isinstance(num_groups, bool) or not isinstance(num_groups, int) or num_groups < 1 or c % num_groups:
        raise ValueError(f"build_gwc_volume: {c} feature channels cannot be split into {num_groups!r} groups")
    if _cpp_kernels_usable(left):
        return _GwcVolumeCpp.apply(left, right, levels, num_groups)
    return _gwc_volume_torch(left, right, levels, num_groups)


def _gwc_volume_torch(left: torch.Tensor, right: torch.Tensor, levels: int, num_groups: int) -> torch.Tensor:
    b, c, h, w = left.shape
    per_group = c // num_groups
    volume = left.new_zeros((b, num_groups, levels, h, w))
    for d in range(min(levels, w)):
        product = left[..., d:] * right[..., : w - d]
        volume[:, :, d, :, d:] = product.view(b, num_groups, per_group, h, w - d).mean(dim=2)
    return volume


class _GwcVolumeCpp(torch.autograd.Function):
    """:func:`build_gwc_volume` by the C++ kernel: channels-last features in, a channels-last-3d
    volume out; the backward returns channels-last feature gradients."""

    @staticmethod
    def forward(ctx, left: torch.Tensor, right: torch.Tensor, levels: int, num_groups: int) -> torch.Tensor:  # type: ignore[override]
        from stereomamba.ops.cpp_kernel import gwc_volume_cpp

        left_last = left.permute(0, 2, 3, 1).contiguous()  # a view when the features are channels-last
        right_last = right.permute(0, 2, 3, 1).contiguous()
        if ctx.needs_input_grad[0] or ctx.needs_input_grad[1]:
            ctx.save_for_backward(left_last, right_last)
        return gwc_volume_cpp(left_last, right_last, levels, num_groups).permute(0, 4, 1, 2, 3)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor):  # type: ignore[override]
        from stereomamba.ops.cpp_kernel import gwc_volume_grad_cpp

        left_last, right_last = ctx.saved_tensors
        grad_left, grad_right = gwc_volume_grad_cpp(grad.permute(0, 2, 3, 4, 1), left_last, right_last)
        return grad_left.permute(0, 3, 1, 2), grad_right.permute(0, 3, 1, 2), None, None


def build_concat_volume(left: torch.Tensor, right: torch.Tensor, levels: int) -> torch.Tensor:
    """Concatenation volume (B, 2C, levels, H, W): ``[left(x), right(x - d)]``, 0 where ``x < d``."""
    _check_feature_pair(left, right, levels, "build_concat_volume")
    b, c, h, w = left.shape
    volume = left.new_zeros((b, 2 * c, levels, h, w))
    for d in range(min(levels, w)):
        volume[:, :c, d, :, d:] = left[..., d:]
        volume[:, c:, d, :, d:] = right[..., : w - d]
    return volume


# ---------------------------------------------------------------------------------------------
# 3D convolutions that avoid PyTorch's slow CPU paths
#
# Measured on the tiny model's volumes (2 threads, Xeon 2.0 GHz, 2026-12-16), all layouts
# channels-last-3d (oneDNN's backward is several times slower on contiguous tensors):
# - PyTorch sends a float32 batch-1 3D convolution with N*C*D*H <= 20480 to slow_conv3d, 3-4x slower
#   than oneDNN. Such a call runs *folded*: one 2D convolution over the depth slices, the kd depth
#   taps stacked as channels (kd*C of them, channels-last) and the depth folded into the batch;
#   transposed convolutions the same way, one 2D transposed convolution per depth phase. E.g.
#   forward+backward 8->8 at 16x64x128 40 ms folded vs 46 ms oneDNN on a zero-padded batch of two,
#   16->16 at 8x32x64 11 vs 17 ms.
# - Elsewhere (batch > 1, large volumes) oneDNN 3D is faster than the fold (8->8, batch 2: 46 vs
#   69 ms) and runs natively.
# - 1x1x1 convolutions always run folded: a matrix product on the channels-last view, no copy,
#   where the native path returns a contiguous tensor.
# - A slow-path convolution with one output channel (the classifiers) runs as one 2D convolution
#   with the output depth slices as channels (conv3d_one_output_as_conv2d).
_NATIVE_CONV3D_MAX_ELEMENTS = 20480


def _is_graph_capture() -> bool:
    # an exported or compiled graph must not carry the CPU workarounds (nor guard on the batch)
    return torch.jit.is_tracing() or torch.jit.is_scripting() or torch.compiler.is_compiling()


def _native_would_be_slow(x: torch.Tensor) -> bool:
    """True for a batch-1 CPU float32 input that PyTorch would give to slow_conv3d."""
    if x.device.type != "cpu" or x.dtype != torch.float32 or x.ndim != 5 or x.shape[0] != 1:
        return False
    return x.shape[1] * x.shape[2] * x.shape[3] <= _NATIVE_CONV3D_MAX_ELEMENTS


def _foldable(conv: nn.Conv3d | nn.ConvTranspose3d, x: torch.Tensor) -> bool:
    if _is_graph_capture() or x.device.type != "cpu" or x.dtype != torch.float32 or x.ndim != 5:
        return False
    return (conv.groups == 1 and conv.padding_mode == "zeros" and not isinstance(conv.padding, str)
            and tuple(conv.dilation) == (1, 1, 1))


def to_channels_last_on_cpu(volume: torch.Tensor) -> torch.Tensor:
    """The 3D head's input in the layout its CPU kernels are fast on (unchanged elsewhere)."""
    if _is_graph_capture() or volume.device.type != "cpu" or volume.ndim != 5:
        return volume
    return volume.contiguous(memory_format=torch.channels_last_3d)


def _tap_ranges(d: int, n: int, offsets: Sequence[int], step: int) -> list[tuple[int, int, int]]:
    """Per tap ``t``: the output slices ``[j_lo, j_hi)`` whose input slice ``j*step + offsets[t]``
    lies inside the ``d`` slices, and the first such input slice."""
    ranges = []
    for offset in offsets:
        j_lo = min(n, max(0, -(offset // step)))  # ceil(-offset / step), clamped
        j_hi = max(j_lo, min(n, (d - 1 - offset) // step + 1))
        ranges.append((j_lo, j_hi, j_lo * step + offset))
    return ranges


def _depth_taps_torch(source: torch.Tensor, offsets: Sequence[int], step: int, n: int) -> torch.Tensor:
    b, d, p, c = source.shape
    taps = source.new_empty((b, n, p, len(offsets), c))
    for t, (j_lo, j_hi, i_lo) in enumerate(_tap_ranges(d, n, offsets, step)):
        taps[:, :j_lo, :, t].zero_()
        taps[:, j_hi:, :, t].zero_()
        if j_hi > j_lo:
            taps[:, j_lo:j_hi, :, t] = source[:, i_lo: i_lo + step * (j_hi - j_lo - 1) + 1: step]
    return taps


def _depth_taps_grad_torch(grad: torch.Tensor, offsets: Sequence[int], step: int, d: int) -> torch.Tensor:
    b, n, p, _, c = grad.shape
    grad_source = grad.new_zeros((b, d, p, c))
    for t, (j_lo, j_hi, i_lo) in enumerate(_tap_ranges(d, n, offsets, step)):
        if j_hi > j_lo:
            grad_source[:, i_lo: i_lo + step * (j_hi - j_lo - 1) + 1: step].add_(grad[:, j_lo:j_hi, :, t])
    return grad_source


def _cpp_kernels_usable(t: torch.Tensor) -> bool:
    """Our C++ head kernels (tap gather, batch norm, soft-argmin) take CPU float32/float64 tensors
    outside graph capture, once built."""
    if _is_graph_capture() or t.device.type != "cpu" or t.dtype not in (torch.float32, torch.float64):
        return False
    from stereomamba.ops import cpp_kernel

    return cpp_kernel.status()[0]


class _DepthTaps(torch.autograd.Function):
    """(B, C, D, H, W) -> (B, n, H*W, T, C): output slice ``j``, tap ``t`` is input slice
    ``j*step + offsets[t]`` (zeros outside the volume), channels last, a pixel's T*C values
    contiguous. The C++ gather where built (PyTorch's strided copies of 8-float runs are ~5x
    slower), strided copies otherwise; the backward sums each tap back into its slice."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, offsets: tuple[int, ...], step: int, n: int) -> torch.Tensor:  # type: ignore[override]
        b, c, d, h, w = x.shape
        source = x.permute(0, 2, 3, 4, 1).reshape(b, d, h * w, c)  # a view when x is channels-last-3d
        ctx.geometry = (offsets, step, tuple(x.shape))
        ctx.use_cpp = _cpp_kernels_usable(x)
        if ctx.use_cpp:
            from stereomamba.ops.cpp_kernel import depth_taps_cpp

            return depth_taps_cpp(source, list(offsets), step, n)
        return _depth_taps_torch(source, offsets, step, n)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor):  # type: ignore[override]
        offsets, step, (b, c, d, h, w) = ctx.geometry
        if ctx.use_cpp:
            from stereomamba.ops.cpp_kernel import depth_taps_grad_cpp

            grad_source = depth_taps_grad_cpp(grad, list(offsets), step, d)
        else:
            grad_source = _depth_taps_grad_torch(grad, offsets, step, d)
        return grad_source.view(b, d, h, w, c).permute(0, 4, 1, 2, 3), None, None, None


def depth_taps(x: torch.Tensor, offsets: Sequence[int], step: int, n: int) -> torch.Tensor:
    """Channels-last 2D planes (B*n, T*C, H, W) of the depth taps of ``x`` (B, C, D, H, W), tap-major."""
    b, c, _, h, w = x.shape
    if tuple(offsets) == (0,) and step == 1 and n == x.shape[2] and x.is_contiguous(memory_format=torch.channels_last_3d):
        taps = x.permute(0, 2, 3, 4, 1)  # a 1-tap unit-stride gather is the input itself
    else:
        taps = _DepthTaps.apply(x, tuple(int(o) for o in offsets), int(step), int(n))
    return taps.reshape(b * n, h, w, len(offsets) * c).permute(0, 3, 1, 2)


def _planes_to_volume(y: torch.Tensor, b: int) -> torch.Tensor:
    """(B*n, O, H, W) channels-last planes -> (B, O, n, H, W), a channels-last-3d view."""
    return y.view(b, -1, y.shape[1], y.shape[2], y.shape[3]).transpose(1, 2)


def _slot_planes_to_volume(y: torch.Tensor, g: int, b: int) -> torch.Tensor:
    """(B*n, G*O, H, W) channels-last slot planes (:func:`conv3d_slot_planes`) -> the (B, O, n*G, H, W)
    volume, channels-last-3d (one copy that moves the G slices out of the channels)."""
    h, w = y.shape[2:]
    o, n = y.shape[1] // g, y.shape[0] // b
    slices = y.permute(0, 2, 3, 1).reshape(b, n, h, w, g, o)
    return slices.permute(0, 1, 4, 2, 3, 5).reshape(b, n * g, h, w, o).permute(0, 4, 1, 2, 3)


def conv3d_as_conv2d(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None,
                     stride: Sequence[int], padding: Sequence[int], slices_per_plane: int = 1) -> torch.Tensor:
    """``F.conv3d`` (groups 1, dilation 1, zero padding) computed as one ``F.conv2d``.

    Output depth slice ``o`` reads input slices ``o*sd - pd + k`` for the kd taps ``k``; those
    slices are stacked along channels (tap-major, matching ``weight`` permuted to (O, kd, C, kh, kw))
    and the depth is folded into the batch. With ``slices_per_plane`` G > 1, each 2D sample
    computes G consecutive output slices at once: it stacks the (G-1)*sd + kd input slices they
    read, and a banded weight (zeros where a slice is not read) gives G*O output channels. That
    multiplies some zeros, but oneDNN vectorises over output channels, and 8 of them fill half
    an AVX-512 register: for the tiny model's 8 -> 8 convolutions G = 2 takes 35.6 instead of
    43.9 ms forward + backward (2026-12-16). The output depth must be a multiple of G.

    The result is a channels-last-3d view of the 2D output (G = 1: no copy back to the
    contiguous layout; G > 1: one copy that moves the G slices out of the channels).
    """
    b, c, d, h, w = x.shape
    out_channels, _, kd, kh, kw = weight.shape
    sd, pd, g = int(stride[0]), int(padding[0]), int(slices_per_plane)
    d_out = (d + 2 * pd - kd) // sd + 1
    if d_out < 1:
        raise ValueError(f"conv3d_as_conv2d: depth {d} is too small for kernel depth {kd} with padding {pd}")
    if g < 1 or d_out % g:
        raise ValueError(f"conv3d_as_conv2d: output depth {d_out} is not a multiple of slices_per_plane {g}")
    y = conv3d_slot_planes(x, weight, bias, stride, padding, g)
    return _planes_to_volume(y, b) if g == 1 else _slot_planes_to_volume(y, g, b)


def conv3d_slot_planes(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, stride: Sequence[int],
                       padding: Sequence[int], slices_per_plane: int) -> torch.Tensor:
    """The 2D convolution of :func:`conv3d_as_conv2d` before its output is moved back to depth
    slices: (B * D_out / G, G * O, H', W') channels-last, output slice ``j*G + s`` of batch ``b``
    in sample ``b * D_out / G + j``, channels ``s*O .. s*O + O - 1``. Arguments already checked."""
    b, c, d, h, w = x.shape
    out_channels, _, kd, kh, kw = weight.shape
    sd, pd, g = int(stride[0]), int(padding[0]), int(slices_per_plane)
    d_out = (d + 2 * pd - kd) // sd + 1
    taps = (g - 1) * sd + kd
    planes = depth_taps(x, [k - pd for k in range(taps)], g * sd, d_out // g)
    planar_weight = weight.permute(0, 2, 1, 3, 4)  # (O, kd, C, kh, kw)
    if g > 1:
        band = weight.new_zeros((g, out_channels, taps, c, kh, kw))
        for slot in range(g):
            band[slot, :, slot * sd: slot * sd + kd] = planar_weight
        planar_weight, bias = band, None if bias is None else bias.repeat(g)
    return F.conv2d(planes, planar_weight.reshape(g * out_channels, taps * c, kh, kw), bias,
                    stride=tuple(stride[1:]), padding=tuple(padding[1:]))


def folded_slices_per_plane(out_channels: int, d_out: int, depth_stride: int) -> int:
    """G for :func:`conv3d_as_conv2d`: enough output slices per 2D sample to give it 16 output
    channels (one AVX-512 register of float32), when that divides the output depth; else 1.
    Depth stride 1 only: at stride 2 the slices share fewer taps and G = 2 gained nothing
    (8 -> 8 channels at 16 x 64 x 128: 10.6 vs 10.3 ms; stride 1: 35.6 vs 43.9 ms; 4 -> 4 with
    G = 4: 15.7 vs 19.7 ms, 2026-12-16). 1-channel convolutions take the band route instead."""
    if depth_stride != 1 or out_channels < 2 or out_channels >= 16 or 16 % out_channels:
        return 1
    g = 16 // out_channels
    return g if d_out % g == 0 else 1


def conv3d_one_output_as_conv2d(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None,
                                stride: Sequence[int], padding: Sequence[int]) -> torch.Tensor:
    """A batch-1, one-output-channel ``F.conv3d`` with depth stride 1 as one ``F.conv2d`` whose
    output channels are the output depth slices.

    The (zero-padded) depth slices become (D + 2p)·C input channels and a banded weight maps them
    to the D_out slices, slice o reading slices o..o+kd-1. That multiplies zeros (the band is kd
    of D + 2p slices wide) but gives oneDNN D_out output channels to vectorise over instead of
    one: the tiny model's classifiers (8 -> 1 channel, 16 x 64 x 128) take 18 instead of 34 ms
    forward+backward (2026-12-16).
    """
    _, c, d, h, w = x.shape
    _, _, kd, kh, kw = weight.shape
    pd = int(padding[0])
    d_out = d + 2 * pd - kd + 1
    if x.shape[0] != 1 or weight.shape[0] != 1 or int(stride[0]) != 1 or d_out < 1:
        raise ValueError(f"conv3d_one_output_as_conv2d: needs batch 1, one output channel, depth stride 1 and "
                         f"depth {d} >= kernel depth {kd} - 2 * padding {pd}; got input {tuple(x.shape)}, "
                         f"weight {tuple(weight.shape)}, stride {tuple(stride)}")
    slices = F.pad(x.permute(0, 3, 4, 2, 1), (0, 0, pd, pd))  # (1, H, W, D + 2p, C)
    planes = slices.reshape(1, h, w, (d + 2 * pd) * c).permute(0, 3, 1, 2)  # channels-last
    band = weight.new_zeros((d_out, d + 2 * pd, c, kh, kw))
    rows = torch.arange(d_out, device=x.device)
    for k in range(kd):
        band[rows, rows + k] = weight[0, :, k].expand(d_out, c, kh, kw)
    y = F.conv2d(planes, band.view(d_out, (d + 2 * pd) * c, kh, kw), None if bias is None else bias.expand(d_out),
                 stride=tuple(stride[1:]), padding=tuple(padding[1:]))
    return y.unsqueeze(1)  # (1, 1, D_out, H', W')


def transposed_depth_phases(depth: int, kernel: int, stride: int, padding: int,
                            output_padding: int) -> list[list[tuple[int, int]]] | None:
    """For a transposed convolution along depth: per output phase ``r`` (slices ``o = stride*j + r``),
    the (tap ``k``, input offset) pairs with ``o = i*stride - padding + k`` at ``i = j + offset``.
    None when the output depth is not a multiple of the stride or a phase has no tap."""
    d_out = (depth - 1) * stride - 2 * padding + kernel + output_padding
    if d_out < stride or d_out % stride:
        return None
    phases = [[(k, (r + padding - k) // stride) for k in range(kernel) if (r + padding - k) % stride == 0]
              for r in range(stride)]
    return phases if all(phases) else None


def conv_transpose3d_as_conv2d(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None,
                               stride: Sequence[int], padding: Sequence[int],
                               output_padding: Sequence[int]) -> torch.Tensor:
    """``F.conv_transpose3d`` (groups 1, dilation 1) as one ``F.conv_transpose2d`` per depth phase.

    Output slices ``o = sd*j + r`` of phase ``r`` receive input slices ``j + offset`` through the
    taps ``k`` of that phase only; stacking those slices along channels (and the taps' weights along
    the input channels) makes each phase one 2D transposed convolution. The phases are interleaved
    along depth by one stack. Requires :func:`transposed_depth_phases` to be not None.
    """
    b, _, d, _, _ = x.shape
    sd, pd, opd = int(stride[0]), int(padding[0]), int(output_padding[0])
    phases = transposed_depth_phases(d, weight.shape[2], sd, pd, opd)
    if phases is None:
        raise ValueError(f"conv_transpose3d_as_conv2d: depth {d} with stride {sd}, padding {pd} and output "
                         f"padding {opd} has no whole phases")
    n = ((d - 1) * sd - 2 * pd + weight.shape[2] + opd) // sd
    outputs = []
    for phase in phases:
        planes = depth_taps(x, [offset for _, offset in phase], 1, n)
        phase_weight = torch.cat([weight[:, :, k] for k, _ in phase], dim=0)  # (T*C_in, C_out, kh, kw)
        y = F.conv_transpose2d(planes, phase_weight, bias, stride=tuple(stride[1:]), padding=tuple(padding[1:]),
                               output_padding=tuple(output_padding[1:]))
        outputs.append(y.permute(0, 2, 3, 1).reshape(b, n, *y.shape[2:], y.shape[1]))  # (B, n, H, W, O)
    volume = torch.stack(outputs, dim=2).flatten(1, 2)  # (B, n*sd, H, W, O), phases interleaved
    return volume.permute(0, 4, 1, 2, 3)


def conv3d_route(conv: nn.Conv3d, x: torch.Tensor) -> str:
    """How :class:`Conv3d` computes ``conv(x)``: ``"band"``, ``"fold"`` or ``"native"``."""
    if not _foldable(conv, x):
        return "native"
    if math.prod(conv.kernel_size) == 1:
        return "fold"
    if not _native_would_be_slow(x):
        return "native"
    return "band" if conv.out_channels == 1 and conv.stride[0] == 1 else "fold"


def conv_transpose3d_route(conv: nn.ConvTranspose3d, x: torch.Tensor, output_size: Sequence[int] | None = None) -> str:
    """How :class:`ConvTranspose3d` computes ``conv(x)``: ``"fold"``, ``"pad"`` or ``"native"``."""
    if output_size is not None or not _native_would_be_slow(x) or _is_graph_capture():
        return "native"
    if _foldable(conv, x) and transposed_depth_phases(x.shape[2], conv.kernel_size[0], conv.stride[0],
                                                      conv.padding[0], conv.output_padding[0]) is not None:  # type: ignore[index]
        return "fold"
    return "pad"  # a zero sample appended reaches oneDNN: exact, and faster than slow_conv3d


class Conv3d(nn.Conv3d):
    """``nn.Conv3d`` (same parameters and keys) that avoids PyTorch's slow CPU paths."""

    def _slices_per_plane(self, x: torch.Tensor) -> int:
        if math.prod(self.kernel_size) == 1:
            return 1  # a 1x1x1 fold is a plain pointwise conv: nothing to band
        d_out = (x.shape[2] + 2 * self.padding[0] - self.kernel_size[0]) // self.stride[0] + 1  # type: ignore[index]
        return folded_slices_per_plane(self.out_channels, d_out, self.stride[0])  # type: ignore[index]

    def slot_planes(self, x: torch.Tensor) -> tuple[torch.Tensor, int] | None:
        """``(conv3d_slot_planes(...), G)`` where ``conv(x)`` folds with G > 1 slices per plane, else
        None: for a consumer (:class:`ConvBN3d`) that moves the slots back to depth itself."""
        if conv3d_route(self, x) != "fold" or (g := self._slices_per_plane(x)) == 1:
            return None  # (G > 1 divides the output depth: folded_slices_per_plane)
        return conv3d_slot_planes(x, self.weight, self.bias, self.stride, self.padding, g), g  # type: ignore[arg-type]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        route = conv3d_route(self, x)
        if route == "fold":
            return conv3d_as_conv2d(x, self.weight, self.bias, self.stride, self.padding,  # type: ignore[arg-type]
                                    self._slices_per_plane(x))
        if route == "band":
            return conv3d_one_output_as_conv2d(x, self.weight, self.bias, self.stride, self.padding)  # type: ignore[arg-type]
        return super().forward(x)


class ConvTranspose3d(nn.ConvTranspose3d):
    """``nn.ConvTranspose3d`` (same parameters and keys) that avoids the slow batch-1 CPU path."""

    def forward(self, x: torch.Tensor, output_size: list[int] | None = None) -> torch.Tensor:
        route = conv_transpose3d_route(self, x, output_size)
        if route == "fold":
            return conv_transpose3d_as_conv2d(x, self.weight, self.bias, self.stride, self.padding,  # type: ignore[arg-type]
                                              self.output_padding)  # type: ignore[arg-type]
        if route == "pad":
            return super().forward(torch.cat([x, torch.zeros_like(x)]))[:1]
        return super().forward(x, output_size)


class _ChannelsLastBatchNorm(torch.autograd.Function):
    """Training batch norm through the C++ row kernel, optionally with the following ReLU.
    Returns (y, batch mean, biased batch variance); the statistics carry no gradient.

    ``slots`` 1: ``source`` is a channels-last-3d (B, C, D, H, W) input. ``slots`` G > 1: it is a
    folded convolution's (B * D / G, G * C, H, W) channels-last output (:func:`conv3d_slot_planes`),
    and y the (B, C, D, H, W) volume it stands for: the kernel reorders the rows as it normalises.
    """

    @staticmethod
    def forward(ctx, source: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float,  # type: ignore[override]
                slots: int, relu: bool, batch: int):
        from stereomamba.ops.cpp_kernel import batch_norm_rows_cpp

        c = weight.shape[0]
        if slots == 1:
            b, _, d, h, w = source.shape
            rows = source.permute(0, 2, 3, 4, 1).reshape(-1, c)  # a view of a channels-last-3d input
        else:
            b, h, w = batch, source.shape[2], source.shape[3]
            d = source.shape[0] // b * slots
            rows = source.permute(0, 2, 3, 1).reshape(-1, c)  # (plane, pixel, slot) rows: a view
        # written in place through a view, so the output itself is no view (in-place ops may follow)
        y = torch.empty((b, c, d, h, w), dtype=source.dtype, device=source.device,
                        memory_format=torch.channels_last_3d)
        mean, var, invstd = batch_norm_rows_cpp(rows, weight, bias, eps, y.permute(0, 2, 3, 4, 1).view(-1, c),
                                                slots, h * w, relu)
        ctx.save_for_backward(rows, mean, invstd, weight, bias)
        ctx.geometry = (tuple(source.shape), slots, h * w, relu)
        ctx.mark_non_differentiable(mean, var)
        return y, mean, var

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor, _grad_mean: torch.Tensor, _grad_var: torch.Tensor):  # type: ignore[override]
        from stereomamba.ops.cpp_kernel import batch_norm_rows_grad_cpp

        rows, mean, invstd, weight, bias = ctx.saved_tensors
        shape, slots, pixels, relu = ctx.geometry
        c = weight.shape[0]
        grad_rows = grad.permute(0, 2, 3, 4, 1).reshape(-1, c)
        grad_x, grad_weight, grad_bias = batch_norm_rows_grad_cpp(grad_rows, rows, mean, invstd, weight, bias,
                                                                  slots, pixels, relu)
        if slots == 1:
            grad_source = grad_x.view(shape[0], shape[2], shape[3], shape[4], c).permute(0, 4, 1, 2, 3)
        else:
            grad_source = grad_x.view(shape[0], shape[2], shape[3], shape[1]).permute(0, 3, 1, 2)
        return grad_source, grad_weight, grad_bias, None, None, None, None


class BatchNorm3d(nn.BatchNorm3d):
    """``nn.BatchNorm3d`` (same parameters, buffers and keys) with a fast CPU training path.

    PyTorch's CPU kernel is ~4x slower backward on channels-last-3d inputs with few channels (the
    tiny head's 8: 8.5 vs 1.8 ms at 8x16x64x128, 2026-12-16), and every folded convolution hands
    it channels-last. Batch statistics of such inputs (CPU float32/float64, outside graph capture,
    C++ kernel built) are computed by our row kernel, the running statistics updated exactly as
    ``nn.BatchNorm3d`` does; everything else is ``nn.BatchNorm3d`` itself.
    """

    def _is_channels_last_volume(self, x: torch.Tensor) -> bool:
        return x.ndim == 5 and x.shape[1] == self.num_features and x.is_contiguous(memory_format=torch.channels_last_3d)

    def _uses_row_kernel(self, x: torch.Tensor) -> bool:
        return self._is_channels_last_volume(x) and self._batch_statistics_kernel_applies(x)

    def _batch_statistics_kernel_applies(self, source: torch.Tensor) -> bool:
        """Batch statistics, a source of more than one value per channel (else nn.BatchNorm3d raises
        its own error), matching parameters, C++ kernel built; the caller checks the layout."""
        if not (self.training or (self.running_mean is None and self.running_var is None)):
            return False
        if source.numel() <= self.num_features:
            return False
        if self.affine and (self.weight.dtype != source.dtype or self.weight.device != source.device):
            return False
        return _cpp_kernels_usable(source)

    def forward(self, x: torch.Tensor, relu: bool = False) -> torch.Tensor:
        """``bn(x)``, or ``relu(bn(x))`` in one pass with ``relu`` where the row kernel runs."""
        if self._uses_row_kernel(x):
            return self._row_kernel(x, 1, relu, x.shape[0])
        if self._applies_running_statistics(x):
            return self._apply_running_statistics(x, relu)
        y = super().forward(x)
        return F.relu(y, inplace=True) if relu else y

    def _applies_running_statistics(self, x: torch.Tensor) -> bool:
        """Eval with running statistics, no autograd, channels-last-3d CPU input: the C++ row kernel
        applies the affine map (PyTorch's kernel is ~3x slower there, see csrc/batch_norm.cpp)."""
        if self.training or self.running_mean is None or self.running_var is None:
            return False
        if torch.is_grad_enabled() and (x.requires_grad or (self.affine and self.weight.requires_grad)):
            return False
        if not self._is_channels_last_volume(x):
            return False
        if self.running_mean.dtype != x.dtype or self.running_mean.device != x.device:
            return False
        return _cpp_kernels_usable(x)

    def _apply_running_statistics(self, x: torch.Tensor, relu: bool) -> torch.Tensor:
        from stereomamba.ops.cpp_kernel import batch_norm_rows_apply_cpp

        scale = torch.rsqrt(self.running_var + self.eps)
        if self.affine:
            scale = scale * self.weight
        shift = -self.running_mean * scale
        if self.affine:
            shift = shift + self.bias
        y = torch.empty_like(x, memory_format=torch.channels_last_3d)
        c = self.num_features
        batch_norm_rows_apply_cpp(x.permute(0, 2, 3, 4, 1).reshape(-1, c), scale, shift,
                                  y.permute(0, 2, 3, 4, 1).view(-1, c), relu)
        return y

    def forward_slot_planes(self, planes: torch.Tensor, slots: int, batch: int, relu: bool = False) -> torch.Tensor | None:
        """``(relu of) bn`` of the volume that :meth:`Conv3d.slot_planes` output stands for, the slots
        moved back to depth by the row kernel; None where that kernel does not apply."""
        if planes.shape[1] != slots * self.num_features or not planes.is_contiguous(memory_format=torch.channels_last):
            return None
        if not self._batch_statistics_kernel_applies(planes):
            return None
        return self._row_kernel(planes, slots, relu, batch)

    def _row_kernel(self, source: torch.Tensor, slots: int, relu: bool, batch: int) -> torch.Tensor:
        weight = self.weight if self.affine else source.new_ones(self.num_features)
        bias = self.bias if self.affine else source.new_zeros(self.num_features)
        y, mean, var = _ChannelsLastBatchNorm.apply(source, weight, bias, self.eps, slots, relu, batch)
        if self.training and self.track_running_stats:
            self._update_running_statistics(mean, var, source.numel() // self.num_features)
        return y

    @torch.no_grad()
    def _update_running_statistics(self, mean: torch.Tensor, var: torch.Tensor, count: int) -> None:
        self.num_batches_tracked.add_(1)
        factor = 1.0 / float(self.num_batches_tracked) if self.momentum is None else self.momentum
        self.running_mean.mul_(1 - factor).add_(mean, alpha=factor)
        self.running_var.mul_(1 - factor).add_(var * (count / (count - 1)), alpha=factor)  # unbiased, as PyTorch


# ---------------------------------------------------------------------------------------------
# building blocks (official nesting: Sequential(conv, bn) so keys read "<name>.0.weight")


class ConvBN3d(nn.Sequential):
    """``Sequential(Conv3d, BatchNorm3d)`` (the official nesting and keys) that, in training on CPU,
    lets the batch norm's row kernel take a G-slice folded convolution's output as it is (moving
    the slots back to depth as it normalises, so no copy forward or backward) and apply a
    following ReLU in the same pass (``forward(x, relu=True)``; see :class:`FusedSequential`)."""

    def forward(self, x: torch.Tensor, relu: bool = False) -> torch.Tensor:  # type: ignore[override]
        conv, bn = self[0], self[1]
        if bn.training:
            folded = conv.slot_planes(x)
            if folded is not None:
                y = bn.forward_slot_planes(folded[0], folded[1], x.shape[0], relu)
                if y is not None:
                    return y
                return bn(_slot_planes_to_volume(folded[0], folded[1], x.shape[0]), relu=relu)
        return bn(conv(x), relu=relu)


class FusedSequential(nn.Sequential):
    """``nn.Sequential`` (same keys, same printout) that runs each :class:`ConvBN3d` followed by an
    ``nn.ReLU`` as one ``ConvBN3d.forward(x, relu=True)``: the ReLU is then part of the batch
    norm's pass (no extra read and write of the volume, no mask pass backward). The ReLU
    module's own hooks do not run for such a pair."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        modules = list(self)
        i = 0
        while i < len(modules):
            module = modules[i]
            if isinstance(module, ConvBN3d) and i + 1 < len(modules) and isinstance(modules[i + 1], nn.ReLU):
                x = module(x, relu=True)
                i += 2
            else:
                x = module(x)
                i += 1
        return x


def convbn3d(in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1,
             padding: int = 1) -> ConvBN3d:
    return ConvBN3d(
        Conv3d(in_channels, out_channels, kernel_size, stride=stride, padding=padding, bias=False),
        BatchNorm3d(out_channels),
    )


def deconvbn3d(in_channels: int, out_channels: int) -> nn.Sequential:
    """Stride-2 transposed conv that exactly doubles each (even) size, + BN."""
    return nn.Sequential(
        ConvTranspose3d(in_channels, out_channels, 3, stride=2, padding=1, output_padding=1, bias=False),
        BatchNorm3d(out_channels),
    )


class Hourglass(nn.Module):
    """Encoder-decoder over (D, H, W) at 1/1, 1/2, 1/4 of the input size, with 1x1x1 skips."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        c = channels
        self.conv1 = FusedSequential(convbn3d(c, 2 * c, stride=2), nn.ReLU(inplace=True))
        self.conv2 = FusedSequential(convbn3d(2 * c, 2 * c), nn.ReLU(inplace=True))
        self.conv3 = FusedSequential(convbn3d(2 * c, 4 * c, stride=2), nn.ReLU(inplace=True))
        self.conv4 = FusedSequential(convbn3d(4 * c, 4 * c), nn.ReLU(inplace=True))
        self.conv5 = deconvbn3d(4 * c, 2 * c)
        self.conv6 = deconvbn3d(2 * c, c)
        self.redir1 = convbn3d(c, c, kernel_size=1, padding=0)
        self.redir2 = convbn3d(2 * c, 2 * c, kernel_size=1, padding=0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        conv2 = self.conv2(self.conv1(x))
        conv4 = self.conv4(self.conv3(conv2))
        # relu(deconv + skip), in place on the batch norm's fresh output (which no backward keeps):
        # no new volume per sum (its time gain was within the machine's drift, docs/models.md)
        conv5 = F.relu_(self.conv5(conv4).add_(self.redir2(conv2)))
        return F.relu_(self.conv6(conv5).add_(self.redir1(x)))


def classifier(channels: int) -> nn.Sequential:
    return FusedSequential(convbn3d(channels, channels), nn.ReLU(inplace=True),
                           Conv3d(channels, 1, 3, padding=1, bias=False))


def init_gwc_weights(module: nn.Module) -> None:
    """GwcNet's init: conv weights N(0, sqrt(2 / (prod(kernel) * out_channels))), BN 1 / 0.

    Transposed convs are neither ``nn.Conv2d`` nor ``nn.Conv3d`` and keep PyTorch's default, as
    in the official code.
    """
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.Conv3d)):
            fan = math.prod(m.kernel_size) * m.out_channels
            nn.init.normal_(m.weight, 0.0, math.sqrt(2.0 / fan))
        elif isinstance(m, (nn.BatchNorm2d, nn.BatchNorm3d)):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


# ---------------------------------------------------------------------------------------------
# regression


def _check_logits(logits: torch.Tensor, max_disp: int, out_size: Sequence[int]) -> tuple[int, int]:
    if logits.ndim != 5 or logits.shape[1] != 1:
        raise ValueError(f"disparity regression: logits must be B x 1 x D x H x W, got {tuple(logits.shape)}")
    if len(out_size) != 2 or any(isinstance(s, bool) or int(s) != s or s < 1 for s in out_size):
        raise ValueError(f"disparity regression: out_size must be (H, W) positive integers, got {out_size!r}")
    if isinstance(max_disp, bool) or not isinstance(max_disp, int) or max_disp < 1:
        raise ValueError(f"disparity regression: max_disp must be a positive integer, got {max_disp!r}")
    return int(out_size[0]), int(out_size[1])


def regress_disparity(logits: torch.Tensor, max_disp: int, out_size: Sequence[int]) -> torch.Tensor:
    """Plain form: trilinear upsample to (max_disp, H, W), softmax over disparity, soft-argmin -> (B, H, W)."""
    h, w = _check_logits(logits, max_disp, out_size)
    with torch.autocast(logits.device.type, enabled=False):
        volume = F.interpolate(_precise(logits), size=(max_disp, h, w), mode="trilinear",
                               align_corners=False).squeeze(1)
        prob = torch.softmax(volume, dim=1)
        levels = torch.arange(max_disp, dtype=prob.dtype, device=prob.device).view(1, max_disp, 1, 1)
        return (prob * levels).sum(dim=1)


def _precise(logits: torch.Tensor) -> torch.Tensor:
    """16-bit logits (autocast) are regressed in float32: a softmax over 192 levels in bf16 is coarse."""
    return logits.float() if logits.dtype in (torch.float16, torch.bfloat16) else logits


def linear_interp_taps(n_in: int, n_out: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """1-D linear interpolation with PyTorch's align_corners=False rule, as (lower, upper, frac).

    Output sample ``i`` is ``(1 - frac[i]) * src[lower[i]] + frac[i] * src[upper[i]]``. Source
    coordinate ``(i + 0.5) * n_in / n_out - 0.5``, clamped at 0; the upper neighbour is clamped at
    the last sample. Indices are int64, ``frac`` float64.
    """
    scale = n_in / n_out
    dst = torch.arange(n_out, dtype=torch.float64)
    src = ((dst + 0.5) * scale - 0.5).clamp(min=0.0)
    lower = src.floor().long().clamp(max=n_in - 1)
    upper = (lower + 1).clamp(max=n_in - 1)
    frac = (src - lower.double()).clamp(0.0, 1.0)
    return lower, upper, frac


def linear_interp_matrix(n_in: int, n_out: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """(n_out, n_in) matrix of :func:`linear_interp_taps`; trilinear interpolation is the product of three."""
    lower, upper, frac = linear_interp_taps(n_in, n_out)
    matrix = torch.zeros(n_out, n_in, dtype=torch.float64)
    rows = torch.arange(n_out)
    matrix.index_put_((rows, lower), 1.0 - frac, accumulate=True)
    matrix.index_put_((rows, upper), frac, accumulate=True)
    return matrix.to(dtype=dtype, device=device)


def _fused_regression_available(logits: torch.Tensor) -> bool:
    """The C++ soft-argmin runs for CPU float32/float64 outside graph capture, when it is built."""
    return _cpp_kernels_usable(logits)


def regress_disparity_tiled(logits: torch.Tensor, max_disp: int, out_size: Sequence[int],
                            max_tile_elements: int = DEFAULT_TILE_ELEMENTS) -> torch.Tensor:
    """Same result as :func:`regress_disparity`, holding at most ``max_tile_elements`` of the volume.

    Works in bands of output rows: interpolate along H (only the band's rows), W, then D, which
    is the separable form of trilinear interpolation, then softmax and soft-argmin on the band.
    """
    h_out, w_out = _check_logits(logits, max_disp, out_size)
    if max_tile_elements < 1:
        raise ValueError(f"max_tile_elements must be positive, got {max_tile_elements}")
    with torch.autocast(logits.device.type, enabled=False):
        return _regress_tiled(_precise(logits), max_disp, h_out, w_out, max_tile_elements)


def _regress_tiled(logits: torch.Tensor, max_disp: int, h_out: int, w_out: int,
                   max_tile_elements: int) -> torch.Tensor:
    b, _, d_in, h_in, w_in = logits.shape
    dt, dev = logits.dtype, logits.device
    mat_h = linear_interp_matrix(h_in, h_out, dt, dev)  # (H, h)
    fused = _fused_regression_available(logits)
    regress = (_fused_along_columns_and_disparity(d_in, max_disp, w_in, w_out, dt) if fused
               else _bands_along_columns_and_disparity(d_in, max_disp, w_in, w_out, dt, dev))
    # the fused kernel holds neither the D levels nor the W columns, so its bands are bounded by
    # the (d, w) coarse grid; the whole batch goes through each band together: no Python loop over
    # the batch, so an exported (traced) graph keeps a dynamic batch dimension
    rows_per_tile = max(1, max_tile_elements // (b * (d_in * w_in if fused else max_disp * w_out)))
    cost = logits[:, 0]  # (b, d, h, w)
    bands = []
    for y0 in range(0, h_out, rows_per_tile):
        y1 = min(h_out, y0 + rows_per_tile)
        band = torch.matmul(mat_h[y0:y1], cost)  # (b, d, rows, w)
        bands.append(regress(band, y1 - y0))
    return torch.cat(bands, dim=1) if len(bands) > 1 else bands[0]


RegressBand = Callable[[torch.Tensor, int], torch.Tensor]


def _bands_along_columns_and_disparity(d_in: int, max_disp: int, w_in: int, w_out: int, dt: torch.dtype,
                                       dev: torch.device) -> RegressBand:
    """PyTorch form: (b, d, rows, w) -> interpolate to W columns and D levels (matrix products),
    softmax, expectation."""
    mat_w = linear_interp_matrix(w_in, w_out, dt, dev)  # (W, w)
    mat_d = linear_interp_matrix(d_in, max_disp, dt, dev)  # (D, d)
    levels = torch.arange(max_disp, dtype=dt, device=dev).view(max_disp, 1)

    def regress(band: torch.Tensor, rows: int) -> torch.Tensor:
        band = torch.matmul(band, mat_w.t())  # (b, d, rows, W)
        prob = torch.softmax(torch.matmul(mat_d, band.flatten(2)), dim=1)  # (b, D, rows * W)
        return (prob * levels).sum(dim=1).unflatten(1, (rows, w_out))

    return regress


def _fused_along_columns_and_disparity(d_in: int, max_disp: int, w_in: int, w_out: int, dt: torch.dtype) -> RegressBand:
    """C++ form (CPU): the same maths per output row, the W columns and D levels recomputed, never stored."""
    from stereomamba.ops import cpp_kernel

    def taps(n_in: int, n_out: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        lower, upper, frac = linear_interp_taps(n_in, n_out)
        return lower, upper, (1.0 - frac).to(dt), frac.to(dt)

    levels, columns = taps(d_in, max_disp), taps(w_in, w_out)

    def regress(band: torch.Tensor, rows: int) -> torch.Tensor:
        return cpp_kernel.soft_argmin_cpp(band, *levels, columns=columns)

    return regress


# ---------------------------------------------------------------------------------------------
# the head


class GwcAggregation(nn.Module):
    """dres0 -> dres1 (+residual) -> ``num_hourglasses`` hourglasses in series -> classifiers.

    ``forward(volume, out_size)``: ``volume`` is (B, in_channels, max_disp // 4, H/4, W/4) with
    H/4 and W/4 divisible by 4 (two stride-2 levels). Train mode returns ``num_hourglasses + 1``
    disparity maps (B, H, W), one per classifier; eval mode computes only the last classifier
    and returns its map, regressed tile by tile.
    """

    def __init__(self, in_channels: int, max_disp: int, channels: int = 32, num_hourglasses: int = 3,
                 max_tile_elements: int = DEFAULT_TILE_ELEMENTS) -> None:
        super().__init__()
        if num_hourglasses < 1:
            raise ValueError(f"num_hourglasses must be at least 1, got {num_hourglasses}")
        self.in_channels = in_channels
        self.max_disp = max_disp
        self.num_hourglasses = num_hourglasses
        self.max_tile_elements = max_tile_elements
        c = channels
        self.dres0 = FusedSequential(convbn3d(in_channels, c), nn.ReLU(inplace=True),
                                     convbn3d(c, c), nn.ReLU(inplace=True))
        self.dres1 = FusedSequential(convbn3d(c, c), nn.ReLU(inplace=True), convbn3d(c, c))
        for i in range(num_hourglasses):
            self.add_module(f"dres{i + 2}", Hourglass(c))
        for i in range(num_hourglasses + 1):
            self.add_module(f"classif{i}", classifier(c))
        init_gwc_weights(self)

    def _check_volume(self, volume: torch.Tensor) -> None:
        if volume.ndim != 5 or volume.shape[1] != self.in_channels:
            raise ValueError(f"GwcAggregation: volume must be B x {self.in_channels} x D x H x W, "
                             f"got {tuple(volume.shape)}")
        if any(s % 4 for s in volume.shape[2:]):
            raise ValueError(f"GwcAggregation: D, H, W of the volume {tuple(volume.shape[2:])} must be "
                             "divisible by 4 (two stride-2 hourglass levels)")

    def infer(self, holder: list[torch.Tensor], out_size: Sequence[int]) -> torch.Tensor:
        """Eval-mode computation that keeps only the current stage alive.

        The volume arrives in a one-element list that is emptied at once: a plain argument would
        stay referenced by ``nn.Module.__call__`` for the whole pass (at 1024x1280 the paper
        model's volume is 0.75 GB and each hourglass output 0.5 GB). Only the last classifier runs.
        """
        volume = holder.pop()
        self._check_volume(volume)
        volume = to_channels_last_on_cpu(volume)  # (the contiguous original is freed here)
        cost = self.dres0(volume)
        del volume
        cost = self.dres1(cost).add_(cost)  # in place on the fresh BN output
        for i in range(self.num_hourglasses):
            cost = getattr(self, f"dres{i + 2}")(cost)
        logits = getattr(self, f"classif{self.num_hourglasses}")(cost)
        del cost
        return regress_disparity_tiled(logits, self.max_disp, out_size, self.max_tile_elements)

    def forward(self, volume: torch.Tensor, out_size: Sequence[int]) -> list[torch.Tensor] | torch.Tensor:
        if not self.training:
            return self.infer([volume], out_size)
        self._check_volume(volume)
        cost = self.dres0(to_channels_last_on_cpu(volume))
        cost = self.dres1(cost).add_(cost)  # in place on the fresh BN output
        stages = [cost]
        for i in range(self.num_hourglasses):
            stages.append(getattr(self, f"dres{i + 2}")(stages[-1]))
        # training regresses through the same separable (matmul) interpolation in one band per image:
        # identical maths to F.interpolate, and its backward is 3-4x faster on CPU
        one_band = 2**62
        return [regress_disparity_tiled(getattr(self, f"classif{i}")(s), self.max_disp, out_size, one_band)
                for i, s in enumerate(stages)]
