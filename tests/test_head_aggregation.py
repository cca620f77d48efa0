"""Cost volumes against a direct per-pixel loop, the tiled regression against the plain one, and
the head's layout against the official ``disparity_head`` keys."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from reference_recipe import read_tsv
from stereomamba.models.aggregation import (
    GwcAggregation,
    build_concat_volume,
    build_gwc_volume,
    linear_interp_matrix,
    regress_disparity,
    regress_disparity_tiled,
)


def _gwc_by_hand(left: torch.Tensor, right: torch.Tensor, levels: int, groups: int) -> torch.Tensor:
    b, c, h, w = left.shape
    per = c // groups
    out = torch.zeros(b, groups, levels, h, w, dtype=left.dtype)
    for d in range(levels):
        for x in range(d, w):
            for g in range(groups):
                chans = slice(g * per, (g + 1) * per)
                out[:, g, d, :, x] = (left[:, chans, :, x] * right[:, chans, :, x - d]).sum(1) / per
    return out


def _concat_by_hand(left: torch.Tensor, right: torch.Tensor, levels: int) -> torch.Tensor:
    b, c, h, w = left.shape
    out = torch.zeros(b, 2 * c, levels, h, w, dtype=left.dtype)
    for d in range(levels):
        for x in range(d, w):
            out[:, :c, d, :, x] = left[:, :, :, x]
            out[:, c:, d, :, x] = right[:, :, :, x - d]
    return out


@pytest.mark.parametrize("levels", [1, 5, 12])  # 12 > W: levels beyond the width stay zero
def test_gwc_volume_matches_hand_loop(levels: int) -> None:
    left = torch.randn(2, 12, 3, 9, dtype=torch.float64)
    right = torch.randn(2, 12, 3, 9, dtype=torch.float64)
    got = build_gwc_volume(left, right, levels, 4)
    assert got.shape == (2, 4, levels, 3, 9)
    torch.testing.assert_close(got, _gwc_by_hand(left, right, levels, 4), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(("shape", "levels", "groups", "channels_last"), [
    ((2, 12, 3, 9), 5, 4, False),
    ((2, 12, 3, 9), 12, 4, True),   # more levels than columns
    ((1, 6, 2, 5), 3, 6, False),    # one channel per group
    ((1, 8, 4, 7), 4, 1, True),     # one group of all channels
])
def test_gwc_volume_gradients_match_hand_loop(shape, levels, groups, channels_last: bool) -> None:
    # on CPU this is the C++ kernel (when built): its values, its channels-last-3d layout and its
    # hand-written backward against autograd through the per-pixel loop
    from stereomamba.models import aggregation

    torch.manual_seed(5)
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    left = torch.randn(shape, dtype=torch.float64).contiguous(memory_format=fmt).requires_grad_()
    right = torch.randn(shape, dtype=torch.float64).contiguous(memory_format=fmt).requires_grad_()
    got = build_gwc_volume(left, right, levels, groups)
    want = _gwc_by_hand(left, right, levels, groups)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    probe = torch.randn_like(want)
    grads = torch.autograd.grad((got * probe).sum(), (left, right))
    grads_by_hand = torch.autograd.grad((want * probe).sum(), (left, right))
    for g, g_hand in zip(grads, grads_by_hand):
        torch.testing.assert_close(g, g_hand, rtol=1e-12, atol=1e-12)
    if aggregation._cpp_kernels_usable(left):
        assert got.is_contiguous(memory_format=torch.channels_last_3d)


def test_gwc_volume_without_the_cpp_kernel(monkeypatch: pytest.MonkeyPatch) -> None:
    from stereomamba.models import aggregation

    monkeypatch.setattr(aggregation, "_cpp_kernels_usable", lambda x: False)
    left = torch.randn(1, 12, 3, 9, dtype=torch.float64, requires_grad=True)
    right = torch.randn(1, 12, 3, 9, dtype=torch.float64, requires_grad=True)
    got = build_gwc_volume(left, right, 6, 3)
    want = _gwc_by_hand(left, right, 6, 3)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    probe = torch.randn_like(want)
    for g, g_hand in zip(torch.autograd.grad((got * probe).sum(), (left, right)),
                         torch.autograd.grad((want * probe).sum(), (left, right))):
        torch.testing.assert_close(g, g_hand, rtol=1e-12, atol=1e-12)


def test_gwc_volume_cpp_kernel_rejects_bad_input() -> None:
    from stereomamba.ops import cpp_kernel

    _require_cpp_kernel()
    a = torch.randn(1, 3, 5, 12)
    with pytest.raises(RuntimeError, match="cannot be split into 5 groups"):
        cpp_kernel.gwc_volume_cpp(a, a, 4, 5)
    with pytest.raises(RuntimeError, match="differ in shape"):
        cpp_kernel.gwc_volume_cpp(a, torch.randn(1, 3, 6, 12), 4, 4)
    with pytest.raises(RuntimeError, match=r"\(b, H, W, C\)"):
        cpp_kernel.gwc_volume_cpp(a[0], a[0], 4, 4)
    with pytest.raises(RuntimeError, match="does not fit"):
        cpp_kernel.gwc_volume_grad_cpp(torch.randn(1, 4, 3, 6, 4), a, a)


def test_gwc_volume_peaks_at_true_shift() -> None:
    # right(x - s) == left(x) with unit-norm features: by Cauchy-Schwarz d = s correlates best
    feat = F.normalize(torch.randn(1, 8, 4, 40), dim=1)
    shift = 3
    left, right = feat[..., :-shift], feat[..., shift:]
    volume = build_gwc_volume(left, right, 8, 1)
    assert (volume[0, 0, :, :, 8:].argmax(dim=0) == shift).all()


def test_concat_volume_matches_hand_loop() -> None:
    left = torch.randn(1, 3, 2, 7)
    right = torch.randn(1, 3, 2, 7)
    got = build_concat_volume(left, right, 4)
    assert got.shape == (1, 6, 4, 2, 7)
    torch.testing.assert_close(got, _concat_by_hand(left, right, 4), rtol=0, atol=0)


def test_volume_errors_name_the_problem() -> None:
    a = torch.zeros(1, 12, 4, 8)
    with pytest.raises(ValueError, match="cannot be split into 5 groups"):
        build_gwc_volume(a, a, 4, 5)
    with pytest.raises(ValueError, match="differ in shape"):
        build_gwc_volume(a, torch.zeros(1, 12, 4, 9), 4, 4)
    with pytest.raises(ValueError, match="B x C x H x W"):
        build_concat_volume(a[0], a[0], 4)
    with pytest.raises(ValueError, match="levels must be a positive integer"):
        build_concat_volume(a, a, 0)


@pytest.mark.parametrize("n_in,n_out", [(4, 16), (5, 7), (48, 192), (3, 3), (1, 4)])
def test_interp_matrix_matches_pytorch_linear(n_in: int, n_out: int) -> None:
    x = torch.randn(2, 3, n_in, dtype=torch.float64)
    expected = F.interpolate(x, size=n_out, mode="linear", align_corners=False)
    got = x @ linear_interp_matrix(n_in, n_out, torch.float64, x.device).t()
    torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("tile", [1, 48 * 24 * 3, 10**9])  # below one row, a few rows, everything
def test_tiled_regression_equals_plain(tile: int) -> None:
    logits = 3 * torch.randn(2, 1, 12, 5, 6, dtype=torch.float64)
    plain = regress_disparity(logits, 48, (20, 24))
    tiled = regress_disparity_tiled(logits, 48, (20, 24), max_tile_elements=tile)
    torch.testing.assert_close(tiled, plain, rtol=0, atol=1e-10)
    f32 = regress_disparity_tiled(logits.float(), 48, (20, 24), max_tile_elements=tile)
    torch.testing.assert_close(f32.double(), plain, rtol=0, atol=2e-4)


def test_regression_of_a_sharp_peak_is_its_level() -> None:
    # a logit spike at coarse level 5 (others -1000): fine levels 21 and 22 sample 1/8 of the way
    # from level 5 (logit -125), every other level is >= 3/8 away, so soft-argmin is 21.5
    logits = torch.full((1, 1, 12, 2, 2), -1e3, dtype=torch.float64)
    logits[:, :, 5] = 0.0
    out = regress_disparity_tiled(logits, 48, (8, 8))
    plain = regress_disparity(logits, 48, (8, 8))
    torch.testing.assert_close(out, plain)
    torch.testing.assert_close(out, torch.full_like(out, 21.5), atol=1e-6, rtol=0)


def test_head_keys_are_official_disparity_head_keys(reference_io) -> None:
    head = GwcAggregation(48, 192)
    official = {k[len("disparity_head."):]: s for k, s in read_tsv(reference_io / "state_dict_A_a39a3ee.tsv")
                if k.startswith("disparity_head.")}
    ours = {k: tuple(v.shape) for k, v in head.state_dict().items()}
    assert ours == official
    assert sum(p.numel() for p in head.parameters()) == 3_575_552  # architecture.md 1.7


def test_head_train_and_eval_outputs() -> None:
    head = GwcAggregation(8, 32, channels=4, num_hourglasses=2)
    volume = torch.randn(2, 8, 8, 4, 8)
    head.train()
    maps = head(volume, (16, 32))
    assert isinstance(maps, list) and len(maps) == 3
    assert all(m.shape == (2, 16, 32) for m in maps)
    head.eval()
    with torch.no_grad():
        final = head(volume, (16, 32))
        # eval = the last classifier through the plain regression, with running statistics
        logits = head.classif2(head.dres3(head.dres2(head.dres1(head.dres0(volume)) + head.dres0(volume))))
    assert final.shape == (2, 16, 32)
    torch.testing.assert_close(final, regress_disparity(logits, 32, (16, 32)), rtol=0, atol=1e-4)
    assert ((final >= 0) & (final <= 31)).all()


def test_head_rejects_bad_volume() -> None:
    head = GwcAggregation(8, 32, channels=4, num_hourglasses=1)
    with pytest.raises(ValueError, match="B x 8 x D x H x W"):
        head(torch.zeros(1, 7, 8, 4, 4), (16, 16))
    with pytest.raises(ValueError, match="divisible by 4"):
        head(torch.zeros(1, 8, 8, 6, 4), (24, 16))


def test_head_init_follows_gwcnet() -> None:
    head = GwcAggregation(48, 192)
    w = head.dres0[0][0].weight
    assert abs(w.std().item() - (2 / (27 * 32)) ** 0.5) < 2e-3
    bn = head.dres0[0][1]
    assert torch.equal(bn.weight, torch.ones(32)) and torch.equal(bn.bias, torch.zeros(32))


def test_regression_under_bf16_autocast_runs_in_float32() -> None:
    logits = torch.randn(1, 1, 12, 4, 8)
    expected = regress_disparity(logits, 48, (16, 32))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        tiled = regress_disparity_tiled(logits.bfloat16(), 48, (16, 32))
        plain = regress_disparity(logits.bfloat16(), 48, (16, 32))
    assert tiled.dtype == plain.dtype == torch.float32
    # only the bf16 rounding of the logits themselves remains (about 0.4 % of each logit)
    torch.testing.assert_close(tiled, plain, rtol=0, atol=1e-4)
    assert float((tiled - expected).abs().max()) < 0.1


def test_tiled_regression_never_softmaxes_more_than_its_budget(monkeypatch: pytest.MonkeyPatch) -> None:
    from stereomamba.models import aggregation

    monkeypatch.setattr(aggregation, "_fused_regression_available", lambda logits: False)  # the PyTorch bands
    sizes: list[int] = []
    real_softmax = torch.softmax

    def spy(x: torch.Tensor, *args, **kwargs):  # type: ignore[no-untyped-def]
        sizes.append(x.numel())
        return real_softmax(x, *args, **kwargs)

    monkeypatch.setattr(torch, "softmax", spy)
    logits = torch.randn(1, 1, 12, 16, 16)
    budget = 48 * 64 * 5  # five output rows of 48 levels x 64 columns
    regress_disparity_tiled(logits, 48, (64, 64), max_tile_elements=budget)
    assert max(sizes) <= budget < 48 * 64 * 64  # the whole volume would be 12.8x larger
    assert len(sizes) == 13  # ceil(64 / 5) bands
    sizes.clear()
    regress_disparity(logits, 48, (64, 64))
    assert sizes == [48 * 64 * 64]  # the plain path holds everything at once


def _float64_conv_reference(conv, x, transposed: bool):
    """Output and gradients of the same convolution in float64 through PyTorch's plain functional."""
    x64 = x.detach().double().requires_grad_()
    w64 = conv.weight.detach().double().requires_grad_()
    b64 = None if conv.bias is None else conv.bias.detach().double().requires_grad_()
    if transposed:
        y64 = F.conv_transpose3d(x64, w64, b64, stride=conv.stride, padding=conv.padding,
                                 output_padding=conv.output_padding)
    else:
        y64 = F.conv3d(x64, w64, b64, stride=conv.stride, padding=conv.padding)
    probe = torch.linspace(-1, 1, y64.numel(), dtype=torch.float64).view_as(y64)
    leaves = [x64, w64] + ([b64] if b64 is not None else [])
    return y64, torch.autograd.grad((y64 * probe).sum(), leaves)


