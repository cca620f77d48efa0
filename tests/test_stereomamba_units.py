"""Building blocks of StereoMamba against independent, written-out references (float64 loops)."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from stereomamba.models.cross_attention import CrossMamba2
from stereomamba.models.fusion import PaperMFF, ReleaseMFF
from stereomamba.models.stereomamba import StereoMamba
from stereomamba.models.vmamba import SS2D, DropPath, VMambaBackbone
from stereomamba.registry import create_model, model_config


def _randomise(module: torch.nn.Module, seed: int = 0) -> None:
    """Weights of a realistic scale, and A_log spread over A in [-16, -1] as in the fixtures."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            if name.endswith("A_log"):
                p.copy_(torch.log(1 + 15 * torch.rand(p.shape, generator=g, dtype=p.dtype)))
            elif p.ndim == 1:
                p.copy_(1 + 0.1 * torch.randn(p.shape, generator=g, dtype=p.dtype) if name.endswith("weight")
                        else 0.1 * torch.randn(p.shape, generator=g, dtype=p.dtype))
            else:
                p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype) / math.sqrt(p[0].numel()))


def scan_orders(h: int, w: int) -> list[list[int]]:
    """Raster indices visited by VMamba's four directions, written out position by position."""
    row = [y * w + x for y in range(h) for x in range(w)]
    col = [y * w + x for x in range(w) for y in range(h)]
    return [row, col, row[::-1], col[::-1]]


def ss2d_reference(m: SS2D, x: torch.Tensor) -> torch.Tensor:
    """SS2D by its definition: per direction, per channel, one state update per visited pixel."""
    b, h, w, _ = x.shape
    d, n, r = m.d_inner, m.d_state, m.dt_rank
    xz = x @ m.in_proj.weight.T
    xi, z = xz[..., :d], F.silu(xz[..., d:])
    xi = F.silu(m.dwconv(xi.permute(0, 3, 1, 2)))  # (b, d, h, w)
    flat = xi.reshape(b, d, h * w)
    xw = m.x_proj_weight.view(4, r + 2 * n, d)
    dtw = m.dt_proj_weight.view(4, d, r)
    a = -torch.exp(m.A_log).view(4, d, n)
    out = torch.zeros(b, d, h * w, dtype=x.dtype)
    for k, order in enumerate(scan_orders(h, w)):
        state = torch.zeros(b, d, n, dtype=x.dtype)
        for pos in order:
            u = flat[:, :, pos]  # (b, d)
            proj = u @ xw[k].T  # (b, R + 2N)
            dt = F.softplus(proj[:, :r] @ dtw[k].T + m.dt_bias[k])  # (b, d)
            bk, ck = proj[:, r:r + n], proj[:, r + n:]
            state = torch.exp(dt[..., None] * a[k]) * state + (dt * u)[..., None] * bk[:, None, :]
            out[:, :, pos] += (state * ck[:, None, :]).sum(-1) + m.D.view(4, d)[k] * u
    y = m.out_norm(out.transpose(1, 2)).view(b, h, w, d)
    return (y * z) @ m.out_proj.weight.T


def test_ss2d_matches_the_written_out_four_direction_scan():
    torch.manual_seed(0)
    m = SS2D(dim=6, d_state=3, ssm_ratio=2.0).double()
    _randomise(m)
    x = torch.randn(2, 3, 5, 6, dtype=torch.float64)
    want = ss2d_reference(m, x)
    torch.testing.assert_close(m(x), want, rtol=1e-9, atol=1e-10)  # autograd path: one batched scan
    with torch.no_grad():  # inference path: one direction at a time
        torch.testing.assert_close(m(x), want, rtol=1e-9, atol=1e-10)


