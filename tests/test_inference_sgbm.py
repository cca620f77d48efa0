"""The sgbm baseline through the registry: geometry, holes, config, train-mode refusal."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from conftest import make_shifted_pair
from stereomamba.registry import create_model, list_models


def _normalised(img: np.ndarray, model) -> torch.Tensor:
    t = torch.from_numpy(img).permute(2, 0, 1)[None]
    mean = torch.tensor(model.config.mean).view(1, 3, 1, 1)
    std = torch.tensor(model.config.std).view(1, 3, 1, 1)
    return (t - mean) / std


def test_sgbm_is_registered_without_parameters():
    assert "sgbm" in list_models()
    model = create_model("sgbm")
    assert model.config.architecture == "sgbm" and model.config.max_disp == 192
    assert len(model.state_dict()) == 0 and sum(p.numel() for p in model.parameters()) == 0


def test_sgbm_recovers_a_constant_shift_and_marks_holes_zero():
    left, right = make_shifted_pair(48, 288, 7)
    model = create_model("sgbm").eval()
    disp = model(_normalised(left, model), _normalised(right, model))
    assert disp.shape == (1, 48, 288) and disp.dtype == torch.float32
    d = disp[0].numpy()
    # OpenCV cannot match the first numDisparities columns: they are holes, returned as 0
    assert (d[:, :192] == 0).all()
    matched = d[:, 192:][d[:, 192:] > 0]
    assert matched.size > 0.9 * d[:, 192:].size
    np.testing.assert_allclose(np.median(matched), 7.0)
    assert np.mean(np.abs(matched - 7.0) < 0.5) > 0.95
    assert (d >= 0).all()


def test_sgbm_config_fields_reach_opencv_and_are_validated():
    model = create_model("sgbm", max_disp=40, sgbm_block_size=7, sgbm_uniqueness_ratio=5)
    assert model.matcher.getNumDisparities() == 48  # rounded up to OpenCV's multiple of 16
    assert model.matcher.getBlockSize() == 7 and model.matcher.getP1() == 8 * 3 * 49
    assert model.matcher.getP2() == 32 * 3 * 49 and model.matcher.getUniquenessRatio() == 5
    with pytest.raises(ValueError, match="odd"):
        create_model("sgbm", sgbm_block_size=4)
    with pytest.raises(ValueError, match="sgbm_mode"):
        create_model("sgbm", sgbm_mode="fast")


def test_sgbm_batches_and_refuses_train_mode():
    left, right = make_shifted_pair(32, 224, 5)
    model = create_model("sgbm", max_disp=16).eval()
    lt, rt = _normalised(left, model), _normalised(right, model)
    both = model(torch.cat([lt, rt.flip(-1)]), torch.cat([rt, lt.flip(-1)]))
    assert both.shape == (2, 32, 224)
    np.testing.assert_array_equal(both[0].numpy(), model(lt, rt)[0].numpy())
    model.train()
    with pytest.raises(RuntimeError, match="nothing to train"):
        model(lt, rt)


def test_sgbm_rejects_images_narrower_than_its_search_range():
    model = create_model("sgbm").eval()  # 192 disparities
    narrow = torch.zeros(1, 3, 16, 192)
    with pytest.raises(ValueError, match="width 192 must exceed"):
        model(narrow, narrow)


def test_background_fill_takes_the_farther_neighbour_on_rows_then_columns():
    from stereomamba.models.sgbm import fill_holes_background

    sparse = np.array([[0, 5, 0, 0, 3, 0],
                       [0, 0, 0, 0, 0, 0],  # no match on the whole row: filled along the columns
                       [2, 0, 7, np.nan, 8, -1]], np.float32)
    expected = np.array([[5, 5, 3, 3, 3, 3],
                         [2, 2, 3, 3, 3, 3],
                         [2, 2, 7, 7, 8, 8]], np.float32)
    np.testing.assert_array_equal(fill_holes_background(sparse), expected)
    np.testing.assert_array_equal(fill_holes_background(np.zeros((3, 4))), np.zeros((3, 4)))
    with pytest.raises(ValueError, match="H×W"):
        fill_holes_background(np.zeros((1, 3, 4)))


def test_sgbm_filled_is_dense_and_keeps_every_sgbm_match():
    left, right = make_shifted_pair(48, 288, 7)
    sparse_model, dense_model = create_model("sgbm").eval(), create_model("sgbm-filled").eval()
    assert dense_model.config.sgbm_fill == "background" and "sgbm-filled" in list_models()
    lt, rt = _normalised(left, sparse_model), _normalised(right, sparse_model)
    sparse, dense = sparse_model(lt, rt)[0].numpy(), dense_model(lt, rt)[0].numpy()
    assert (dense > 0).all()
    matched = sparse > 0
    np.testing.assert_array_equal(dense[matched], sparse[matched])
    # the unmatched left border takes each row's first match
    first = sparse[np.arange(48), np.argmax(matched, axis=1)]
    np.testing.assert_array_equal(dense[:, 0], first)
    with pytest.raises(ValueError, match="sgbm_fill"):
        create_model("sgbm", sgbm_fill="nearest")


def test_sgbm_color_matches_a_texture_that_grayscale_cannot_see():
    # isoluminant texture: red and green vary, 0.299 R + 0.587 G stays 0.4, so the grey views are flat
    rng = np.random.default_rng(3)
    red = np.kron(rng.random((12, 75)), np.ones((4, 4)))[:, :300] * 0.6
    base = np.stack([red, (0.4 - 0.299 * red) / 0.587, np.zeros_like(red)], axis=-1).astype(np.float32)
    shift = 9
    left, right = base[:, :256], base[:, shift:shift + 256]  # left x sees right x - shift
    gray_model, color_model = create_model("sgbm", max_disp=32).eval(), create_model("sgbm", max_disp=32,
                                                                                        sgbm_color=True).eval()
    lt, rt = _normalised(left, gray_model), _normalised(right, gray_model)
    gray, color = gray_model(lt, rt)[0].numpy()[:, 40:], color_model(lt, rt)[0].numpy()[:, 40:]
    assert np.mean(np.abs(color - shift) < 0.5) > 0.9
    assert np.mean(np.abs(gray - shift) < 0.5) < 0.2


def test_sgbm_says_once_when_its_range_costs_half_the_image():
    import warnings

    import stereomamba

    model = stereomamba.create_model("sgbm", max_disp=64).eval()
    wide, narrow = torch.rand(1, 3, 32, 160), torch.rand(1, 3, 32, 96)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model(wide, wide)  # 64 of 160 columns: no warning
    with pytest.warns(UserWarning, match="the left 64 of these 96 columns get no match"):
        model(narrow, narrow)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model(narrow, narrow)  # said once per model