def _assert_conv_matches_float64(conv, x, transposed: bool = False):
    y = conv(x)
    probe = torch.linspace(-1, 1, y.numel()).view_as(y)
    leaves = [x, conv.weight] + ([conv.bias] if conv.bias is not None else [])
    grads = torch.autograd.grad((y * probe).sum(), leaves)
    y64, grads64 = _float64_conv_reference(conv, x, transposed)
    assert y.shape == y64.shape
    torch.testing.assert_close(y.double(), y64, atol=1e-5, rtol=1e-5)
    for g, g64 in zip(grads, grads64):
        torch.testing.assert_close(g.double(), g64, atol=1e-4, rtol=1e-5)


def _require_cpp_kernel() -> None:
    from stereomamba.ops import cpp_kernel

    built, message = cpp_kernel.status()
    if not built:
        pytest.skip(message)


@pytest.mark.parametrize(("batch", "levels", "max_disp", "size_in", "size_out"), [
    (2, 12, 48, (9, 11), (36, 44)),   # the usual 1/4 -> 1 upsampling
    (1, 7, 30, (5, 6), (17, 23)),     # sizes that are no multiple of anything
    (1, 16, 16, (4, 4), (4, 4)),      # no interpolation at all
    (3, 10, 5, (6, 4), (3, 8)),       # fewer output levels than logits (D is downsampled)
])
def test_fused_regression_matches_plain_in_float64(batch, levels, max_disp, size_in, size_out) -> None:
    # the C++ soft-argmin (CPU) recomputes the D-level volume row by row; values and gradients
    # must be the plain F.interpolate + softmax + expectation ones
    from stereomamba.models import aggregation

    _require_cpp_kernel()
    torch.manual_seed(3)
    logits = (torch.randn(batch, 1, levels, *size_in, dtype=torch.float64) * 4).requires_grad_()
    assert aggregation._fused_regression_available(logits)
    plain = regress_disparity(logits, max_disp, size_out)
    fused = regress_disparity_tiled(logits, max_disp, size_out, max_tile_elements=levels * size_out[1] * 2)
    probe = torch.randn_like(plain)
    (g_plain,) = torch.autograd.grad((plain * probe).sum(), logits)
    (g_fused,) = torch.autograd.grad((fused * probe).sum(), logits)
    torch.testing.assert_close(fused, plain, rtol=0, atol=1e-10)
    torch.testing.assert_close(g_fused, g_plain, rtol=0, atol=1e-10)