def cross_reference(m: CrossMamba2, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mamba-2 cross wiring token by token: own dt and C, the other view's x and B."""
    d, n, hd, nh = m.d_inner, m.d_state, m.headdim, m.nheads
    k = m.conv1d.kernel_size[0]

    def project(tokens: torch.Tensor, conv: bool):  # type: ignore[no-untyped-def]
        p = tokens @ m.in_proj.weight.T
        z, xbc, dt = p[..., :d], p[..., d:2 * d + 2 * n], p[..., 2 * d + 2 * n:]
        if conv:
            w = m.conv1d.weight[:, 0, :]  # (channels, k): tap j multiplies token t - (k - 1) + j
            padded = F.pad(xbc, (0, 0, k - 1, 0))
            xbc = F.silu(sum(padded[:, j:j + xbc.shape[1]] * w[:, j] for j in range(k)) + m.conv1d.bias)
        return z, xbc[..., :d], xbc[..., d:d + n], xbc[..., d + n:], F.softplus(dt + m.dt_bias)

    def ssm(x, bmat, cmat, dt, z):  # type: ignore[no-untyped-def]
        b, length, _ = x.shape
        a = -torch.exp(m.A_log)
        xh = x.view(b, length, nh, hd)
        state = torch.zeros(b, nh, hd, n, dtype=x.dtype)
        ys = []
        for t in range(length):
            decay = torch.exp(dt[:, t] * a)  # (b, heads)
            state = decay[..., None, None] * state + (dt[:, t, :, None] * xh[:, t])[..., None] * bmat[:, t, None, None]
            ys.append((state * cmat[:, t, None, None]).sum(-1) + m.D[:, None] * xh[:, t])
        y = torch.stack(ys, 1).reshape(b, length, d) * F.silu(z)
        y = y / torch.sqrt(y.pow(2).mean(-1, keepdim=True) + 1e-5) * m.norm.weight
        return y @ m.out_proj.weight.T

    zl, xl, bl, cl, dtl = project(left, True)
    zr, xr, br, cr, dtr = project(right, not m.right_view_skips_conv)
    return ssm(xr, br, cl, dtl, zl), ssm(xl, bl, cr, dtr, zr)


@pytest.mark.parametrize("autograd", [True, False])  # without autograd the causal conv runs as a 2D one
@pytest.mark.parametrize("quirk", [False, True])
def test_cross_block_matches_the_token_loop(quirk, autograd):
    torch.manual_seed(0)
    m = CrossMamba2(d_model=8, d_state=3, headdim=4, expand=2, d_conv=4, chunk_size=4,
                    right_view_skips_conv=quirk).double()
    _randomise(m)
    left, right = torch.randn(2, 11, 8, dtype=torch.float64), torch.randn(2, 11, 8, dtype=torch.float64)
    with torch.set_grad_enabled(autograd):
        got = m(left, right)
    want = cross_reference(m, left, right)
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w, rtol=1e-9, atol=1e-10)


def test_cross_block_output_at_t_ignores_later_tokens():
    """Causal in raster order: changing the last tokens leaves earlier outputs untouched."""
    torch.manual_seed(0)
    m = CrossMamba2(d_model=8, d_state=4, headdim=4, chunk_size=3).double()
    left, right = torch.randn(1, 9, 8, dtype=torch.float64), torch.randn(1, 9, 8, dtype=torch.float64)
    out_l, out_r = m(left, right)
    left2, right2 = left.clone(), right.clone()
    left2[:, 6:] += 1.0
    right2[:, 6:] -= 1.0
    out_l2, out_r2 = m(left2, right2)
    torch.testing.assert_close(out_l2[:, :6], out_l[:, :6])
    torch.testing.assert_close(out_r2[:, :6], out_r[:, :6])
    assert not torch.allclose(out_l2[:, 6:], out_l[:, 6:])


def test_drop_path_is_identity_in_eval_and_unbiased_in_train():
    dp = DropPath(0.25)
    x = torch.ones(4000, 3, dtype=torch.float64)
    assert torch.equal(dp.eval()(x), x)
    y = dp.train()(x)
    kept = (y[:, 0] != 0).float()
    assert set(torch.unique(y).tolist()) <= {0.0, 1 / 0.75}
    assert torch.equal(y[:, 0], y[:, 2])  # a whole sample is dropped or kept
    assert abs(float(kept.mean()) - 0.75) < 0.03
    with pytest.raises(ValueError, match="drop-path rate"):
        DropPath(1.0)


def test_drop_path_rate_rises_linearly_over_all_blocks():
    backbone = VMambaBackbone((2, 2, 9, 2), (8, 16, 32, 64), d_state=2, drop_path_rate=0.1)
    rates = [blk.drop_path.rate for st in backbone.stages for blk in st.blocks]
    assert rates == pytest.approx([0.1 * i / 14 for i in range(15)])


def test_backbone_hands_on_features_after_each_downsample():
    backbone = VMambaBackbone((1, 1, 1, 1), (8, 16, 32, 64), d_state=2)
    feats = backbone(torch.randn(1, 3, 64, 96))
    assert [tuple(f.shape) for f in feats] == [(1, 8, 12, 16), (1, 4, 6, 32), (1, 2, 3, 64), (1, 2, 3, 64)]


