"""The bundled default weights and `stereomamba demo` (issue 8)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

import stereomamba as sm
from stereomamba.checkpoint import read_config
from stereomamba.cli.main import main
from stereomamba.data.io import read_pfm
from stereomamba.models.pretrained import DEFAULT_WEIGHTS_DIR

WEIGHTS = DEFAULT_WEIGHTS_DIR / "weights.safetensors"


def test_bundled_files_are_complete_and_small():
    assert WEIGHTS.is_file(), f"bundled weights missing: {WEIGHTS}"
    assert WEIGHTS.stat().st_size <= 20 * 2**20
    cfg, _ = read_config(DEFAULT_WEIGHTS_DIR)
    assert cfg.architecture == "stereomamba"
    log = (DEFAULT_WEIGHTS_DIR / "training_log.jsonl").read_text().splitlines()
    records = [json.loads(line) for line in log if line.strip()]
    assert any("loss" in r for r in records) and any(k.startswith("val") for r in records for k in r)


def test_create_model_default_pretrained_loads_the_bundled_tensors():
    model = sm.create_model("default", pretrained=True)
    stored = load_file(str(WEIGHTS))
    state = model.state_dict()
    assert set(stored) == set(state)
    for name, tensor in stored.items():
        assert torch.equal(state[name], tensor), name
    assert "default" in sm.list_models()


def test_default_without_pretrained_is_a_fresh_model_of_the_same_shape():
    with pytest.warns(UserWarning, match=r"randomly initialised weights; create_model\('default', pretrained=True\)"):
        fresh = sm.create_model("default")
    trained = sm.create_model("default", pretrained=True)
    assert sum(p.numel() for p in fresh.parameters()) == sum(p.numel() for p in trained.parameters())
    differs = any(not torch.equal(a, b) for a, b in zip(fresh.state_dict().values(), trained.state_dict().values()))
    assert differs


def test_pretrained_takes_overrides_the_weights_do_not_depend_on():
    model = sm.create_model("default", pretrained=True, max_disp=48, pad_mode="zeros")
    assert model.config.max_disp == 48 and model.config.pad_mode == "zeros"
    stored = load_file(str(WEIGHTS))
    assert all(torch.equal(model.state_dict()[k], v) for k, v in stored.items())
    # a field that changes a tensor's shape is caught by the strict load, naming the tensor
    with pytest.raises(Exception, match="shape mismatch"):
        sm.create_model("default", pretrained=True, num_groups=16)


def test_entries_without_bundled_weights_say_so():
    with pytest.raises(Exception, match="(?i)weights"):
        sm.create_model("stereomamba-base", pretrained=True)


def test_demo_writes_outputs_and_beats_the_untrained_network(tmp_path, capsys):
    # exactly the README's first command (default size and seed), into a temporary folder
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "EPE" in text and "Bad3" in text and " ms " in text
    summary = json.loads((out / "demo_metrics.json").read_text())
    for path in summary["files"].values():
        assert Path(path).stat().st_size > 0, path
    import cv2

    from stereomamba.data.synthetic import make_pair

    pred = read_pfm(out / "demo_disp.pfm")
    max_disp = float(read_config(DEFAULT_WEIGHTS_DIR)[0].max_disp)
    pair = make_pair(256, 512, seed=2024, max_disp=0.75 * max_disp)
    assert pred.shape == pair.disparity.shape
    # the metrics printed are those of the written file against the exact ground truth
    epe = float(np.abs(pred - pair.disparity)[pair.disparity > 0].mean())
    assert epe == pytest.approx(summary["all_pixels"]["epe"], abs=1e-3)
    bad3 = float((np.abs(pred - pair.disparity) > 3).mean() * 100)
    assert bad3 == pytest.approx(summary["all_pixels"]["bad3"], abs=0.01)
    # the bundled weights must be far better than the same network untrained (quality figures against
    # SGBM are the README's evaluation table, not a test threshold)
    from stereomamba.inference.predictor import Predictor

    torch.manual_seed(0)
    untrained = Predictor(sm.create_model("default").eval(), device="cpu")(pair.left, pair.right)
    assert epe < 0.5 * float(np.abs(untrained - pair.disparity).mean())
    assert cv2.imread(str(out / "demo_error.png")) is not None
    ply_header = (out / "demo.ply").read_bytes()[:200]
    assert ply_header.startswith(b"ply")


def test_inference_with_an_untrained_entry_warns_and_bundled_or_weightless_ones_do_not():
    import warnings

    from stereomamba.inference.predictor import load_model_for_inference

    with pytest.warns(UserWarning, match="no bundled weights"):
        load_model_for_inference("stereomamba-tiny")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_model_for_inference("default")
        load_model_for_inference("sgbm")


def test_demo_runs_the_classical_baseline_too(tmp_path, capsys):
    # SGBM needs images wider than its disparity range, the warm-up crop included
    assert main(["demo", "--model", "sgbm", "--out", str(tmp_path / "sgbm")]) == 0
    assert "Bad3" in capsys.readouterr().out and (tmp_path / "sgbm" / "demo_disp.pfm").is_file()


def test_demo_fails_when_a_file_cannot_be_written(tmp_path, capsys):
    out = tmp_path / "o"
    (out / "demo_left.png").mkdir(parents=True)  # a folder in the way of one of its images
    assert main(["demo", "--model", "sgbm", "--out", str(out)]) == 1
    assert "demo_left.png: a folder of that name is in the way" in capsys.readouterr().err
    (tmp_path / "afile").write_text("x")
    assert main(["demo", "--out", str(tmp_path / "afile")]) == 1
    assert "is a file" in capsys.readouterr().err