def test_fused_regression_survives_extreme_logits() -> None:
    # logit gaps of 1e4 underflow exp unless the per-pixel maximum is the interpolated one
    from stereomamba.models import aggregation

    _require_cpp_kernel()
    logits = torch.zeros(1, 1, 8, 2, 2)
    logits[0, 0, 3] = 1e4
    logits[0, 0, 4] = -1e4
    logits.requires_grad_()
    assert aggregation._fused_regression_available(logits)
    fused = regress_disparity_tiled(logits, 32, (4, 4))
    (grad,) = torch.autograd.grad(fused.sum(), logits)
    plain = regress_disparity(logits.detach().double(), 32, (4, 4))
    assert torch.isfinite(fused).all() and torch.isfinite(grad).all()
    torch.testing.assert_close(fused.double(), plain, rtol=0, atol=1e-4)


def test_fused_regression_bands_hold_only_the_coarse_grid(monkeypatch: pytest.MonkeyPatch) -> None:
    # the C++ kernel interpolates columns and levels itself: a band is (b, d, rows, w), coarse
    # levels and coarse columns, within the tile budget
    from stereomamba.models import aggregation
    from stereomamba.ops import cpp_kernel

    _require_cpp_kernel()
    shapes: list[tuple[int, ...]] = []
    real = cpp_kernel.soft_argmin_cpp

    def spy(band, *args, **kwargs):  # type: ignore[no-untyped-def]
        shapes.append(tuple(band.shape))
        return real(band, *args, **kwargs)

    monkeypatch.setattr(cpp_kernel, "soft_argmin_cpp", spy)
    logits = torch.randn(1, 1, 12, 16, 16)
    budget = 12 * 16 * 5  # five output rows of the 12 coarse levels x 16 coarse columns
    tiled = regress_disparity_tiled(logits, 48, (64, 64), max_tile_elements=budget)
    assert shapes and all(shape[1] == 12 and shape[3] == 16 and math.prod(shape) <= budget for shape in shapes)
    assert len(shapes) == 13
    monkeypatch.setattr(aggregation, "_fused_regression_available", lambda logits: False)
    torch.testing.assert_close(tiled, regress_disparity_tiled(logits, 48, (64, 64)), rtol=0, atol=1e-4)


