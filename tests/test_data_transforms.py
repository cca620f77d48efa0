"""Normalisation and augmentation on sample dicts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stereomamba.data import transforms as T


def _sample(h=20, w=30):
    g = torch.Generator().manual_seed(0)
    disp = torch.rand(h, w, generator=g) * 10
    return {"left": torch.rand(3, h, w, generator=g), "right": torch.rand(3, h, w, generator=g),
            "disparity": disp, "valid": disp > 1, "name": "x"}


def test_normalize_round_trip_and_values():
    img = torch.rand(2, 3, 4, 5)
    mean, std = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
    out = T.normalize(img, mean, std)
    assert torch.allclose(out[1, 2], (img[1, 2] - 0.406) / 0.225)
    assert torch.allclose(T.denormalize(out, mean, std), img, atol=1e-6)
    with pytest.raises(ValueError, match="3 values"):
        T.normalize(img, (0.5, 0.5), std)


def test_random_crop_keeps_alignment():
    s = _sample()
    c = T.random_crop(s, (8, 12), np.random.default_rng(1))
    assert c["left"].shape == (3, 8, 12) and c["disparity"].shape == (8, 12)
    # find the window in the original: the disparity patch must appear there, aligned with the images
    found = [(t, l) for t in range(13) for l in range(19) if torch.equal(s["disparity"][t:t + 8, l:l + 12], c["disparity"])]
    assert len(found) == 1
    t, l = found[0]
    assert torch.equal(s["left"][:, t:t + 8, l:l + 12], c["left"])
    assert torch.equal(s["right"][:, t:t + 8, l:l + 12], c["right"])
    assert torch.equal(s["valid"][t:t + 8, l:l + 12], c["valid"])


def test_crop_larger_than_sample_pads_invalid():
    c = T.random_crop(_sample(10, 10), (16, 12), np.random.default_rng(0))
    assert c["left"].shape == (3, 16, 12)
    assert not c["valid"][10:].any() and (c["disparity"][:, 10:] == 0).all()


def test_crop_without_padding_refuses_a_small_sample():
    with pytest.raises(ValueError, match="smaller than the crop 16x12"):
        T.random_crop(_sample(10, 10), (16, 12), np.random.default_rng(0), pad=False)


def test_photometric_jitter_matches_its_formula():
    img = torch.rand(3, 5, 7, generator=torch.Generator().manual_seed(2))
    rng = np.random.default_rng(9)
    brightness, contrast, gamma = rng.uniform(0.8, 1.2, size=3)
    gain = rng.uniform(0.95, 1.05, size=3)
    ref = np.clip(((img.numpy() - img.numpy().mean()) * contrast + img.numpy().mean()) * brightness
                  * gain[:, None, None], 0, 1) ** gamma
    got = T.photometric_jitter(img, np.random.default_rng(9))
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-5, atol=1e-6)


def test_jitter_views_shared_vs_asymmetric_and_keyed():
    s = _sample()
    s["right"] = s["left"].clone()
    same = T.jitter_views(s, (5, 0, 3), asymmetric=False)
    assert torch.equal(same["left"], same["right"]) and not torch.equal(same["left"], s["left"])
    asym = T.jitter_views(s, (5, 0, 3), asymmetric=True)
    assert torch.equal(asym["left"], same["left"]) and not torch.equal(asym["left"], asym["right"])
    assert torch.equal(asym["disparity"], s["disparity"])
    # the key alone decides: the same key repeats, another epoch or index draws anew
    assert torch.equal(T.jitter_views(s, (5, 0, 3))["right"], asym["right"])
    assert not torch.equal(T.jitter_views(s, (5, 1, 3))["left"], asym["left"])
    assert not torch.equal(T.jitter_views(s, (5, 0, 4))["left"], asym["left"])


def test_normalize_for_model_config():
    from stereomamba.config import ModelConfig

    cfg = ModelConfig(mean=(0.5339, 0.3666, 0.4537), std=(0.2006, 0.1978, 0.2128))
    img = torch.rand(3, 4, 4)
    assert torch.allclose(T.normalize_for(img, cfg)[1], (img[1] - 0.3666) / 0.1978)
    with pytest.raises(ValueError, match="mean/std"):
        T.normalize_for(img, object())
