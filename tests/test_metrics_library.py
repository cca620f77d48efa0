"""Metrics against hand-computed numbers and, for SSIM, scikit-image."""

from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import make_shifted_pair
from stereomamba.metrics import (
    depth_from_disparity,
    depth_mae,
    disparity_metrics,
    group_of,
    psnr,
    psnr_paper,
    quantize_even,
    reconstruct_left,
    scared_paper_frame,
    ssim,
    ssim_global_paper,
    ssim_map,
    summarize,
    synthesize_right_paper,
)
from stereomamba.metrics.lpips_metric import lpips_unavailable_reason
from stereomamba.metrics.photometric import PAPER_C2


def test_epe_and_bad_rates_by_hand():
    pred = np.array([[1.0, 2.0], [3.0, 4.0]])
    gt = np.array([[1.0, 4.0], [0.0, 5.0]])  # (1,0) has no GT; errors 0, 2, 1
    m = disparity_metrics(pred, gt)
    assert m["epe"] == pytest.approx(1.0)
    assert m["bad1"] == pytest.approx(100 / 3)
    assert m["bad2"] == 0.0  # 2 is not > 2
    assert m["bad3"] == 0.0 and m["d1"] == 0.0
    assert m["valid_pixels"] == 3


def test_d1_needs_both_three_pixels_and_five_percent():
    gt = np.array([[100.0, 50.0]])
    pred = np.array([[104.0, 54.0]])  # both err 4 px; 4 < 5 (5 % of 100) but 4 > 2.5
    m = disparity_metrics(pred, gt)
    assert m["bad3"] == 100.0
    assert m["d1"] == 50.0


def test_valid_range_excludes_max_disp_and_invalid_predictions_count_as_zero():
    gt = np.array([[192.0, 191.5, 10.0, np.inf]])
    pred = np.array([[0.0, 191.5, np.nan, 3.0]])  # NaN -> 0, error 10
    m = disparity_metrics(pred, gt, max_disp=192)
    assert m["valid_pixels"] == 2
    assert m["epe"] == pytest.approx(5.0)
    assert m["bad5"] == 50.0


