"""The plain folder layout and build_dataset."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stereomamba.data import LayoutError, build_dataset, concat_datasets, io


def _write_pair(root, stem, disp=None, h=12, w=16, seed=0):
    rng = np.random.default_rng(seed)
    io.write_image(root / "left" / f"{stem}.png", rng.random((h, w, 3)))
    io.write_image(root / "right" / f"{stem}.png", rng.random((h, w, 3)))
    if disp is not None:
        io.write_pfm(root / "disparity" / f"{stem}.pfm", disp)


def test_folder_layout_reads_pairs_and_gt(tmp_path):
    disp = np.full((12, 16), 3.5, np.float32)
    disp[0, 0] = np.inf
    _write_pair(tmp_path, "a", disp)
    _write_pair(tmp_path, "b", disp, seed=1)
    ds = build_dataset("folder", tmp_path)
    assert len(ds) == 2
    s = ds[0]
    assert s["name"] == "a" and s["left"].shape == (3, 12, 16) and s["left"].dtype == torch.float32
    assert s["disparity"][1, 1] == 3.5 and s["disparity"][0, 0] == 0 and not s["valid"][0, 0]
    assert torch.allclose(s["left"].permute(1, 2, 0), torch.from_numpy(io.read_image(tmp_path / "left" / "a.png")))


def test_folder_without_gt_and_errors(tmp_path):
    _write_pair(tmp_path, "a")
    s = build_dataset("folder", tmp_path)[0]
    assert "disparity" not in s
    with pytest.raises(LayoutError, match="left images.*nothere"):
        build_dataset("folder", tmp_path, split="nothere")
    with pytest.raises(ValueError, match="unknown dataset"):
        build_dataset("kitty", tmp_path)


def test_folder_png_disparity_needs_scale(tmp_path):
    _write_pair(tmp_path, "a")
    io.write_disparity_png(tmp_path / "disparity" / "a.png", np.full((12, 16), 2.0), 256)
    with pytest.raises(ValueError, match="disparity_scale"):
        build_dataset("folder", tmp_path)
    ds = build_dataset("folder", tmp_path, disparity_scale=256)
    assert ds[0]["disparity"][3, 3] == 2.0


def test_size_mismatch_names_files(tmp_path):
    _write_pair(tmp_path, "a")
    io.write_image(tmp_path / "right" / "a.png", np.zeros((5, 5, 3)))
    with pytest.raises(ValueError, match="a.png"):
        build_dataset("folder", tmp_path)[0]


def test_concat_and_synthetic(tmp_path):
    _write_pair(tmp_path, "a", np.ones((12, 16), np.float32))
    mix = concat_datasets([build_dataset("folder", tmp_path),
                           build_dataset("synthetic", height=12, width=16, length=3, max_disp=8)])
    assert len(mix) == 4 and mix[3]["name"].startswith("synthetic")