@pytest.mark.parametrize(("w_in", "w_out"), [(5, 5), (5, 17), (8, 32), (7, 3), (1, 4)])
def test_fused_soft_argmin_column_taps_match_explicit_interpolation(w_in: int, w_out: int) -> None:
    # the kernel's own column interpolation equals interpolating the band first (a matrix product)
    # and calling it without column taps; gradients too (float64)
    from stereomamba.models.aggregation import linear_interp_matrix, linear_interp_taps
    from stereomamba.ops import cpp_kernel

    _require_cpp_kernel()
    torch.manual_seed(w_in * 31 + w_out)
    U = (torch.randn(2, 6, 3, w_in, dtype=torch.float64) * 3).requires_grad_()
    lo, hi, frac = linear_interp_taps(6, 24)
    levels = (lo, hi, 1.0 - frac, frac)
    clo, chi, cfrac = linear_interp_taps(w_in, w_out)
    fused = cpp_kernel.soft_argmin_cpp(U, *levels, columns=(clo, chi, 1.0 - cfrac, cfrac))
    explicit = cpp_kernel.soft_argmin_cpp(torch.matmul(U, linear_interp_matrix(w_in, w_out, U.dtype, U.device).t()),
                                          *levels)
    assert fused.shape == (2, 3, w_out)
    probe = torch.randn_like(fused)
    (g_fused,) = torch.autograd.grad((fused * probe).sum(), U)
    (g_explicit,) = torch.autograd.grad((explicit * probe).sum(), U)
    torch.testing.assert_close(fused, explicit, rtol=0, atol=1e-12)
    torch.testing.assert_close(g_fused, g_explicit, rtol=0, atol=1e-12)


@pytest.mark.parametrize(("kernel", "stride", "padding", "output_padding", "bias", "route"), [
    (3, 2, 1, 1, False, "fold"),                    # the hourglass upsampling: two depth phases
    (4, 2, 1, 0, True, "fold"),                     # even kernel, two taps per phase
    (3, 1, 1, 0, False, "fold"),                    # stride 1: one phase of three taps
    ((3, 3, 3), (3, 2, 2), (1, 1, 1), (2, 1, 1), True, "fold"),  # three phases, one tap each
    (3, 2, 1, 0, False, "pad"),                     # odd output depth: no whole phases
])
def test_batch_one_transposed_convolutions_match_float64(kernel, stride, padding, output_padding, bias, route):
    # a batch-1 CPU transposed convolution PyTorch would give to slow_conv3d runs one 2D transposed
    # convolution per depth phase, or on a zero-padded batch of two where the phases do not tile
    from stereomamba.models.aggregation import ConvTranspose3d, conv_transpose3d_route

    torch.manual_seed(0)
    conv = ConvTranspose3d(16, 8, kernel, stride=stride, padding=padding, output_padding=output_padding, bias=bias)
    x = torch.randn(1, 16, 5, 6, 7, requires_grad=True)
    assert conv_transpose3d_route(conv, x) == route
    _assert_conv_matches_float64(conv, x, transposed=True)
    assert conv_transpose3d_route(conv, x.double()) == "native"
    assert conv_transpose3d_route(conv, torch.randn(2, 16, 5, 6, 7)) == "native"