def test_mask_and_shape_errors():
    gt = np.array([[2.0, 4.0]])
    m = disparity_metrics(np.array([[2.0, 0.0]]), gt, mask=np.array([[True, False]]))
    assert m["epe"] == 0.0 and m["valid_pixels"] == 1
    with pytest.raises(ValueError, match="prediction shape"):
        disparity_metrics(np.zeros((2, 3)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="H x W"):
        disparity_metrics(np.zeros((1, 2, 3)), np.zeros((1, 2, 3)))
    assert math.isnan(disparity_metrics(np.ones((2, 2)), np.zeros((2, 2)))["epe"])


def test_depth_from_disparity_and_mae_by_hand():
    depth = depth_from_disparity(np.array([[10.0, 0.0, -1.0, 20.0]]), fx=1000.0, baseline=5.0)
    np.testing.assert_allclose(depth, [[500.0, 0.0, 0.0, 250.0]])
    assert depth_from_disparity(np.array([[10.0]]), 1000.0, 5.0, doffs=10.0)[0, 0] == pytest.approx(250.0)
    assert depth_mae(np.array([[1.0, 5.0]]), np.array([[2.0, 1.0]]), np.array([[True, True]])) == 2.5
    with pytest.raises(ValueError, match="must be positive"):
        depth_from_disparity(np.ones((1, 1)), 0.0, 1.0)


def test_scared_frame_depth_and_skip_rule():
    fx, b = 1000.0, 4.0
    gt = np.zeros((10, 10))
    gt[0, :] = 20.0  # 10 % of the pixels have GT: kept
    gt[1, 0] = 400.0  # beyond max_disp: no disparity metric, but still in the depth MAE
    pred = np.full((10, 10), 25.0)
    m = scared_paper_frame(pred, gt, fx, b)
    assert m is not None
    # depth: gt 4000/20 = 200 mm vs 4000/25 = 160 mm on 10 pixels; 10 mm vs 160 mm on one
    assert m["depth_mae"] == pytest.approx((10 * 40.0 + 150.0) / 11)
    assert m["epe"] == pytest.approx(5.0) and m["valid_pixels"] == 10
    assert m["gt_fraction"] == pytest.approx(0.11)
    gt[1, 0] = 0.0
    gt[0, 0] = 0.0  # 9 %: skipped
    assert scared_paper_frame(pred, gt, fx, b) is None


def test_summary_overall_over_images_vs_unweighted_group_means():
    rows = [{"group": "a", "epe": 1.0}, {"group": "a", "epe": 3.0}, {"group": "b", "epe": 10.0},
            {"group": "b", "epe": float("nan")}]
    by_images = summarize(rows, ["epe"], overall="images")
    assert by_images["overall"]["epe"] == pytest.approx(14 / 3)
    assert by_images["groups"]["a"]["epe"] == 2.0 and by_images["groups"]["b"]["frames"] == 2
    by_groups = summarize(rows, ["epe"], overall="groups")
    assert by_groups["overall"]["epe"] == pytest.approx(6.0)


def test_summary_over_datasets_averages_keyframe_means_per_dataset():
    # the SCARED challenge: per keyframe, then per dataset, then over datasets
    rows = [{"group": "dataset_8/keyframe_0", "depth_mae": 1.0}, {"group": "dataset_8/keyframe_0", "depth_mae": 3.0},
            {"group": "dataset_8/keyframe_1", "depth_mae": 6.0}, {"group": "dataset_9/keyframe_0", "depth_mae": 10.0}]
    s = summarize(rows, ["depth_mae"], overall="datasets")
    assert s["datasets"]["dataset_8"] == {"keyframes": 2, "frames": 3, "depth_mae": 4.0}  # (2 + 6) / 2
    assert s["datasets"]["dataset_9"]["depth_mae"] == 10.0
    assert s["overall"]["depth_mae"] == pytest.approx(7.0)  # frames: 5.0, keyframes: 6.0
    with pytest.raises(ValueError, match="datasets"):
        summarize(rows, ["depth_mae"], overall="frames")


def test_group_of_names():
    assert group_of("test_data/dataset_8/keyframe_3/data/000012") == "dataset_8/keyframe_3"
    assert group_of("dataset9/keyframe_0/000001") == "dataset_9/keyframe_0"
    assert group_of("seq1/000010") == "seq1" and group_of("im0") == ""


def test_ssim_matches_scikit_image():
    skimage_metrics = pytest.importorskip("skimage.metrics")
    rng = np.random.default_rng(3)
    a = rng.random((40, 50, 3))
    b = np.clip(a + 0.1 * rng.standard_normal(a.shape), 0, 1)
    ref, ref_map = skimage_metrics.structural_similarity(
        a, b, channel_axis=2, gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1.0,
        full=True)
    assert ssim(a, b) == pytest.approx(ref, abs=1e-9)
    np.testing.assert_allclose(ssim_map(a, b), ref_map.mean(axis=2), atol=1e-9)
    mask = rng.random((40, 50)) > 0.5
    interior = np.zeros_like(mask)
    interior[5:-5, 5:-5] = True
    assert ssim(a, b, mask=mask) == pytest.approx(ref_map.mean(axis=2)[mask & interior].mean(), abs=1e-9)
    assert ssim(a, a) == pytest.approx(1.0)


def test_psnr_standard_and_paper_by_hand():
    a, b = np.zeros((4, 4, 3)), np.full((4, 4, 3), 0.1)
    assert psnr(a, b) == pytest.approx(20.0)
    # [-1, 1] scaling: difference 0.2, MSE 0.04 -> 20 log10(5) = 20 - 6.02 dB
    assert psnr_paper(2 * a - 1, 2 * b - 1) == pytest.approx(20 * math.log10(5))
    mask = np.zeros((4, 4), dtype=bool)
    mask[0, 0] = True
    c = b.copy()
    c[1:, :] = 0.0
    # a quarter of the pixels differ by 0.1: MSE 0.0025 over the image, 0.01 on the masked pixel
    assert psnr(a, c) == pytest.approx(10 * math.log10(1 / 0.0025))
    assert psnr(a, c, mask=mask) == pytest.approx(20.0)
    assert psnr(a, a) == float("inf")


def test_global_ssim_by_hand():
    a = np.array([-1.0, 1.0]).reshape(1, 2, 1)
    b = 0.5 * a  # means 0, std 1 and 0.5, covariance 0.5: luminance 1, structure 1
    assert ssim_global_paper(a, b) == pytest.approx((1 + PAPER_C2) / (1.25 + PAPER_C2))
    assert ssim_global_paper(a, a) == pytest.approx(1.0)


def test_global_ssim_structure_term_uses_c3_of_the_spec():
    # anti-correlated low-contrast images: means 0, std e each, covariance -e^2. With the spec's
    # C3 = (C2/2)^2 = 2.025e-7 the structure term is (-1e-6 + C3) / (1e-6 + C3) = -0.66320...;
    # the textbook C3 = C2/2 would give +0.9956
    e = 1e-3
    a = np.array([-e, e]).reshape(1, 2, 1)
    c3 = (0.03**2 / 2) ** 2
    contrast = (2 * e * e + 0.03**2) / (2 * e * e + 0.03**2)
    expected = 1.0 * contrast * (-e * e + c3) / (e * e + c3)
    assert expected == pytest.approx(-0.663201663, rel=1e-6)
    assert ssim_global_paper(a, -a) == pytest.approx(expected, rel=1e-9)


def test_reconstruct_left_integer_and_fractional_shift():
    left, right = make_shifted_pair(8, 32, 6)
    left_hat, inside = reconstruct_left(right, np.full((8, 32), 6.0))
    assert not inside[:, :6].any() and inside[:, 6:].all()
    np.testing.assert_allclose(left_hat[:, 6:], left[:, 6:], atol=1e-6)
    ramp = np.tile(np.arange(10, dtype=np.float64), (2, 1))[..., None]
    half, inside = reconstruct_left(ramp, np.full((2, 10), 0.5))
    np.testing.assert_allclose(half[0, 1:, 0], np.arange(1, 10) - 0.5)
    assert not inside[0, 0]


def test_paper_synthesis_samples_left_at_x_plus_d():
    left, right = make_shifted_pair(8, 32, 6)
    right_hat = synthesize_right_paper(left, np.full((8, 32), 6.0))
    np.testing.assert_allclose(right_hat[:, :26], right[:, :26], atol=1e-6)
    assert (right_hat[:, 27:] == 0).all()  # beyond the image: zero padding, no mask


def test_quantize_even():
    np.testing.assert_array_equal(quantize_even(np.array([0.5, 1.9, 2.0, 3.99, 5.1])), [0, 0, 2, 2, 4])


def test_lpips_reports_why_it_is_unavailable():
    reason = lpips_unavailable_reason("vgg")
    try:
        import lpips  # noqa: F401
        import torchvision  # noqa: F401
    except ImportError:
        assert reason is not None and "not installed" in reason
    with pytest.raises(ValueError, match="LPIPS network"):
        lpips_unavailable_reason("squeeze-net")


@pytest.fixture
def stand_in_lpips(monkeypatch, tmp_path):
    """An ``lpips`` package whose LPIPS is the channel-mean |a - b| (a map with spatial=True, its
    mean otherwise), and a torchvision trunk file, so that our wiring runs without the weights."""
    import sys
    import types

    import torch

    class LPIPS(torch.nn.Module):
        def __init__(self, net="alex", spatial=False, verbose=True):
            super().__init__()
            self.spatial = spatial

        def forward(self, a, b):
            dist = (a - b).abs().mean(1, keepdim=True)
            return dist if self.spatial else dist.mean((2, 3), keepdim=True)

    monkeypatch.setitem(sys.modules, "lpips", types.SimpleNamespace(LPIPS=LPIPS))
    monkeypatch.setitem(sys.modules, "torchvision", types.ModuleType("torchvision"))
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "alexnet-owt-7be5be79.pth").write_bytes(b"")
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path))


