"""`evaluate --protocol scared-paper` through the real SCARED layout on a tiny fake processed tree."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from conftest import make_shifted_pair
from stereomamba.cli.main import main
from stereomamba.data.io import read_image, write_image
from stereomamba.inference.predictor import Predictor, load_model_for_inference

FX, TX, T_NORM = 700.0, -4.0, 5.0  # |T| = 5 mm (rectified baseline), |T_x| = 4 mm (the paper's B)


def _matrix(rows, cols, data):
    return {"type_id": "opencv-matrix", "rows": rows, "cols": cols, "dt": "d", "data": data}


def _make_keyframe(root, dataset, keyframe, shifts):
    kf = root / "test_data" / f"dataset_{dataset}" / f"keyframe_{keyframe}"
    calib = {"P1": _matrix(3, 4, [FX, 0, 100, 0, 0, FX, 20, 0, 0, 0, 1, 0]),
             "P2": _matrix(3, 4, [FX, 0, 100, -FX * T_NORM, 0, FX, 20, 0, 0, 0, 1, 0]),
             "T": _matrix(3, 1, [TX, 3.0, 0.0])}
    kf.mkdir(parents=True)
    (kf / "stereo_calib.json").write_text(json.dumps(calib))
    for i, shift in enumerate(shifts):
        left, right = make_shifted_pair(32, 224, shift, seed=10 * keyframe + i)
        write_image(kf / "data" / "left_rectified" / f"{i:06d}.png", left)
        write_image(kf / "data" / "right_rectified" / f"{i:06d}.png", right)
        gt = np.full((32, 224), shift * 128, np.uint16)
        gt[:, :40] = 0  # no GT on the left border
        (kf / "data" / "disparity").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(kf / "data" / "disparity" / f"{i:06d}.png"), gt)
    return kf


def _by_hand(kf, shifts, predictor):
    """Per-frame (depth MAE, EPE) with the paper's formulas, written out independently."""
    out = []
    for i, shift in enumerate(shifts):
        pred = predictor(read_image(kf / "data" / "left_rectified" / f"{i:06d}.png"),
                         read_image(kf / "data" / "right_rectified" / f"{i:06d}.png"))
        gt = np.full(pred.shape, float(shift))
        gt[:, :40] = 0
        has = gt > 0
        p = np.where(pred > 0, pred.astype(np.float64), 0.0)
        pred_depth = np.where(p > 0, FX * abs(TX) / np.where(p > 0, p, 1), 0.0)
        out.append((np.abs(pred_depth[has] - FX * abs(TX) / gt[has]).mean(), np.abs(p[has] - gt[has]).mean()))
    return out


def test_scared_paper_through_the_scared_layout(tmp_path):
    kf_a = _make_keyframe(tmp_path, 8, 0, [5, 7, 9])
    kf_b = _make_keyframe(tmp_path, 9, 2, [6])
    out = tmp_path / "eval"
    rc = main(["evaluate", "--model", "sgbm", "--max-disp", "16", "--device", "cpu", "--dataset", "scared",
               "--root", str(tmp_path), "--dataset-option", "datasets=[8, 9]", "--protocol", "scared-paper",
               "--out", str(out)])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    predictor = Predictor(load_model_for_inference("sgbm", max_disp=16), device="cpu")
    a, b = _by_hand(kf_a, [5, 7, 9], predictor), _by_hand(kf_b, [6], predictor)
    group_a = summary["groups"]["dataset_8/keyframe_0"]
    assert group_a["frames"] == 3
    assert group_a["depth_mae"] == pytest.approx(np.mean([x[0] for x in a]), rel=1e-6)
    assert group_a["epe"] == pytest.approx(np.mean([x[1] for x in a]), rel=1e-6)
    # overall: unweighted mean of the two keyframe means, not the mean over the four frames
    assert summary["overall"]["depth_mae"] == pytest.approx((np.mean([x[0] for x in a]) + b[0][0]) / 2, rel=1e-6)
    assert summary["overall_mean_over"] == "groups" and summary["overall"]["groups"] == 2