@pytest.mark.parametrize(("batch", "kernel", "stride", "padding", "bias"), [
    (1, 3, 1, 1, False),              # the tiny model's full-resolution layers
    (1, 3, 2, 1, False),              # its stride-2 entry to the hourglass
    (2, 3, 1, 1, True),               # a batch, with bias
    (1, (3, 1, 5), (2, 1, 2), (0, 0, 2), True),  # uneven kernel, stride and padding
    (3, (5, 3, 3), 1, (2, 1, 1), False),
    (1, 3, (3, 1, 1), (3, 1, 1), False),  # padding wider than the kernel: whole slices of zeros
    (2, 1, 1, 0, False),              # 1x1x1: a matrix product on the channels-last view
])
@pytest.mark.parametrize("channels_last", [False, True])
def test_depth_folded_convolution_matches_float64(batch, kernel, stride, padding, bias, channels_last):
    # a 3D convolution as one 2D convolution over depth-stacked slices (exact for any batch)
    from stereomamba.models.aggregation import Conv3d, conv3d_as_conv2d

    class Folded(Conv3d):
        def forward(self, x):  # type: ignore[no-untyped-def]
            return conv3d_as_conv2d(x, self.weight, self.bias, self.stride, self.padding)

    torch.manual_seed(1)
    conv = Folded(8, 5, kernel, stride=stride, padding=padding, bias=bias)
    x = torch.randn(batch, 8, 7, 12, 10)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last_3d)
    _assert_conv_matches_float64(conv, x.requires_grad_())


@pytest.mark.parametrize(("kernel", "stride", "padding", "bias"), [
    (3, 1, 1, False),                        # the classifiers
    ((3, 3, 5), (1, 2, 1), (2, 0, 2), True),  # padding wider than needed, spatial stride, bias
    ((5, 1, 1), 1, 0, False),                # no padding: fewer output slices than input
])
def test_one_output_convolution_matches_float64(kernel, stride, padding, bias):
    from stereomamba.models.aggregation import Conv3d, conv3d_route

    torch.manual_seed(6)
    conv = Conv3d(8, 1, kernel, stride=stride, padding=padding, bias=bias)
    x = torch.randn(1, 8, 7, 12, 10).contiguous(memory_format=torch.channels_last_3d).requires_grad_()
    assert conv3d_route(conv, x) == "band"
    _assert_conv_matches_float64(conv, x)
    assert conv3d_route(Conv3d(8, 1, 3, stride=2), x) == "fold"  # depth stride 2: no band
    assert conv3d_route(conv, torch.randn(2, 8, 7, 12, 10)) == "native"


def test_depth_taps_kernel_matches_the_pytorch_gather() -> None:
    # the C++ gather and its adjoint against the strided-copy fallback, on offsets that leave the volume
    from stereomamba.models import aggregation
    from stereomamba.ops import cpp_kernel

    _require_cpp_kernel()
    torch.manual_seed(2)
    for offsets, step, n in [((-1, 0, 1), 1, 7), ((-2, 0, 3), 2, 4), ((5, -9), 3, 3), ((0,), 1, 7)]:
        x = torch.randn(2, 7, 30, 5, dtype=torch.float64)
        taps = cpp_kernel.depth_taps_cpp(x, list(offsets), step, n)
        torch.testing.assert_close(taps, aggregation._depth_taps_torch(x, offsets, step, n), rtol=0, atol=0)
        grad = torch.randn_like(taps)
        torch.testing.assert_close(cpp_kernel.depth_taps_grad_cpp(grad, list(offsets), step, 7),
                                   aggregation._depth_taps_grad_torch(grad, offsets, step, 7), rtol=0, atol=1e-12)
    with pytest.raises(RuntimeError, match="step must be >= 1"):
        cpp_kernel.depth_taps_cpp(torch.randn(1, 3, 4, 2), [0], 0, 3)
    with pytest.raises(RuntimeError, match="4 dimensions"):
        cpp_kernel.depth_taps_cpp(torch.randn(3, 4, 2), [0], 1, 3)
    with pytest.raises(RuntimeError, match="taps, expected"):
        cpp_kernel.depth_taps_grad_cpp(torch.randn(1, 3, 4, 2, 2), [0], 1, 3)


def test_folded_convolutions_without_the_cpp_kernel(monkeypatch: pytest.MonkeyPatch) -> None:
    # no compiler: the same fold through PyTorch's strided copies, same values
    from stereomamba.models import aggregation

    monkeypatch.setattr(aggregation, "_cpp_kernels_usable", lambda x: False)
    torch.manual_seed(3)
    conv = aggregation.Conv3d(8, 4, 3, stride=(2, 1, 1), padding=1)
    x = torch.randn(1, 8, 9, 6, 5, requires_grad=True)
    assert aggregation.conv3d_route(conv, x) == "fold"
    _assert_conv_matches_float64(conv, x)


