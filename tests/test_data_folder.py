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


def test_users_folders_hidden_files_case_order_and_missing_ground_truth(tmp_path):
    disp = np.full((12, 16), 3.0, np.float32)
    for stem in ("10", "2", "1"):
        _write_pair(tmp_path, stem, disp)
    (tmp_path / "left" / "._2.png").write_bytes(b"macOS resource fork")  # AppleDouble files are not images
    (tmp_path / "right" / "._2.png").write_bytes(b"macOS resource fork")
    (tmp_path / "disparity" / "10.pfm").rename(tmp_path / "disparity" / "10.PFM")  # upper-case suffix
    ds = build_dataset("folder", tmp_path)
    assert [e.name for e in ds.entries] == ["1", "2", "10"]  # natural order
    assert ds[2]["disparity"][0, 0] == 3.0
    # a frame without its ground truth is found when the dataset is built
    (tmp_path / "disparity" / "2.pfm").unlink()
    with pytest.raises(LayoutError, match=r"no disparity .* for 1 of 3 left image\(s\), e.g. 2.png"):
        build_dataset("folder", tmp_path)
    # two images of one name would silently stand in for each other
    io.write_pfm(tmp_path / "disparity" / "2.pfm", disp)
    io.write_image(tmp_path / "left" / "1.jpg", np.zeros((12, 16, 3)))
    with pytest.raises(LayoutError, match="1.jpg and 1.png share the name"):
        build_dataset("folder", tmp_path)


def test_a_calibration_of_other_sized_images_is_refused(tmp_path):
    _write_pair(tmp_path, "a")
    (tmp_path / "calib.txt").write_text("cam0=[500 0 8; 0 500 6; 0 0 1]\ncam1=[500 0 8; 0 500 6; 0 0 1]\n"
                                        "baseline=100\nwidth=1000\nheight=800\n")
    with pytest.raises(ValueError, match="the image is 16x12 but the calibration .* describes 1000x800"):
        build_dataset("folder", tmp_path)[0]


def test_auto_asks_for_the_split_instead_of_merging_train_and_val(tmp_path):
    for split in ("train", "val"):
        _write_pair(tmp_path / split, "a")
    with pytest.raises(LayoutError, match="holds split folders train, val .* pass --split train"):
        build_dataset("auto", tmp_path)
    assert len(build_dataset("auto", tmp_path, split="val")) == 1
    # explicit left/ right/ win over a marker folder beside them
    _write_pair(tmp_path / "mine", "a")
    (tmp_path / "mine" / "test_data").mkdir()
    assert build_dataset("auto", tmp_path / "mine").entries[0].name == "a"


def test_training_reads_png_ground_truth_through_dataset_options(tmp_path):
    from stereomamba.config import apply_overrides
    from stereomamba.engine import resolve_experiment
    from stereomamba.engine.data import build_datasets

    for split in ("train", "val"):
        _write_pair(tmp_path / split, "a", h=64, w=96)
        io.write_disparity_png(tmp_path / split / "disparity" / "a.png", np.full((64, 96), 2.5), 256)
    cfg = resolve_experiment({"data": {"dataset": "folder", "root": str(tmp_path)}},
                             ["data.dataset_options.disparity_scale=256"])
    assert cfg.data.dataset_options == {"disparity_scale": 256}
    train, val = build_datasets(cfg)
    assert float(train[0]["disparity"][5, 5]) == 2.5 and len(val) == 1
    with pytest.raises(Exception, match="unknown config key"):
        apply_overrides(cfg, ["data.dataset_optionz.x=1"])


def test_nonocc_scores_only_what_the_occlusion_masks_leave(tmp_path):
    from stereomamba.cli.main import main
    from stereomamba.data.synthetic import make_pair

    out = tmp_path / "syn"
    assert main(["data", "synthetic", str(out), "--count", "2", "--size", "32x64", "--max-disp", "12",
                 "--seed", "3"]) == 0
    every, visible = build_dataset("folder", out), build_dataset("folder", out, nonocc=True)
    for i in range(2):
        occluded = make_pair(32, 64, np.random.default_rng([3, i]), 12.0, 1.0).occluded
        assert torch.equal(visible[i]["valid"], every[i]["valid"] & torch.from_numpy(~occluded))
        assert occluded.any() and not visible[i]["valid"][torch.from_numpy(occluded)].any()
    (out / "occlusion" / "000001.png").unlink()
    with pytest.raises(LayoutError, match="nonocc=True needs its occlusion mask"):
        build_dataset("folder", out, nonocc=True)
