"""Evaluation loop and reports on in-memory datasets with known answers."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from conftest import make_shifted_pair
from stereomamba.inference.evaluation import EvalOptions, evaluate, write_reports
from stereomamba.inference.predictor import Predictor, load_model_for_inference


def _sample(name, gt, left=None, right=None, calib=None):
    h, w = gt.shape
    left = np.zeros((h, w, 3), np.float32) if left is None else left
    right = np.zeros((h, w, 3), np.float32) if right is None else right
    s = {"name": name, "left": torch.from_numpy(left.transpose(2, 0, 1).copy()),
         "right": torch.from_numpy(right.transpose(2, 0, 1).copy()),
         "disparity": torch.from_numpy(gt.astype(np.float32)), "valid": torch.from_numpy(gt > 0)}
    if calib is not None:
        s["calib"] = calib
    return s


def _constant(value):
    return lambda left, right: np.full(left.shape[:2], value, np.float32)


def test_disparity_protocol_rows_summary_and_reports(tmp_path):
    data = [_sample("a/0", np.full((4, 5), 10.0)), _sample("a/1", np.full((4, 5), 12.0)),
            _sample("b/0", np.full((4, 5), 20.0))]
    rows, summary = evaluate(_constant(11.0), data, EvalOptions("disparity"), progress=False)
    assert [r["epe"] for r in rows] == [1.0, 1.0, 9.0]
    assert summary["overall"]["epe"] == pytest.approx(11 / 3)  # mean over frames
    assert summary["groups"]["a"]["epe"] == 1.0 and summary["groups"]["b"]["bad5"] == 100.0
    assert "depth_mae" not in summary["metrics"]  # no calibration
    paths = write_reports(tmp_path, rows, summary)
    with paths["csv"].open() as f:
        table = list(csv.DictReader(f))
    assert [t["name"] for t in table] == ["a/0", "a/1", "b/0"] and float(table[2]["epe"]) == 9.0
    assert json.loads(paths["json"].read_text())["overall"]["bad1"] == pytest.approx(100 / 3)
    md = paths["markdown"].read_text()
    assert "| **overall** | 3 | 3.6667 |" in md and "| b | 1 | 9.0000 |" in md


def test_an_interrupted_evaluation_reports_the_frames_it_measured(tmp_path):
    data = [_sample(f"a/{i}", np.full((4, 5), 10.0 + i)) for i in range(4)]
    calls = []

    def stopped_by_hand(left, right):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return np.full(left.shape[:2], 10.0, np.float32)

    with pytest.warns(UserWarning, match="interrupted after 2 of 4 frames"):
        rows, summary = evaluate(stopped_by_hand, data, EvalOptions("disparity"), progress=False)
    assert [r["epe"] for r in rows] == [0.0, 1.0] and summary["overall"]["epe"] == 0.5
    assert summary["completed"] is False and summary["frames_in_dataset"] == 4
    md = write_reports(tmp_path, rows, summary)["markdown"].read_text()
    assert "**Incomplete: interrupted after 2 of 4 frames.**" in md
    _, full = evaluate(_constant(10.0), data, EvalOptions("disparity"), progress=False)
    assert full["completed"] is True and "Incomplete" not in write_reports(tmp_path, *evaluate(
        _constant(10.0), data, EvalOptions("disparity"), progress=False))["markdown"].read_text()


def test_a_frame_that_fails_is_named_in_the_error():
    data = [_sample("scene/ok", np.full((4, 5), 10.0)), _sample("scene/odd", np.full((4, 5), 10.0))]
    data[1]["right"] = data[1]["right"][:, :, :4]  # another size: not a rectified pair

    def checked(left, right):
        if left.shape != right.shape:
            raise ValueError("left and right differ in size")
        return np.full(left.shape[:2], 10.0, np.float32)

    with pytest.raises(ValueError, match=r"frame 'scene/odd': left and right differ in size"):
        evaluate(checked, data, EvalOptions("disparity"), progress=False)


def test_disparity_protocol_adds_depth_mae_when_calibrated():
    calib = {"fx": 100.0, "baseline": 2.0}
    rows, summary = evaluate(_constant(10.0), [_sample("x", np.full((2, 2), 20.0), calib=calib)],
                             EvalOptions("disparity"), progress=False)
    assert rows[0]["depth_mae"] == pytest.approx(200 / 10 - 200 / 20)
    assert "depth_mae" in summary["metrics"]


def test_disparity_protocol_depth_includes_doffs():
    # Middlebury/ETH3D calib.txt: depth = fx * B / (d + doffs)
    calib = {"fx": 1000.0, "baseline": 100.0, "doffs": 50.0}
    rows, _ = evaluate(_constant(10.0), [_sample("x", np.full((2, 2), 20.0), calib=calib)],
                       EvalOptions("disparity"), progress=False)
    assert rows[0]["depth_mae"] == pytest.approx(1e5 / 60 - 1e5 / 70)


def _scared_calib(fx: float, tx: float, rectified_baseline: float | None = None) -> dict:
    """A stereo_calib.json-like calibration: P1 carries fx, T the extrinsic translation (mm)."""
    baseline = abs(tx) if rectified_baseline is None else rectified_baseline
    p1 = [[fx, 0.0, 5.0, 0.0], [0.0, fx, 5.0, 0.0], [0.0, 0.0, 1.0, 0.0]]
    return {"fx": fx, "baseline": baseline, "matrices": {"P1": p1, "T": [[tx], [3.0], [0.0]]}}


def test_scared_paper_skips_sparse_frames_and_averages_keyframe_means():
    calib = _scared_calib(1000.0, -4.0)
    dense = np.full((10, 10), 20.0)
    sparse = np.zeros((10, 10))
    sparse[0, :5] = 20.0  # 5 % GT: skipped
    data = [_sample("dataset_8/keyframe_0/000000", dense, calib=calib),
            _sample("dataset_8/keyframe_0/000001", dense * 2, calib=calib),
            _sample("dataset_8/keyframe_0/000002", sparse, calib=calib),
            _sample("dataset_9/keyframe_1/000000", dense, calib=calib)]
    rows, summary = evaluate(_constant(25.0), data, EvalOptions("scared-paper"), progress=False)
    assert summary["frames_skipped"] == 1 and "GT" in summary["skipped"][0]["reason"]
    # depth mm: 4000/20 = 200 vs 160 -> 40; 4000/40 = 100 vs 160 -> 60
    k0, k1 = summary["groups"]["dataset_8/keyframe_0"], summary["groups"]["dataset_9/keyframe_1"]
    assert k0["depth_mae"] == pytest.approx(50.0) and k0["frames"] == 2
    assert k1["depth_mae"] == pytest.approx(40.0)
    assert summary["overall"]["depth_mae"] == pytest.approx(45.0)  # not (40 + 60 + 40) / 3
    assert summary["overall"]["epe"] == pytest.approx((10.0 + 5.0) / 2)
    assert summary["overall_mean_over"] == "groups"
    assert summary["groups_without_evaluated_frames"] == []


def test_a_keyframe_with_every_frame_skipped_is_reported():
    calib = _scared_calib(1000.0, -4.0)
    sparse = np.zeros((10, 10))
    sparse[0, :5] = 20.0
    data = [_sample("dataset_8/keyframe_0/000000", np.full((10, 10), 20.0), calib=calib),
            _sample("dataset_8/keyframe_4/000000", sparse, calib=calib)]
    with pytest.warns(UserWarning, match="dataset_8/keyframe_4"):
        _, summary = evaluate(_constant(25.0), data, EvalOptions("scared-paper"), progress=False)
    assert summary["groups_without_evaluated_frames"] == ["dataset_8/keyframe_4"]
    assert summary["overall"]["groups"] == 1


def test_scared_paper_baseline_is_the_x_component_of_t():
    # rectified baseline |T| = 5 mm, but the paper uses |T_x| = 4 mm
    calib = _scared_calib(1000.0, -4.0, rectified_baseline=5.0)
    rows, _ = evaluate(_constant(25.0), [_sample("dataset_8/keyframe_0/0", np.full((4, 4), 20.0), calib=calib)],
                       EvalOptions("scared-paper"), progress=False)
    assert rows[0]["depth_mae"] == pytest.approx(4000 / 20 - 4000 / 25)
    rows, _ = evaluate(_constant(25.0), [_sample("k/0", np.full((4, 4), 20.0), calib=calib)],
                       EvalOptions("disparity"), progress=False)
    assert rows[0]["depth_mae"] == pytest.approx(5000 / 20 - 5000 / 25)


def test_protocol_input_errors():
    no_gt = _sample("x", np.ones((2, 2)))
    del no_gt["disparity"]
    with pytest.raises(ValueError, match="no ground-truth"):
        evaluate(_constant(1.0), [no_gt], EvalOptions("disparity"), progress=False)
    with pytest.raises(ValueError, match="no calibration"):
        evaluate(_constant(1.0), [_sample("x", np.ones((2, 2)))], EvalOptions("scared-paper"), progress=False)
    # no silent substitute for the paper's fx = P1[0,0] and B = |T_x|
    without_t = {"fx": 1000.0, "baseline": 4.0, "source": "k/stereo_calib.json"}
    with pytest.raises(ValueError, match=r"k/stereo_calib.json\) has no P1 or T"):
        evaluate(_constant(1.0), [_sample("x", np.ones((2, 2)), calib=without_t)], EvalOptions("scared-paper"),
                 progress=False)
    with pytest.raises(ValueError, match="--protocol"):
        EvalOptions("kitti-online")


def test_photometric_protocols_reward_the_right_disparity():
    left, right = make_shifted_pair(40, 256, 6)
    data = [_sample("p", np.zeros((40, 256)), left, right)]
    good_std, summary = evaluate(_constant(6.0), data, EvalOptions("photometric"), progress=False)
    bad_std, _ = evaluate(_constant(0.0), data, EvalOptions("photometric"), progress=False)
    assert good_std[0]["ssim"] == pytest.approx(1.0, abs=1e-6) and good_std[0]["psnr"] > 60
    assert bad_std[0]["ssim"] < 0.8
    assert summary["lpips"].startswith(("skipped: ", "computed"))
    good_paper, _ = evaluate(_constant(6.0), data, EvalOptions("photometric-paper"), progress=False)
    bad_paper, _ = evaluate(_constant(0.0), data, EvalOptions("photometric-paper"), progress=False)
    assert good_paper[0]["ssim"] > bad_paper[0]["ssim"] and good_paper[0]["psnr"] > bad_paper[0]["psnr"]
    # quantising 7 px down to 6 px (even) turns a wrong answer into the right one
    q, _ = evaluate(_constant(7.0), data, EvalOptions("photometric-paper", quantize_even=True), progress=False)
    assert q[0]["psnr"] == pytest.approx(good_paper[0]["psnr"])


def test_evaluate_with_sgbm_predictor_on_a_shifted_pair():
    left, right = make_shifted_pair(40, 256, 6)
    gt = np.full((40, 256), 6.0)
    predictor = Predictor(load_model_for_inference("sgbm", max_disp=32), device="cpu")
    rows, summary = evaluate(predictor, [_sample("s", gt, left, right)], EvalOptions("disparity"), progress=False)
    # the first 32 columns are SGBM holes (0): they count as 6 px errors
    holes = (predictor(left, right) == 0).mean()
    assert holes >= 32 / 256
    assert rows[0]["bad3"] == pytest.approx(100 * holes, abs=2.0)


def test_evaluate_cli_on_a_folder_dataset_with_calibration(tmp_path, capsys):
    from stereomamba.cli.main import main
    from stereomamba.data.io import write_image, write_pfm

    for i, shift in enumerate((5, 9)):
        left, right = make_shifted_pair(40, 224, shift, seed=i)
        write_image(tmp_path / "ds" / "left" / f"{i:02d}.png", left)
        write_image(tmp_path / "ds" / "right" / f"{i:02d}.png", right)
        write_pfm(tmp_path / "ds" / "disparity" / f"{i:02d}.pfm", np.full((40, 224), float(shift), np.float32))
    out = tmp_path / "eval"
    rc = main(["evaluate", "--model", "sgbm", "--max-disp", "32", "--device", "cpu", "--dataset", "auto",
               "--root", str(tmp_path / "ds"), "--out", str(out)])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["dataset_description"].startswith("folder (recognised by 'auto') at ")
    with (out / "per_image.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [r["name"] for r in rows] == ["00", "01"] and {r["protocol"] for r in rows} == {"disparity"}
    # independent check: the same predictions scored by hand
    predictor = Predictor(load_model_for_inference("sgbm", max_disp=32), device="cpu")
    from stereomamba.data.io import read_image

    epes = []
    for i, shift in enumerate((5, 9)):
        pred = predictor(read_image(tmp_path / "ds" / "left" / f"{i:02d}.png"),
                         read_image(tmp_path / "ds" / "right" / f"{i:02d}.png"))
        epes.append(np.abs(np.where(pred > 0, pred, 0) - shift).mean())
        assert float(rows[i]["epe"]) == pytest.approx(epes[-1], rel=1e-6)
    assert summary["overall"]["epe"] == pytest.approx(np.mean(epes), rel=1e-6)
    assert summary["protocol"] == "disparity" and summary["model"] == "sgbm"
    assert "| **overall** | 2 |" in (out / "summary.md").read_text()
    assert "overall" in capsys.readouterr().out


def test_evaluate_cli_photometric_on_synthetic_reports_lpips_status(tmp_path):
    from stereomamba.cli.main import main

    out = tmp_path / "eval"
    rc = main(["evaluate", "--model", "sgbm", "--max-disp", "64", "--device", "cpu", "--dataset", "synthetic",
               "--dataset-option", "height=48", "--dataset-option", "width=160", "--dataset-option", "length=2",
               "--dataset-option", "max_disp=24", "--protocol", "photometric", "--out", str(out)])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames_evaluated"] == 2 and 0 < summary["overall"]["ssim"] <= 1
    assert summary["lpips"].startswith(("skipped: ", "computed"))


def test_evaluate_cli_compares_models_side_by_side(tmp_path, capsys):
    from stereomamba.cli.main import main

    out = tmp_path / "cmp"
    common = ["--device", "cpu", "--dataset", "synthetic", "--dataset-option", "height=40",
              "--dataset-option", "width=160", "--dataset-option", "length=1", "--dataset-option", "max_disp=20",
              "--max-disp", "48", "--out", str(out)]
    assert main(["evaluate", "--model", "sgbm", "--model", "stereomamba-tiny", *common]) == 0
    table = (out / "comparison.md").read_text()
    for label in ("sgbm", "stereomamba-tiny"):
        summary = json.loads((out / label / "summary.json").read_text())
        assert f"| {label} | 1 | {summary['overall']['epe']:.4f} |" in table
    assert main(["evaluate", "--model", "sgbm", "--model", "sgbm", *common]) == 1
    assert "distinct names" in capsys.readouterr().err
    assert main(["evaluate", *common]) == 1


def test_a_frame_without_usable_ground_truth_is_skipped_not_a_nan_row():
    from stereomamba.metrics.protocols import disparity_frame

    negative = np.full((4, 5), -8.0)
    assert disparity_frame(np.zeros((4, 5)), negative) is None
    data = [_sample("a", np.full((4, 5), 10.0)), _sample("b", np.full((4, 5), 500.0))]  # b: beyond 0 < gt < 192
    rows, summary = evaluate(_constant(11.0), data, EvalOptions("disparity"), progress=False)
    assert summary["frames_evaluated"] == 1 and summary["overall"]["epe"] == 1.0
    assert summary["skipped"] == [{"name": "b", "reason": "no ground-truth pixel with 0 < gt < 192"}]


def test_depth_mae_leaves_out_infinite_ground_truth():
    # Middlebury 2014 / ETH3D mark "no GT" with inf: depth there is unknown, not 0
    gt = np.array([[10.0, 10.0], [np.inf, 10.0]])
    sample = _sample("x", gt, calib={"fx": 100.0, "baseline": 5.0})
    sample["valid"] = torch.ones(2, 2, dtype=torch.bool)  # a loader that passed the inf through
    for s in (sample, {k: v for k, v in sample.items() if k != "valid"}):
        rows, _ = evaluate(_constant(10.0), [s], EvalOptions("disparity"), progress=False)
        assert rows[0]["valid_pixels"] == 3 and rows[0]["depth_mae"] == 0.0


def test_a_photometric_frame_with_nothing_to_score_is_skipped_with_its_reason():
    left, right = make_shifted_pair(16, 32, 2)
    data = [_sample("good", np.zeros((16, 32)), left, right), _sample("lost", np.zeros((16, 32)), left, right)]
    # the second frame's every source lies outside the image: no pixel left to compare
    answers = iter([2.0, 1e6])
    rows, summary = evaluate(lambda l, r: np.full(l.shape[:2], next(answers), np.float32), data,
                             EvalOptions("photometric"), progress=False)
    assert summary["frames_evaluated"] == 1 and summary["frames_skipped"] == 1
    assert summary["skipped"][0]["name"] == "lost" and "outside the image" in summary["skipped"][0]["reason"]
    assert summary["overall"]["ssim"] == pytest.approx(1.0, abs=1e-6)


def test_an_unrectified_calibration_gives_no_depth_mae():
    # K1 D1 K2 D2 R T without P1/P2: fx is the raw camera's and |T| no rectified baseline
    eye = np.eye(3).tolist()
    raw = {"fx": 100.0, "baseline": 4.0, "source": "k/stereo_calib.json",
           "matrices": {"K1": eye, "D1": [0.0] * 5, "K2": eye, "D2": [0.0] * 5, "R": eye, "T": [[-4.0], [0], [0]]}}
    with pytest.warns(UserWarning, match="1 frame.*unrectified rig"):
        rows, summary = evaluate(_constant(10.0), [_sample("x", np.full((2, 2), 20.0), calib=raw)],
                                 EvalOptions("disparity"), progress=False)
    assert "depth_mae" not in rows[0] and "depth_mae" not in summary["metrics"]
    assert summary["frames_with_unrectified_calibration"] == 1 and summary["depth_unit"] is None


@pytest.mark.parametrize("source, unit", [("scene/calib.txt", "mm"), ("k/stereo_calib.json", "")])
def test_the_depth_unit_is_reported_where_the_format_states_it(tmp_path, source, unit):
    calib = {"fx": 100.0, "baseline": 2.0, "units": "mm", "source": source}
    rows, summary = evaluate(_constant(10.0), [_sample("x", np.full((2, 2), 20.0), calib=calib)],
                             EvalOptions("disparity"), progress=False)
    assert summary["depth_unit"] == unit
    md = write_reports(tmp_path, rows, summary)["markdown"].read_text()
    assert ("depth_mae (mm)" in md) == (unit == "mm")


def test_depth_in_different_units_is_not_averaged():
    kitti = {"fx": 100.0, "baseline": 0.5, "units": "m", "source": "calib_cam_to_cam.txt"}
    midd = {"fx": 100.0, "baseline": 50.0, "units": "mm", "source": "calib.txt"}
    data = [_sample("a", np.full((2, 2), 20.0), calib=kitti), _sample("b", np.full((2, 2), 20.0), calib=midd)]
    calls = []

    def counting(left, right):
        calls.append(1)
        return np.full(left.shape[:2], 10.0, np.float32)

    # refused at the frame that differs, naming it
    with pytest.raises(ValueError, match=r"frame 'b': its calibration gives depth in mm, the frames before it in m"):
        evaluate(counting, data, EvalOptions("disparity"), progress=False)
    assert len(calls) == 2


def test_scared_paper_reports_a_keyframe_left_out_of_a_metric(tmp_path):
    calib = _scared_calib(1000.0, -4.0)
    far = np.full((4, 4), 250.0)  # GT everywhere, but none in 0 < gt < 192: no EPE, a depth MAE
    data = [_sample("dataset_8/keyframe_0/0", np.full((4, 4), 20.0), calib=calib),
            _sample("dataset_8/keyframe_1/0", far, calib=calib)]
    with pytest.warns(UserWarning, match=r"group\(s\) in the overall means \(epe: 1"):
        rows, summary = evaluate(_constant(25.0), data, EvalOptions("scared-paper"), progress=False)
    overall = summary["overall"]
    assert overall["epe"] == pytest.approx(5.0)  # keyframe 0 alone
    assert overall["depth_mae"] == pytest.approx((40.0 + abs(4000 / 250 - 160)) / 2)  # both keyframes
    assert overall["left_out"] == {m: 1 for m in ("epe", "bad1", "bad2", "bad3", "bad5", "d1")}
    # strict JSON: the NaN keyframe means are written as null
    paths = write_reports(tmp_path, rows, summary)
    stored = json.loads(paths["json"].read_text(), parse_constant=lambda c: pytest.fail(f"non-JSON {c}"))
    assert stored["groups"]["dataset_8/keyframe_1"]["epe"] is None
    assert stored["overall"]["left_out"]["epe"] == 1


def test_an_infinite_psnr_does_not_swallow_the_overall_mean(tmp_path):
    left, right = make_shifted_pair(40, 256, 6)
    noisy = np.clip(right + np.random.default_rng(0).normal(0, 0.05, right.shape), 0, 1).astype(np.float32)
    same = [_sample("same", np.zeros((40, 256)), left, left), _sample("noisy", np.zeros((40, 256)), left, noisy)]
    with pytest.warns(UserWarning, match=r"psnr: 1"):
        rows, summary = evaluate(_constant(0.0), same[:1] + same[1:], EvalOptions("photometric"), progress=False)
    assert rows[0]["psnr"] == np.inf and np.isfinite(rows[1]["psnr"])
    assert summary["overall"]["psnr"] == pytest.approx(rows[1]["psnr"])
    assert summary["overall"]["left_out"] == {"psnr": 1}
    # only identical frames: the mean of perfect scores stays perfect, and summary.json says "inf"
    rows, perfect = evaluate(_constant(0.0), same[:1], EvalOptions("photometric"), progress=False)
    assert perfect["overall"]["psnr"] == np.inf and "left_out" not in perfect["overall"]
    stored = json.loads(write_reports(tmp_path, rows, perfect)["json"].read_text())
    assert stored["overall"]["psnr"] == "inf"


def test_frames_left_out_of_a_group_mean_are_warned_about():
    calib = _scared_calib(1000.0, -4.0)
    data = [_sample("dataset_8/keyframe_0/0", np.full((4, 4), 20.0), calib=calib),
            _sample("dataset_8/keyframe_0/1", np.full((4, 4), 250.0), calib=calib)]  # no EPE for this frame
    with pytest.warns(UserWarning, match=r"frame\(s\) in the group means \(epe: 1"):
        _, summary = evaluate(_constant(25.0), data, EvalOptions("scared-paper"), progress=False)
    assert summary["groups"]["dataset_8/keyframe_0"]["left_out"]["epe"] == 1
    assert "left_out" not in summary["overall"]


def test_every_model_to_compare_is_checked_before_the_first_is_evaluated(tmp_path, capsys):
    from stereomamba.cli.main import main

    (tmp_path / "pairs").mkdir()
    assert main(["data", "synthetic", str(tmp_path / "pairs"), "--count", "1", "--size", "64x96",
                 "--max-disp", "16"]) == 0
    for bad in (["--model", "nosuch"], ["--weights", str(tmp_path / "pairs")]):
        capsys.readouterr()
        assert main(["evaluate", "--model", "sgbm", *bad, "--max-disp", "16", "--dataset", "folder", "--root",
                     str(tmp_path / "pairs"), "--out", str(tmp_path / "ev")]) == 1
        assert not (tmp_path / "ev").exists()  # sgbm was not evaluated first


def test_an_earlier_evaluation_in_out_is_refused_and_replaced_with_force(tmp_path, capsys):
    from stereomamba.cli.main import main

    data = ["--device", "cpu", "--dataset", "synthetic", "--dataset-option", "height=48", "--dataset-option",
            "width=160", "--dataset-option", "length=1", "--dataset-option", "max_disp=24"]
    out = tmp_path / "eval"
    assert main(["evaluate", "--model", "sgbm", "--model", "sgbm-filled", "--max-disp", "64", *data,
                 "--out", str(out)]) == 0
    (out / "notes.txt").write_text("mine")
    capsys.readouterr()
    assert main(["evaluate", "--model", "sgbm", "--max-disp", "64", *data, "--out", str(out)]) == 1
    assert "holds the reports of an earlier evaluation" in capsys.readouterr().err
    assert (out / "comparison.md").is_file()
    assert main(["evaluate", "--model", "sgbm", "--max-disp", "64", *data, "--out", str(out), "--force"]) == 0
    # the comparison and its per-model folders are gone; one model's reports and the user's file stay
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "per_image.csv", "summary.json", "summary.md"]


def test_evaluate_force_leaves_other_evaluations_in_sub_folders_alone(tmp_path, capsys):
    from stereomamba.cli.main import main

    data = ["--device", "cpu", "--dataset", "synthetic", "--dataset-option", "height=48", "--dataset-option",
            "width=160", "--dataset-option", "length=1", "--dataset-option", "max_disp=24", "--max-disp", "64"]
    eval_dir = tmp_path / "eval"
    assert main(["evaluate", "--model", "sgbm", *data, "--out", str(eval_dir / "syn")]) == 0
    (tmp_path / "elsewhere").mkdir()
    assert main(["evaluate", "--model", "sgbm", *data, "--out", str(tmp_path / "elsewhere" / "run")]) == 0
    (eval_dir / "link").symlink_to(tmp_path / "elsewhere" / "run")
    # a comparison into eval/ beside an evaluation of its own in eval/syn: nothing to refuse or remove
    assert main(["evaluate", "--model", "sgbm", "--model", "sgbm-filled", *data, "--out", str(eval_dir)]) == 0
    assert (eval_dir / "syn" / "summary.json").is_file() and (tmp_path / "elsewhere" / "run" / "summary.json").is_file()
    # a second comparison replaces the first one's model folders only
    assert main(["evaluate", "--model", "sgbm", "--model", "sgbm-filled", *data, "--out", str(eval_dir)]) == 1
    assert main(["evaluate", "--model", "sgbm", "--model", "sgbm-filled", *data, "--out", str(eval_dir),
                 "--force"]) == 0
    assert (eval_dir / "syn" / "summary.json").is_file() and (tmp_path / "elsewhere" / "run" / "summary.json").is_file()
    # a model that cannot load removes nothing
    capsys.readouterr()
    assert main(["evaluate", "--model", "sgbm", "--model", "sgbm-filled", *data, "--out", str(eval_dir), "--force",
                 "--model-set", "sgbm_block_size=4"]) == 1
    assert (eval_dir / "comparison.md").is_file() and (eval_dir / "sgbm" / "summary.json").is_file()


def test_model_folders_are_labelled_apart():
    from stereomamba.cli.evaluate import path_labels

    assert path_labels(["runs/ft/checkpoints/best", "runs/ft2/checkpoints/best"]) == ["ft-best", "ft2-best"]
    assert path_labels(["runs/ft/checkpoints/best"]) == ["ft-best"]  # a checkpoint is named with its run
    assert path_labels(["a/scared", "b/scared", "weights/gc", "m.onnx"]) == ["a-scared", "b-scared", "gc", "m.onnx"]
    assert path_labels(["x/sgbm"], taken={"sgbm"}) == ["x-sgbm"]  # beside --model sgbm


def test_evaluate_never_overwrites_another_tool_s_files_or_writes_through_links(tmp_path, capsys):
    from stereomamba.cli.main import main

    data = ["--device", "cpu", "--dataset", "synthetic", "--dataset-option", "height=48", "--dataset-option",
            "width=160", "--dataset-option", "length=1", "--dataset-option", "max_disp=24", "--max-disp", "64"]
    mine = tmp_path / "e1"
    mine.mkdir()
    (mine / "summary.json").write_text('{"other": "tool"}')
    (mine / "summary.md").write_text("mine")
    for force in ([], ["--force"]):
        assert main(["evaluate", "--model", "sgbm", *data, "--out", str(mine), *force]) == 1
        assert "is not a report of an earlier evaluation" in capsys.readouterr().err
    assert (mine / "summary.md").read_text() == "mine"
    (tmp_path / "real").mkdir()
    (tmp_path / "e2").mkdir()
    (tmp_path / "e2" / "sgbm").symlink_to(tmp_path / "real")
    assert main(["evaluate", "--model", "sgbm", "--model", "sgbm-filled", *data, "--out", str(tmp_path / "e2")]) == 1
    assert "is a link" in capsys.readouterr().err and not any((tmp_path / "real").iterdir())


def test_a_linked_weights_folder_keeps_its_own_name(tmp_path):
    from stereomamba.cli.evaluate import path_labels

    (tmp_path / "store" / "9f3c2e1").mkdir(parents=True)
    (tmp_path / "weights").mkdir()
    (tmp_path / "weights" / "scared").symlink_to(tmp_path / "store" / "9f3c2e1")
    assert path_labels([str(tmp_path / "weights" / "scared")]) == ["scared"]


def test_a_comparison_md_or_label_file_of_someone_else_is_never_replaced(tmp_path, capsys):
    from stereomamba.cli.main import main

    data = ["--device", "cpu", "--dataset", "synthetic", "--dataset-option", "height=48", "--dataset-option",
            "width=160", "--dataset-option", "length=1", "--dataset-option", "max_disp=24", "--max-disp", "64"]
    (tmp_path / "c1").mkdir()
    (tmp_path / "c1" / "comparison.md").write_text("my notes")
    for force in ([], ["--force"]):
        assert main(["evaluate", "--model", "sgbm", "--model", "sgbm-filled", *data, "--out", str(tmp_path / "c1"),
                     *force]) == 1
        assert "is not a report of an earlier evaluation" in capsys.readouterr().err
    assert (tmp_path / "c1" / "comparison.md").read_text() == "my notes"
    (tmp_path / "c2").mkdir()
    (tmp_path / "c2" / "sgbm").write_text("a file")
    assert main(["evaluate", "--model", "sgbm", "--model", "sgbm-filled", *data, "--out", str(tmp_path / "c2")]) == 1
    assert "is a file where this run writes a folder" in capsys.readouterr().err