@pytest.mark.parametrize(("slices", "out_channels", "kernel", "stride", "padding", "bias"), [
    (2, 8, 3, 1, 1, False),                 # the tiny model's 8 -> 8 layers
    (4, 4, 3, 1, 1, True),                  # four slices per plane, bias repeated per slot
    (3, 5, (3, 1, 5), (2, 1, 2), (1, 0, 2), True),  # depth stride 2: slots two taps apart
    (2, 6, (5, 3, 3), 1, (2, 1, 1), False),  # kernel depth 5, wider band
])
def test_slices_per_plane_fold_matches_float64(slices, out_channels, kernel, stride, padding, bias):
    # G output slices per 2D sample through a banded weight: still exactly the 3D convolution
    from stereomamba.models.aggregation import Conv3d, conv3d_as_conv2d

    class Folded(Conv3d):
        def forward(self, x):  # type: ignore[no-untyped-def]
            return conv3d_as_conv2d(x, self.weight, self.bias, self.stride, self.padding, slices)

    torch.manual_seed(slices * 7 + out_channels)
    conv = Folded(8, out_channels, kernel, stride=stride, padding=padding, bias=bias)
    depth = {1: 12, 2: 23}[conv.stride[0]] if slices != 3 else 11  # 12, 12 and 6 output slices
    x = torch.randn(1, 8, depth, 9, 10).contiguous(memory_format=torch.channels_last_3d).requires_grad_()
    y = conv(x)
    assert y.shape[2] % slices == 0 and y.is_contiguous(memory_format=torch.channels_last_3d)
    _assert_conv_matches_float64(conv, x)
    # the model's gradients arrive channels-last (the probe above is contiguous): same result
    x64, w64 = x.detach().double().requires_grad_(), conv.weight.detach().double().requires_grad_()
    b64 = None if conv.bias is None else conv.bias.detach().double()
    y64 = conv3d_as_conv2d(x64, w64, b64, conv.stride, conv.padding, slices)
    probe = torch.randn_like(y64).contiguous(memory_format=torch.channels_last_3d)
    got = torch.autograd.grad(y64, (x64, w64), probe)
    want = torch.autograd.grad(F.conv3d(x64, w64, b64, conv.stride, conv.padding), (x64, w64), probe)
    for g, g_ref in zip(got, want):
        torch.testing.assert_close(g, g_ref, rtol=0, atol=1e-10)
    with pytest.raises(ValueError, match="not a multiple of slices_per_plane 5"):
        conv3d_as_conv2d(x, conv.weight, None, conv.stride, conv.padding, 5)


def test_slices_per_plane_rule() -> None:
    from stereomamba.models.aggregation import Conv3d, folded_slices_per_plane

    assert folded_slices_per_plane(8, 16, 1) == 2
    assert folded_slices_per_plane(4, 16, 1) == 4
    assert folded_slices_per_plane(8, 15, 1) == 1  # does not divide the output depth
    assert folded_slices_per_plane(8, 16, 2) == 1  # stride 2: measured no faster
    assert folded_slices_per_plane(16, 16, 1) == folded_slices_per_plane(32, 8, 1) == 1
    assert folded_slices_per_plane(1, 16, 1) == folded_slices_per_plane(6, 16, 1) == 1
    x = torch.randn(1, 8, 16, 8, 8)
    assert Conv3d(8, 8, 3, padding=1)._slices_per_plane(x) == 2
    assert Conv3d(8, 8, 3, stride=2, padding=1)._slices_per_plane(x) == 1
    assert Conv3d(8, 8, 1)._slices_per_plane(x) == 1


def test_depth_fold_is_used_only_where_it_is_faster(monkeypatch):
    from stereomamba.models.aggregation import Conv3d, conv3d_route

    small = Conv3d(8, 8, 3, padding=1)
    assert conv3d_route(small, torch.randn(1, 8, 16, 64, 128)) == "fold"  # slow_conv3d otherwise
    assert conv3d_route(Conv3d(32, 32, 3), torch.randn(1, 32, 8, 32, 64)) == "fold"
    assert conv3d_route(small, torch.randn(2, 8, 16, 64, 128)) == "native"  # oneDNN 3D is faster here
    assert conv3d_route(small, torch.randn(1, 8, 48, 64, 128)) == "native"  # large: oneDNN already
    assert conv3d_route(small, torch.randn(1, 8, 16, 64, 128).double()) == "native"
    assert conv3d_route(Conv3d(8, 8, 3, padding=1, dilation=2), torch.randn(1, 8, 8, 16, 16)) == "native"
    assert conv3d_route(Conv3d(8, 8, 3, padding=1, groups=2), torch.randn(1, 8, 8, 16, 16)) == "native"
    assert conv3d_route(Conv3d(8, 8, 1), torch.randn(2, 8, 48, 64, 128)) == "fold"  # 1x1x1: always
    monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)  # graphs carry no CPU workaround
    assert conv3d_route(small, torch.randn(1, 8, 16, 64, 128)) == "native"
    assert conv3d_route(Conv3d(8, 8, 1), torch.randn(2, 8, 8, 16, 16)) == "native"


@pytest.mark.parametrize(("momentum", "affine", "track"), [(0.1, True, True), (None, True, True),
                                                           (0.3, False, True), (0.1, True, False)])
def test_channels_last_batch_norm_matches_pytorch(momentum, affine, track) -> None:
    # the C++ training batch norm of channels-last inputs: values, gradients, running statistics
    from stereomamba.models.aggregation import BatchNorm3d

    _require_cpp_kernel()
    torch.manual_seed(4)
    ours = BatchNorm3d(6, momentum=momentum, affine=affine, track_running_stats=track).double()
    if affine:
        with torch.no_grad():
            ours.weight.uniform_(0.5, 2.0)
            ours.bias.uniform_(-1.0, 1.0)
    reference = torch.nn.BatchNorm3d(6, momentum=momentum, affine=affine, track_running_stats=track).double()
    reference.load_state_dict(ours.state_dict())
    for _ in range(3):
        x = (torch.randn(2, 6, 5, 7, 9, dtype=torch.float64) * 3 + 100)
        x = x.contiguous(memory_format=torch.channels_last_3d).requires_grad_()
        assert ours._uses_row_kernel(x)
        probe = torch.randn(2, 6, 5, 7, 9, dtype=torch.float64)
        leaves = [x] + ([ours.weight, ours.bias] if affine else [])
        reference_leaves = [x] + ([reference.weight, reference.bias] if affine else [])
        y = ours(x)
        expected = reference(x)
        torch.testing.assert_close(y, expected, rtol=0, atol=1e-10)
        for g, g_ref in zip(torch.autograd.grad((y * probe).sum(), leaves),
                            torch.autograd.grad((expected * probe).sum(), reference_leaves)):
            torch.testing.assert_close(g, g_ref, rtol=0, atol=1e-9)
        for name, buffer in reference.named_buffers():
            torch.testing.assert_close(dict(ours.named_buffers())[name], buffer, rtol=0, atol=1e-12)
    assert torch.relu_(ours(x)).shape == x.shape  # its output is no view: in-place ops may follow


