"""Predict / benchmark with a small learned model and with weights in our format."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from conftest import make_shifted_pair
from stereomamba.checkpoint import save_model
from stereomamba.cli.main import main
from stereomamba.data.io import read_pfm, write_image
from stereomamba.inference.predictor import Predictor, load_model_for_inference
from stereomamba.registry import create_model


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    torch.manual_seed(0)
    directory = tmp_path_factory.mktemp("tiny")
    save_model(create_model("stereomamba-tiny").eval(), directory)
    return directory


def test_predict_with_weights_dir_matches_the_model_run_by_hand(tmp_path, tiny_dir):
    left, right = make_shifted_pair(37, 75, 3)  # not a multiple of the network's 32
    write_image(tmp_path / "l.png", left)
    write_image(tmp_path / "r.png", right)
    rc = main(["predict", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--weights", str(tiny_dir),
               "--device", "cpu", "--out", str(tmp_path / "o")])
    assert rc == 0
    disp = read_pfm(tmp_path / "o" / "l_disp.pfm")
    from stereomamba.checkpoint import load_model
    from stereomamba.data.io import read_image
    from stereomamba.data.transforms import normalize

    model = load_model(tiny_dir)
    cfg = model.config
    lt = normalize(torch.from_numpy(read_image(tmp_path / "l.png")).permute(2, 0, 1)[None], cfg.mean, cfg.std)
    rt = normalize(torch.from_numpy(read_image(tmp_path / "r.png")).permute(2, 0, 1)[None], cfg.mean, cfg.std)
    with torch.inference_mode():
        expected = model(lt, rt)[0].numpy()
    assert disp.shape == (37, 75)
    np.testing.assert_allclose(disp, expected, rtol=1e-5, atol=1e-5)
    assert json.loads((tmp_path / "o" / "predict.json").read_text())["architecture"] == cfg.architecture


def test_max_disp_rebuilds_the_model_with_the_same_weights(tiny_dir):
    model = load_model_for_inference(weights=tiny_dir, max_disp=32)
    assert model.config.max_disp == 32
    base = load_model_for_inference(weights=tiny_dir)
    shared = set(model.state_dict()) & set(base.state_dict())
    assert shared == set(base.state_dict())
    assert all(torch.equal(model.state_dict()[k], base.state_dict()[k]) for k in shared)
    with pytest.raises(ValueError, match="exactly one"):
        load_model_for_inference()
    with pytest.raises(FileNotFoundError, match="not a directory"):
        load_model_for_inference(weights=tiny_dir / "nope")


def test_bf16_and_scale_keep_full_resolution_float32(tiny_dir):
    left, right = make_shifted_pair(64, 96, 4)
    model = load_model_for_inference(weights=tiny_dir)
    full = Predictor(model, "cpu")(left, right)
    bf16 = Predictor(model, "cpu", dtype="bf16")(left, right)
    half = Predictor(model, "cpu", scale=0.5)(left, right)
    assert full.dtype == bf16.dtype == half.dtype == np.float32
    assert full.shape == bf16.shape == half.shape == (64, 96)
    assert np.abs(bf16 - full).mean() < 0.05 * model.config.max_disp
    with pytest.raises(ValueError, match="--dtype"):
        Predictor(model, "cpu", dtype="int8")


def test_benchmark_cli_with_a_learned_model_and_sgbm(tmp_path):
    out = tmp_path / "b.json"
    assert main(["benchmark", "--model", "stereomamba-tiny", "--model", "sgbm", "--size", "64x96", "--runs", "2",
                 "--warmup", "1", "--device", "cpu", "--max-disp", "48", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert [r["model"] for r in rows] == ["stereomamba-tiny", "sgbm"]
    assert rows[0]["parameters"] > 0 and rows[1]["parameters"] == 0


def test_a_run_without_a_best_checkpoint_points_to_latest(tmp_path, capsys):
    from stereomamba.inference.predictor import load_model_for_inference

    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "latest").write_text("step_000045\n")
    with pytest.raises(FileNotFoundError, match=r"no best checkpoint yet .* use .*checkpoints/latest"):
        load_model_for_inference(weights=tmp_path / "checkpoints" / "best")
    from stereomamba.cli.main import main

    # evaluate checks its targets before the dataset loads, with the same hint
    assert main(["evaluate", "--weights", str(tmp_path / "checkpoints" / "best"), "--dataset", "synthetic",
                 "--out", str(tmp_path / "e")]) == 1
    assert "no best checkpoint yet" in capsys.readouterr().err