def test_masked_lpips_averages_only_the_valid_pixels(stand_in_lpips):
    from stereomamba.metrics.lpips_metric import load_lpips
    from stereomamba.metrics.protocols import photometric_frame

    distance = load_lpips("alex")
    a = np.zeros((4, 6, 3))
    b = a.copy()
    b[:, :2] = 0.6  # differs only in the two left columns
    assert distance(a, b) == pytest.approx(0.2)
    mask = np.ones((4, 6), bool)
    mask[:, :2] = False
    assert distance(a, b, mask=mask) == 0.0
    assert distance(a, b, mask=~mask) == pytest.approx(0.6)
    with pytest.raises(ValueError, match="mask shape"):
        distance(a, b, mask=mask[:2])
    # the standard photometric protocol: left columns whose source leaves the image are excluded
    # (they are also filled with the target), so LPIPS covers only reconstructed pixels
    g = np.random.default_rng(0)
    right = g.random((12, 24, 3))  # SSIM needs rows and columns 5 px from the border
    left = np.zeros_like(right)
    left[:, 3:] = right[:, :-3]  # left(x) = right(x - 3)
    out = photometric_frame(left, right, np.full((12, 24), 3.0), lpips_fn=distance)
    assert out["valid_fraction"] == pytest.approx(21 / 24) and out["lpips"] == pytest.approx(0.0, abs=1e-12)
    wrong = photometric_frame(left, right, np.full((12, 24), 1.0), lpips_fn=distance)
    assert wrong["lpips"] > 0.1
