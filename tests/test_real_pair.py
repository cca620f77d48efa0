"""A real pair on every machine: Middlebury 2014 *Motorcycle* (741x500, exact GT) from scikit-image.

Written as a Middlebury 2014 scene folder and read back through our reader, then predicted by the
bundled default model and by SGBM, all searching 0-96 px. This is the one check on real images
that does not need ../shared/data (whose pairs tests/test_data_shared.py and the README use).
"""

from __future__ import annotations

import numpy as np
import pytest

skdata = pytest.importorskip("skimage.data", reason="scikit-image (a dev dependency) ships the pair")


@pytest.fixture(scope="module")
def motorcycle(tmp_path_factory):
    from stereomamba.data import build_dataset
    from stereomamba.data.io import write_image, write_pfm

    left, right, gt = skdata.stereo_motorcycle()
    scene = tmp_path_factory.mktemp("middlebury") / "motorcycle"
    scene.mkdir()
    write_image(scene / "im0.png", left)
    write_image(scene / "im1.png", right)
    write_pfm(scene / "disp0GT.pfm", gt.astype(np.float32))
    return build_dataset("middlebury", scene.parent), (left, right, gt)


def _predict(name, sample, max_disp=96):
    """The model's prediction searching 0..max_disp (the bundled model's range, and enough for the
    pair's 60 px: SGBM's default 192 would leave the 192 left columns of 741 unmatched)."""
    from stereomamba.inference.predictor import Predictor, load_model_for_inference

    left, right = (sample[k].permute(1, 2, 0).numpy() for k in ("left", "right"))
    return Predictor(load_model_for_inference(name, max_disp=max_disp), device="cpu")(left, right)


def _bad3(pred, sample):
    valid = sample["valid"].numpy()
    return float((np.abs(pred - sample["disparity"].numpy())[valid] > 3).mean() * 100)


def test_middlebury_reader_returns_the_pair_and_its_unknown_pixels(motorcycle):
    dataset, (left, right, gt) = motorcycle
    sample = dataset[0]
    np.testing.assert_allclose(sample["left"].permute(1, 2, 0).numpy(), left / 255.0, atol=1e-6)
    np.testing.assert_allclose(sample["right"].permute(1, 2, 0).numpy(), right / 255.0, atol=1e-6)
    known = np.isfinite(gt)
    np.testing.assert_array_equal(sample["valid"].numpy(), known)  # inf in disp0GT.pfm = unknown
    np.testing.assert_array_equal(sample["disparity"].numpy()[known], gt[known])
    assert (sample["disparity"].numpy()[~known] == 0).all()


def test_sgbm_is_accurate_where_it_answers_and_filling_makes_it_dense(motorcycle):
    sample = motorcycle[0][0]
    sparse = _predict("sgbm", sample)
    valid = sample["valid"].numpy()
    answered = valid & (sparse > 0)
    density = answered.sum() / valid.sum()
    err = np.abs(sparse - sample["disparity"].numpy())[answered]
    # measured: 83.1 % dense, Bad3 6.3 % on those pixels (a broken input conversion gives ~10 % / ~80 %)
    assert 0.6 < density < 0.95 and (err > 3).mean() < 0.10
    dense = _predict("sgbm-filled", sample)
    assert (dense > 0).all()
    assert _bad3(dense, sample) < _bad3(sparse, sample)


def test_bundled_model_beats_sgbm_bad3_on_the_real_pair(motorcycle):
    sample = motorcycle[0][0]
    ours = _bad3(_predict("default", sample), sample)
    # measured with the stage-4 weights: 13.2 % against sgbm's 22.2 % (its holes count as errors,
    # as under every protocol). The hole-filled sgbm-filled reaches 10.3 %: the README says so.
    assert ours < _bad3(_predict("sgbm", sample), sample)
    assert ours < 16.0