def test_paper_mff_concatenates_in_the_specified_order():
    """mff = ReLU(conv(cat[u1, u0])): zeroing f[1] must leave exactly the u0 half of the input."""
    mff = PaperMFF((16, 32, 64, 64), out_channels=8)
    feats = [torch.randn(1, 8, 12, 16), torch.randn(1, 4, 6, 32), torch.randn(1, 2, 3, 64), torch.randn(1, 2, 3, 64)]
    out = mff(feats)
    assert out.shape == (1, 16, 24, 8)
    with torch.no_grad():
        mff.fuse_out.weight[:, 8:] = 0  # the u0 half
    bchw = [f.permute(0, 3, 1, 2) for f in feats]
    u1 = F.relu(mff.upsample_f1(bchw[1]))
    want = F.relu(F.conv2d(u1, mff.fuse_out.weight[:, :8], mff.fuse_out.bias, padding=1))
    torch.testing.assert_close(mff(feats), want.permute(0, 2, 3, 1))


def test_release_mff_shared_upsample_is_one_module():
    shared = ReleaseMFF((16, 32, 32), out_channels=12, branch_channels=4, shared_upsample=True)
    separate = ReleaseMFF((16, 32, 32), out_channels=12, branch_channels=4, shared_upsample=False)
    n = sum(p.numel() for p in separate.parameters()) - sum(p.numel() for p in shared.parameters())
    assert n == 32 * 4 * 4 * 4 + 4
    with pytest.raises(ValueError, match="equal width"):
        ReleaseMFF((16, 32, 48), out_channels=12, shared_upsample=True)


def test_model_pads_and_crops_back():
    """An odd-sized pair gives exactly the crop of the explicitly padded pair's output."""
    torch.manual_seed(0)
    model = create_model("stereomamba-tiny").eval()
    left, right = torch.randn(1, 3, 45, 70), torch.randn(1, 3, 45, 70)
    with torch.no_grad():
        disp = model(left, right)
        padded = model(F.pad(left, (0, 26, 0, 19), mode="replicate"), F.pad(right, (0, 26, 0, 19), mode="replicate"))
    assert disp.shape == (1, 45, 70)
    torch.testing.assert_close(disp, padded[:, :45, :70])


def test_per_view_batchnorm_left_features_ignore_the_right_view():
    """Release-form BN sees each view alone: the left output does not depend on the right image."""
    torch.manual_seed(0)
    cfg = model_config("stereomamba-release", depths=(1, 1, 1), dims=(8, 16, 32), d_state=2, fusion_channels=32,
                       fusion_branch_channels=8, cross_d_model=32, num_groups=8, max_disp=32, agg_channels=4,
                       drop_path_rate=0.0)
    model = StereoMamba(cfg).train()
    left = torch.randn(1, 3, 64, 64)
    with torch.no_grad():
        f1 = model.extract(left, torch.randn(1, 3, 64, 64)).fused_left
        f2 = model.extract(left, 5 + 3 * torch.randn(1, 3, 64, 64)).fused_left
    torch.testing.assert_close(f1, f2)


def test_invalid_configs_are_rejected():
    with pytest.raises(ValueError, match="max_disp"):
        create_model("stereomamba-tiny", max_disp=50)
    with pytest.raises(ValueError, match="num_groups"):
        create_model("stereomamba-tiny", num_groups=7)
    with pytest.raises(ValueError, match="4-stage"):
        create_model("stereomamba-tiny", depths=(1, 1, 1), dims=(16, 32, 64))


def test_frugal_eval_head_path_equals_the_plain_computation():
    """The eval pass frees each stage early and regresses tile by tile; the result must equal the
    head's stages run one after another and the plain (whole-volume) trilinear regression."""
    from stereomamba.models.aggregation import build_gwc_volume, regress_disparity

    torch.manual_seed(0)
    model = create_model("stereomamba-tiny").eval()
    head = model.head
    left, right = torch.randn(1, 3, 64, 96), torch.randn(1, 3, 64, 96)
    with torch.no_grad():
        feats = model.extract(left, right)
        cost = head.dres0(build_gwc_volume(feats.final_left, feats.final_right, model.levels,
                                           model.config.num_groups))
        cost = head.dres1(cost) + cost
        for i in range(head.num_hourglasses):
            cost = getattr(head, f"dres{i + 2}")(cost)
        want = regress_disparity(getattr(head, f"classif{head.num_hourglasses}")(cost), head.max_disp, (64, 96))
        got = model(left, right)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-4)


def test_bf16_autocast_trains_and_returns_float32_maps():
    """Mixed precision (the trainer's amp option): scans stay in float32, maps come back finite."""
    torch.manual_seed(0)
    model = create_model("stereomamba-tiny").train()
    left, right = torch.randn(1, 3, 64, 96), torch.randn(1, 3, 64, 96)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        maps = model(left, right)
    assert all(m.dtype == torch.float32 and bool(torch.isfinite(m).all()) for m in maps)
    sum(m.mean() for m in maps).backward()
    assert all(p.grad is not None and bool(torch.isfinite(p.grad).all()) for p in model.parameters())