@pytest.mark.parametrize(("in_channels", "out_channels", "depth", "stride", "relu"), [
    (8, 8, 6, 1, True),    # G = 2 slot planes into the row kernel, ReLU fused
    (8, 8, 6, 1, False),
    (3, 4, 8, 1, True),    # G = 4
    (8, 8, 6, 2, True),    # depth stride 2: G = 1, ReLU fused on the channels-last-3d volume
    (5, 16, 4, 1, True),   # 16 outputs: G = 1
])
def test_convbn_fusions_match_conv_bn_relu_in_float64(in_channels, out_channels, depth, stride, relu: bool) -> None:
    # ConvBN3d hands the folded convolution's slot planes to the batch norm kernel, which moves the
    # slots back to depth and applies the ReLU as it normalises; values, gradients (input, conv
    # weight, BN affine) and running statistics must be those of conv3d -> BatchNorm3d -> ReLU
    # (the fold runs on float32 batch-1 CPU input; the reference is float64)
    from stereomamba.models import aggregation

    _require_cpp_kernel()
    torch.manual_seed(6)
    block = aggregation.convbn3d(in_channels, out_channels, stride=stride).train()
    with torch.no_grad():
        block[1].weight.uniform_(0.5, 2.0)
        block[1].bias.uniform_(-1.0, 1.0)
    reference = torch.nn.Sequential(torch.nn.Conv3d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False),
                                    torch.nn.BatchNorm3d(out_channels)).double().train()
    reference.load_state_dict(block.state_dict())
    x = torch.randn(1, in_channels, depth, 6, 10).contiguous(memory_format=torch.channels_last_3d).requires_grad_()
    x64 = x.detach().double().requires_grad_()
    folded = block[0].slot_planes(x)
    assert (folded is not None) == (stride == 1 and out_channels < 16)
    y = block(x, relu=relu)
    expected = reference(x64)
    expected = torch.relu(expected) if relu else expected
    assert y.shape == expected.shape and y.is_contiguous(memory_format=torch.channels_last_3d)
    torch.testing.assert_close(y.double(), expected, rtol=1e-5, atol=1e-5)
    probe = torch.randn_like(expected)
    leaves = [x, block[0].weight, block[1].weight, block[1].bias]
    reference_leaves = [x64, reference[0].weight, reference[1].weight, reference[1].bias]
    for g, g_ref in zip(torch.autograd.grad((y * probe.float()).sum(), leaves),
                        torch.autograd.grad((expected * probe).sum(), reference_leaves)):
        torch.testing.assert_close(g.double(), g_ref, rtol=1e-4, atol=1e-4)
    for name, buffer in reference[1].named_buffers():
        torch.testing.assert_close(dict(block[1].named_buffers())[name].to(buffer.dtype), buffer, rtol=1e-5, atol=1e-6)


def test_fused_sequential_keeps_keys_and_fuses_only_convbn_relu_pairs(monkeypatch: pytest.MonkeyPatch) -> None:
    from stereomamba.models import aggregation

    seq = aggregation.FusedSequential(aggregation.convbn3d(2, 2), torch.nn.ReLU(inplace=True),
                                      aggregation.convbn3d(2, 2), aggregation.Conv3d(2, 1, 3, padding=1))
    assert list(seq.state_dict())[:2] == ["0.0.weight", "0.1.weight"]
    calls = []
    real = aggregation.ConvBN3d.forward

    def spy(self, x, relu=False):  # type: ignore[no-untyped-def]
        calls.append(relu)
        return real(self, x, relu=relu)

    monkeypatch.setattr(aggregation.ConvBN3d, "forward", spy)
    x = torch.randn(1, 2, 4, 5, 6)
    y = seq(x)
    assert calls == [True, False]
    monkeypatch.setattr(aggregation.ConvBN3d, "forward", real)
    plain = torch.nn.Sequential(*seq)
    torch.testing.assert_close(y, plain(x))


def test_batch_norm_slot_geometry_is_checked() -> None:
    from stereomamba.ops import cpp_kernel

    _require_cpp_kernel()
    rows = torch.randn(12, 4)
    with pytest.raises(RuntimeError, match="no whole number of planes of 5 pixels x 2 slots"):
        cpp_kernel.batch_norm_rows_cpp(rows, torch.ones(4), torch.zeros(4), 1e-5, torch.empty(12, 4), 2, 5)


