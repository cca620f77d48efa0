"""Procedural pairs: exact geometry (warp test), occlusion, determinism, distributions."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stereomamba.data.synthetic import SyntheticStereo, make_pair, sample_disparity


def _warp_right_to_left(right: np.ndarray, disp: np.ndarray) -> np.ndarray:
    h, w = disp.shape
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    return cv2.remap(right, xs - disp, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def _comparable(pair) -> np.ndarray:
    """Non-occluded left pixels whose two bilinear neighbours in the right image show the same layer."""
    h, w = pair.disparity.shape
    xr = np.arange(w)[None, :] - pair.disparity
    x0 = np.floor(xr).astype(int)
    ok = ~pair.occluded & (x0 >= 0) & (x0 + 1 < w)
    ys = np.broadcast_to(np.arange(h)[:, None], (h, w))
    same = np.zeros_like(ok)
    same[ok] = ((pair.layer_right[ys[ok], x0[ok]] == pair.layer_left[ok])
                & (pair.layer_right[ys[ok], x0[ok] + 1] == pair.layer_left[ok]))
    return same


@pytest.mark.parametrize("seed", range(4))
def test_warping_right_by_gt_reproduces_left(seed):
    pair = make_pair(96, 192, seed, max_disp=48, photometric=False)
    mask = _comparable(pair)
    assert mask.mean() > 0.6
    err = np.abs(_warp_right_to_left(pair.right, pair.disparity) - pair.left).max(-1)[mask]
    # what remains is bilinear interpolation of band-limited textures (twice)
    assert err.mean() < 2e-3 and np.percentile(err, 99) < 0.015
    # the check has teeth: half a pixel of disparity error is clearly visible
    err_off = np.abs(_warp_right_to_left(pair.right, pair.disparity + 0.5) - pair.left).max(-1)[mask]
    assert err_off.mean() > 5 * err.mean() and err_off.mean() > 5e-4


def test_occlusion_is_where_the_right_view_shows_another_surface():
    for seed in range(4):
        pair = make_pair(96, 192, 10 + seed, max_disp=48, photometric=False)
        h, w = pair.disparity.shape
        xr = np.rint(np.arange(w)[None, :] - pair.disparity).astype(int)
        inside = (xr >= 0) & (xr < w)
        ys = np.broadcast_to(np.arange(h)[:, None], (h, w))
        seen = np.zeros_like(inside)
        seen[inside] = pair.layer_right[ys[inside], xr[inside]] == pair.layer_left[inside]
        # occluded pixels (inside the frame) almost never see their own layer, visible ones do
        occ_in = pair.occluded & inside
        if occ_in.sum() > 50:
            assert seen[occ_in].mean() < 0.1
        assert seen[~pair.occluded].mean() > 0.97
        # out-of-frame pixels are occluded
        assert pair.occluded[~inside].all()
        # the right disparity at the matched pixel agrees with the left one on visible pixels
        vis = ~pair.occluded & seen
        np.testing.assert_allclose(pair.disparity_right[ys[vis], xr[vis]], pair.disparity[vis], atol=0.6)


def test_disparity_range_and_dense():
    for seed in range(5):
        pair = make_pair(64, 128, seed, max_disp=40, min_disp=2)
        assert np.isfinite(pair.disparity).all()
        assert pair.disparity.min() >= 2 - 0.05 and pair.disparity.max() <= 40 + 0.05


def test_deterministic_per_index_and_seed():
    ds = SyntheticStereo(48, 96, length=5, seed=3, max_disp=24)
    a, b = ds[2], ds[2]
    assert a["name"] == b["name"]
    for key in ("left", "right", "disparity"):
        assert (a[key] == b[key]).all()
    assert not (ds[1]["left"] == a["left"]).all()
    other = SyntheticStereo(48, 96, length=5, seed=4, max_disp=24)
    assert not (other[2]["disparity"] == a["disparity"]).all()
    assert a["left"].shape == (3, 48, 96) and a["valid"].all() and a["left"].min() >= 0 and a["left"].max() <= 1


def test_photometric_trouble_breaks_exactness_only_when_enabled():
    clean = make_pair(96, 192, 5, max_disp=48, photometric=False)
    dirty = make_pair(96, 192, 5, max_disp=48, photometric=True)
    np.testing.assert_array_equal(clean.disparity, dirty.disparity)
    mask = _comparable(clean)
    err = np.abs(_warp_right_to_left(dirty.right, dirty.disparity) - dirty.left).max(-1)[mask]
    assert err.mean() > 0.01  # gains, vignetting, noise differ between the views


def test_distribution_is_a_parameter():
    rng = np.random.default_rng(0)
    uni = np.array([sample_disparity(rng, "uniform", 1, 100) for _ in range(4000)])
    inv = np.array([sample_disparity(rng, "inverse-depth", 1, 100) for _ in range(4000)])
    assert abs(np.median(uni) - 50.5) < 3
    # uniform in depth 1/d: the median disparity is 2 / (1 + 1/100) ~ 1.98
    assert abs(np.median(inv) - 2 / (1 + 1 / 100)) < 0.2
    with pytest.raises(ValueError, match="distribution"):
        SyntheticStereo(32, 32, 2, max_disp=16.0, distribution="gaussian")
    # and the pairs follow it: uniform in disparity vs uniform in depth (mostly far, small disparities)
    medians = {name: np.median([np.median(make_pair(48, 96, seed, 40.0, 1.0, name, photometric=False).disparity)
                                for seed in range(6)]) for name in ("uniform", "inverse-depth")}
    assert medians["inverse-depth"] < 0.5 * medians["uniform"]


@pytest.mark.parametrize("options, message", [
    ({"height": 4}, "height must be an integer >= 8"),
    ({"max_disp": 64.0}, "max_disp 64 must be below the image width 64"),
    ({"max_disp": float("inf")}, "max_disp must be a finite number"),
    ({"min_disp": 40.0, "max_disp": 30.0}, "need 0 < min_disp < max_disp"),
    ({"layers": (9, 3)}, "layers must be two integers 0 <= low <= high"),
    ({"layers": (-5, -1)}, "layers must be two integers"),
    ({"seed": -1}, r"seed must be an integer in 0\.\.4294967295"),
    # numpy reads a seed of 2**32 as the words (0, 1): sample 0 would be seed 0's sample 1
    ({"seed": 2**32}, "seed must be an integer in"),
    ({"length": 0}, "length must be an integer >= 1"),
])
def test_parameters_are_checked_when_the_set_is_made(options, message):
    with pytest.raises(ValueError, match=message):
        SyntheticStereo(**({"height": 32, "width": 64, "length": 2, "max_disp": 20.0} | options))
    if "length" not in options:  # make_pair applies the same checks
        with pytest.raises(ValueError, match=message):
            make_pair(**({"height": 32, "width": 64, "max_disp": 20.0} | options))


def test_curved_layer_inverse_mapping_is_finite_and_exact_where_monotone():
    # a paraboloid whose x-slope reaches 1 far outside its extent: Newton must neither diverge there
    # nor lose accuracy where x - d(x) is monotone
    from stereomamba.data.synthetic import Layer

    layer = Layer(c=30.0, a=0.0, b=0.0, q=20.0, x0=100.0, y0=50.0, r=80.0, shape="all")
    y = np.full(4001, 50.0)
    xr = np.linspace(-2000.0, 2000.0, 4001)
    x = layer.surface_x(xr, y)
    assert np.isfinite(x).all()
    # k = q / r^2: the slope 2 k (x - x0) stays below 0.5 for |x - x0| < 80
    inside = np.abs(x - layer.x0) < 80
    assert inside.sum() > 50
    np.testing.assert_allclose(x[inside] - layer.disparity(x[inside], y[inside]), xr[inside], atol=1e-6)
