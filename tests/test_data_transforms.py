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
    assert torch.equal(s["valid"][t:t + 8, l:l + 12], c["valid"])


def test_crop_larger_than_sample_pads_invalid():
    c = T.random_crop(_sample(10, 10), (16, 12), np.random.default_rng(0))
    assert c["left"].shape == (3, 16, 12)
    assert not c["valid"][10:].any() and (c["disparity"][:, 10:] == 0).all()


def test_color_augment_shared_vs_asymmetric():
    s = _sample()
    s["right"] = s["left"].clone()
    same = T.color_augment(s, np.random.default_rng(3), asymmetric=False)
    assert torch.equal(same["left"], same["right"]) and not torch.equal(same["left"], s["left"])
    asym = T.color_augment(s, np.random.default_rng(3), asymmetric=True)
    assert not torch.equal(asym["left"], asym["right"])
    assert torch.equal(asym["disparity"], s["disparity"])
    assert asym["left"].min() >= 0 and asym["left"].max() <= 1


def test_train_augment_reproducible_and_keyed_by_sample():
    a, b = T.TrainAugment((8, 8), seed=5), T.TrainAugment((8, 8), seed=5)
    s = _sample()
    assert torch.equal(a(s)["left"], b(s)["left"])
    # two workers' copies on their first call: different samples must not get the same change
    other = dict(s, name="y")
    assert not torch.equal(T.TrainAugment(None, seed=5)(s)["left"], T.TrainAugment(None, seed=5)(other)["left"])


def test_normalize_for_model_config():
    from stereomamba.config import ModelConfig

    cfg = ModelConfig(mean=(0.5339, 0.3666, 0.4537), std=(0.2006, 0.1978, 0.2128))
    img = torch.rand(3, 4, 4)
    assert torch.allclose(T.normalize_for(img, cfg)[1], (img[1] - 0.3666) / 0.1978)
    with pytest.raises(ValueError, match="mean/std"):
        T.normalize_for(img, object())