@pytest.mark.parametrize("affine", [True, False])
@pytest.mark.parametrize("relu", [True, False])
def test_eval_batch_norm_row_kernel_matches_pytorch(affine: bool, relu: bool) -> None:
    # eval, no autograd, channels-last-3d: the C++ kernel applies the running statistics
    from stereomamba.models.aggregation import BatchNorm3d

    _require_cpp_kernel()
    torch.manual_seed(7)
    ours = BatchNorm3d(5, affine=affine).double().eval()
    with torch.no_grad():
        ours.running_mean.uniform_(-2.0, 2.0)
        ours.running_var.uniform_(0.5, 3.0)
        if affine:
            ours.weight.uniform_(-2.0, 2.0)
            ours.bias.uniform_(-1.0, 1.0)
    reference = torch.nn.BatchNorm3d(5, affine=affine).double().eval()
    reference.load_state_dict(ours.state_dict())
    x = torch.randn(2, 5, 3, 4, 6, dtype=torch.float64).contiguous(memory_format=torch.channels_last_3d)
    with torch.no_grad():
        assert ours._applies_running_statistics(x)
        y = ours(x, relu=relu)
        expected = reference(x)
    expected = torch.relu(expected) if relu else expected
    torch.testing.assert_close(y, expected, rtol=0, atol=1e-12)
    assert y.is_contiguous(memory_format=torch.channels_last_3d)
    # with autograd (frozen-BN fine-tuning) PyTorch's own kernel runs, and the gradient flows
    assert not ours._applies_running_statistics(x.clone().requires_grad_())


def test_channels_last_batch_norm_is_used_only_for_batch_statistics() -> None:
    from stereomamba.models.aggregation import BatchNorm3d
    from stereomamba.ops import cpp_kernel

    bn = BatchNorm3d(4)
    channels_last = torch.randn(1, 4, 3, 5, 5).contiguous(memory_format=torch.channels_last_3d)
    assert bn._uses_row_kernel(channels_last) == cpp_kernel.status()[0]
    assert not bn._uses_row_kernel(torch.randn(1, 4, 3, 5, 5))  # contiguous: PyTorch's kernel is fast
    assert not bn._uses_row_kernel(channels_last.half())
    bn.eval()
    assert not bn._uses_row_kernel(channels_last)  # running statistics: an affine map
    with pytest.raises(ValueError, match="more than 1 value per channel"):
        BatchNorm3d(4)(torch.randn(1, 4, 1, 1, 1).contiguous(memory_format=torch.channels_last_3d))


def test_fused_regression_kernel_rejects_malformed_inputs() -> None:
    from stereomamba.ops import cpp_kernel

    _require_cpp_kernel()
    U = torch.randn(1, 4, 3, 5)
    lower, upper = torch.tensor([0, 1, 2]), torch.tensor([1, 2, 3])
    w = torch.full((3,), 0.5)
    assert cpp_kernel.soft_argmin_cpp(U, lower, upper, w, w).shape == (1, 3, 5)
    with pytest.raises(RuntimeError, match="contiguous \\(b, d, R, W\\)"):
        cpp_kernel.soft_argmin_cpp(U[0], lower, upper, w, w)
    with pytest.raises(RuntimeError, match="tap out of range"):
        cpp_kernel.soft_argmin_cpp(U, lower, torch.tensor([1, 2, 4]), w, w)
    with pytest.raises(RuntimeError, match="weights must be"):
        cpp_kernel.soft_argmin_cpp(U, lower, upper, w.double(), w)
    with pytest.raises(RuntimeError, match="differ in length"):
        cpp_kernel.soft_argmin_cpp(U, lower, upper, w[:2], w[:2])
    columns = (torch.tensor([0, 4]), torch.tensor([1, 4]), torch.full((2,), 0.5), torch.full((2,), 0.5))
    assert cpp_kernel.soft_argmin_cpp(U, lower, upper, w, w, columns=columns).shape == (1, 3, 2)
    with pytest.raises(RuntimeError, match="column tap out of range"):
        cpp_kernel.soft_argmin_cpp(U, lower, upper, w, w, columns=(columns[0], torch.tensor([1, 5]), *columns[2:]))
    with pytest.raises(RuntimeError, match="column taps and weights differ"):
        cpp_kernel.soft_argmin_cpp(U, lower, upper, w, w, columns=(*columns[:2], w, w))


def test_folded_convolutions_and_row_kernels_reject_bad_geometry() -> None:
    from stereomamba.models import aggregation
    from stereomamba.ops import cpp_kernel

    with pytest.raises(ValueError, match="too small for kernel depth 5"):
        aggregation.conv3d_as_conv2d(torch.randn(1, 2, 3, 4, 4), torch.randn(2, 2, 5, 3, 3), None, (1, 1, 1), (0, 1, 1))
    with pytest.raises(ValueError, match="needs batch 1, one output channel"):
        aggregation.conv3d_one_output_as_conv2d(torch.randn(2, 2, 3, 4, 4), torch.randn(1, 2, 3, 3, 3), None,
                                                (1, 1, 1), (1, 1, 1))
    with pytest.raises(ValueError, match="no whole phases"):
        aggregation.conv_transpose3d_as_conv2d(torch.randn(1, 2, 3, 4, 4), torch.randn(2, 2, 3, 3, 3), None,
                                               (2, 2, 2), (1, 1, 1), (0, 0, 0))
    _require_cpp_kernel()
    rows, weight = torch.randn(10, 4), torch.ones(4)
    with pytest.raises(RuntimeError, match="weight must be a contiguous CPU vector of 4"):
        cpp_kernel.batch_norm_rows_cpp(rows, torch.ones(3), torch.zeros(4), 1e-5, torch.empty(10, 4))
    with pytest.raises(RuntimeError, match="output and input differ"):
        cpp_kernel.batch_norm_rows_cpp(rows, weight, torch.zeros(4), 1e-5, torch.empty(9, 4))
    with pytest.raises(RuntimeError, match="gradient and input shapes differ"):
        cpp_kernel.batch_norm_rows_grad_cpp(torch.randn(9, 4), rows, torch.zeros(4), torch.ones(4), weight, torch.zeros(4))
