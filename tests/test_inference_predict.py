"""``stereomamba predict`` end to end on generated pairs with the sgbm baseline."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from conftest import make_shifted_pair
from stereomamba.cli.main import main
from stereomamba.data.io import read_pfm, write_image
from stereomamba.inference.outputs import colorize_disparity
from stereomamba.inference.predictor import Predictor, load_model_for_inference
from stereomamba.inference.sources import split_stereo_frame

H, W, SHIFT = 40, 256, 6


def _write_pair(folder, name="pair", h=H, w=W, shift=SHIFT, seed=0):
    left, right = make_shifted_pair(h, w, shift, seed)
    folder.mkdir(parents=True, exist_ok=True)
    write_image(folder / f"{name}_L.png", left)
    write_image(folder / f"{name}_R.png", right)
    return folder / f"{name}_L.png", folder / f"{name}_R.png"


def _sgbm_predictor(**kw):
    return Predictor(load_model_for_inference("sgbm", max_disp=kw.pop("max_disp", 32)), device="cpu", **kw)


def test_predictor_returns_full_resolution_float32_and_rejects_unrectified_pairs():
    left, right = make_shifted_pair(H, W, SHIFT)
    pred = _sgbm_predictor()
    disp = pred(left, right)
    assert disp.shape == (H, W) and disp.dtype == np.float32
    assert np.median(disp[:, 40:]) == pytest.approx(SHIFT)
    with pytest.raises(ValueError, match="rectified"):
        pred(left, right[:, :-2])
    with pytest.raises(ValueError, match="H x W x 3"):
        pred(left[..., 0], right[..., 0])
    with pytest.raises(ValueError, match="float RGB"):
        pred((left * 255).astype(np.uint8), (right * 255).astype(np.uint8))
    with pytest.raises(ValueError, match=r"right image .* got values 10\.\.245 \(divide 8-bit values by 255\)"):
        pred(left, np.round(right * 255))  # 0-255 floats
    with pytest.raises(ValueError, match="nan"):
        pred(np.where(left > 0.5, np.nan, left), right)


def test_predictor_scale_maps_disparity_back_to_full_resolution():
    left, right = make_shifted_pair(64, 384, 12)
    disp = _sgbm_predictor(scale=0.5)(left, right)
    assert disp.shape == (64, 384)
    # the network saw a 6 px shift; the answer is reported in full-resolution pixels
    assert np.median(disp[:, 80:]) == pytest.approx(12.0, abs=0.5)
    assert _sgbm_predictor(scale=0.5).max_disp_for(384) == 64


def test_predict_single_pair_writes_lossless_png_colour_depth_and_ply(tmp_path):
    lp, rp = _write_pair(tmp_path / "in")
    out = tmp_path / "out"
    fx, baseline = 500.0, 4.0
    rc = main(["predict", str(lp), str(rp), "--model", "sgbm", "--max-disp", "32", "--device", "cpu",
               "--out", str(out), "--fx", str(fx), "--baseline", str(baseline), "--ply", "--vmax", "64"])
    assert rc == 0
    disp = read_pfm(out / "pair_L_disp.pfm")
    from stereomamba.data.io import read_image

    expected = _sgbm_predictor()(read_image(lp), read_image(rp))
    np.testing.assert_array_equal(disp, expected)  # PFM round trip is exact
    summary = json.loads((out / "predict.json").read_text())
    scale = summary["disparity_png"]["scale"]
    png = cv2.imread(str(out / "pair_L_disp16.png"), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16
    np.testing.assert_allclose(png / scale, disp, atol=0.5 / scale)
    color = cv2.imread(str(out / "pair_L_color.png"))
    np.testing.assert_array_equal(color, colorize_disparity(disp, 64.0))
    assert summary["color"]["vmax"] == 64.0
    depth = read_pfm(out / "pair_L_depth.pfm")
    valid = disp > 0
    np.testing.assert_allclose(depth[valid], fx * baseline / disp[valid], rtol=1e-6)
    assert (depth[~valid] == 0).all()
    # the depth PNG keeps fractions of the unit: fx*B = 2000 at 1 px, so 32 (2000 * 32 <= 65535 < 2000 * 64)
    depth_scale = summary["depth"]["png"]["scale"]
    assert depth_scale == 32.0
    depth16 = cv2.imread(str(out / "pair_L_depth16.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(depth16[valid], np.rint(depth[valid].astype(np.float64) * 32).astype(np.uint16))
    assert (depth16[~valid] == 0).all()
    _check_ply(out / "pair_L.ply", disp, fx, baseline)


def _check_ply(path, disp, fx, baseline):
    raw = path.read_bytes()
    header, body = raw.split(b"end_header\n", 1)
    count = int(header.split(b"element vertex ")[1].split(b"\n")[0])
    assert count == int((disp > 0).sum())
    rec = np.frombuffer(body, dtype=np.dtype([("xyz", "<f4", 3), ("rgb", "u1", 3)]))
    assert len(rec) == count
    ys, xs = np.nonzero(disp > 0)
    z = fx * baseline / disp[ys, xs]
    cx, cy = (disp.shape[1] - 1) / 2, (disp.shape[0] - 1) / 2
    np.testing.assert_allclose(rec["xyz"][:, 2], z, rtol=1e-5)
    np.testing.assert_allclose(rec["xyz"][:, 0], (xs - cx) * z / fx, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(rec["xyz"][:, 1], (ys - cy) * z / fx, rtol=1e-4, atol=1e-3)


def test_predict_depth_from_a_stereo_calib_json(tmp_path):
    lp, rp = _write_pair(tmp_path / "in")
    fx, tx = 800.0, -4.5
    p1 = [fx, 0, 100.0, 0, 0, fx, 20.0, 0, 0, 0, 1, 0]
    p2 = [fx, 0, 100.0, fx * tx, 0, fx, 20.0, 0, 0, 0, 1, 0]
    calib = {k: {"type_id": "opencv-matrix", "rows": 3, "cols": 4, "dt": "d", "data": v}
             for k, v in (("P1", p1), ("P2", p2))}
    (tmp_path / "stereo_calib.json").write_text(json.dumps(calib))
    out = tmp_path / "out"
    assert main(["predict", str(lp), str(rp), "--model", "sgbm", "--max-disp", "32", "--device", "cpu",
                 "--out", str(out), "--calib", str(tmp_path / "stereo_calib.json"), "--ply"]) == 0
    disp, depth = read_pfm(out / "pair_L_disp.pfm"), read_pfm(out / "pair_L_depth.pfm")
    valid = disp > 0
    np.testing.assert_allclose(depth[valid], fx * 4.5 / disp[valid], rtol=1e-6)
    assert json.loads((out / "predict.json").read_text())["depth"]["baseline"] == pytest.approx(4.5)
    header = (out / "pair_L.ply").read_bytes().split(b"end_header")[0]
    assert f"element vertex {int(valid.sum())}".encode() in header


def test_predict_folders_with_numpy_output(tmp_path):
    for i in range(2):
        left, right = make_shifted_pair(H, W, SHIFT, seed=i)
        write_image(tmp_path / "L" / f"{i:03d}.png", left)
        write_image(tmp_path / "R" / f"{i:03d}.png", right)
    rc = main(["predict", "--left-dir", str(tmp_path / "L"), "--right-dir", str(tmp_path / "R"),
               "--model", "sgbm", "--max-disp", "32", "--device", "cpu", "--out", str(tmp_path / "o"),
               "--save-numpy"])
    assert rc == 0
    for i in range(2):
        disp = np.load(tmp_path / "o" / f"{i:03d}_disp.npy")
        assert disp.shape == (H, W) and np.median(disp[:, 40:]) == pytest.approx(SHIFT)
    assert json.loads((tmp_path / "o" / "predict.json").read_text())["frames"] == 2


def _write_video(path, frames):
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 5.0, (w, h))
    assert writer.isOpened()
    for f in frames:
        writer.write(np.ascontiguousarray((f[..., ::-1] * 255).round().astype(np.uint8)))
    writer.release()


@pytest.mark.parametrize("layout", ["stacked", "side-by-side"])
def test_predict_stereo_video_and_colour_video(tmp_path, layout):
    left, right = make_shifted_pair(H, W, SHIFT)
    frame = np.concatenate([left, right], axis=0 if layout == "stacked" else 1)
    _write_video(tmp_path / "v.avi", [frame, frame, frame])
    out = tmp_path / "o"
    rc = main(["predict", "--video", str(tmp_path / "v.avi"), "--layout", layout, "--model", "sgbm",
               "--max-disp", "32", "--device", "cpu", "--out", str(out), "--save-video"])
    assert rc == 0
    for i in range(3):
        disp = read_pfm(out / f"frame_{i:06d}_disp.pfm")
        assert disp.shape == (H, W)
        assert np.median(disp[:, 40:]) == pytest.approx(SHIFT, abs=1)  # lossy video codec
    cap = cv2.VideoCapture(str(out / "disparity_color.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 3
    cap.release()


def test_predict_two_videos(tmp_path):
    left, right = make_shifted_pair(H, W, SHIFT)
    _write_video(tmp_path / "l.avi", [left, left, left])
    _write_video(tmp_path / "r.avi", [right, right, right])
    rc = main(["predict", "--left-video", str(tmp_path / "l.avi"), "--right-video", str(tmp_path / "r.avi"),
               "--model", "sgbm", "--max-disp", "32", "--device", "cpu", "--out", str(tmp_path / "o"),
               "--max-frames", "2"])
    assert rc == 0 and (tmp_path / "o" / "frame_000001_disp.pfm").is_file()
    assert not (tmp_path / "o" / "frame_000002_disp.pfm").exists()
    assert json.loads((tmp_path / "o" / "predict.json").read_text())["frames"] == 2


def test_two_videos_of_different_length_is_an_error(tmp_path, capsys):
    left, right = make_shifted_pair(H, W, SHIFT)
    _write_video(tmp_path / "l.avi", [left, left, left])
    _write_video(tmp_path / "r.avi", [right, right])
    rc = main(["predict", "--left-video", str(tmp_path / "l.avi"), "--right-video", str(tmp_path / "r.avi"),
               "--model", "sgbm", "--max-disp", "32", "--device", "cpu", "--out", str(tmp_path / "o")])
    assert rc == 1 and "same number of frames" in capsys.readouterr().err


def test_predict_bad_inputs_fail_with_one_clear_line(tmp_path, capsys):
    lp, rp = _write_pair(tmp_path / "in")
    other, _ = _write_pair(tmp_path / "in2", w=W - 4)
    base = ["--model", "sgbm", "--device", "cpu", "--out", str(tmp_path / "o")]

    def error_of(argv):
        assert main(["predict", *argv, *base]) == 1
        return capsys.readouterr().err

    assert "rectified" in error_of([str(lp), str(other)])
    assert "no such image" in error_of([str(lp), str(tmp_path / "missing.png")])
    (tmp_path / "junk.png").write_bytes(b"not an image")
    assert "junk.png" in error_of([str(lp), str(tmp_path / "junk.png")])
    assert "--ply needs a calibration" in error_of([str(lp), str(rp), "--ply"])
    assert "both --fx and --baseline" in error_of([str(lp), str(rp), "--fx", "500"])
    assert "exactly one input" in error_of([str(lp), str(rp), "--video", "x.mp4"])
    (tmp_path / "bad.mp4").write_bytes(b"no video here")
    assert "cannot open" in error_of(["--video", str(tmp_path / "bad.mp4")])
    # output settings that cannot work fail before the model is built or --out is created
    for bad, message in ((["--png-scale", "0"], "--png-scale must be a positive"), (["--vmax", "0"], "--vmax must"),
                         (["--png-scale", "nan"], "--png-scale must be a positive"), (["--vmax", "inf"], "--vmax must"),
                         (["--fx", "inf", "--baseline", "4"], "must be finite"),
                         (["--colormap", "rainbowish"], "--colormap must be one of"),
                         (["--max-frames", "0"], "--max-frames must be >= 1")):
        assert message in error_of([str(lp), str(rp), *bad])
    assert main(["predict", str(lp), str(rp), "--model", "sgbm", "--out", str(tmp_path / "never"), "--vmax", "0"]) == 1
    assert not (tmp_path / "never").exists()
    (tmp_path / "c.txt").write_text("cam0=[500 0 128; 0 500 20; 0 0 1]\ncam1=[500 0 128; 0 500 20; 0 0 1]\n"
                                    "baseline=100\n")
    assert "--cx, --cy and --doffs go with --fx" in error_of([str(lp), str(rp), "--calib", str(tmp_path / "c.txt"),
                                                               "--cx", "3"])
    # the size error names the pair
    assert "pair 'pair_L'" in error_of([str(lp), str(other)])
    # a calibration for images of another size: every depth would be off by the ratio
    (tmp_path / "calib.txt").write_text("cam0=[2000 0 1000; 0 2000 800; 0 0 1]\ncam1=[2000 0 1000; 0 2000 800; 0 0 1]\n"
                                        "doffs=0\nbaseline=100\nwidth=2000\nheight=1600\n")
    err = error_of([str(lp), str(rp), "--calib", str(tmp_path / "calib.txt")])
    assert f"image is {W}x{H} but the calibration" in err and "2000x1600" in err
    # ... found before the network runs or any of the pair's files is written
    out = tmp_path / "o2"
    assert main(["predict", str(lp), str(rp), "--model", "sgbm", "--out", str(out), "--calib",
                 str(tmp_path / "calib.txt")]) == 1
    assert sorted(f.name for f in out.iterdir()) == ["predict.json"]
    # without a stated size, a principal point far outside the image tells the same
    (tmp_path / "far.txt").write_text("cam0=[500 0 640; 0 500 512; 0 0 1]\ncam1=[500 0 640; 0 500 512; 0 0 1]\n"
                                      "doffs=0\nbaseline=100\n")
    assert "far outside this" in error_of([str(lp), str(rp), "--calib", str(tmp_path / "far.txt")])
    # an unrectified rig's calibration (what SCARED ships) is not a rectified pair's
    mat = {"type_id": "opencv-matrix", "dt": "d"}
    raw = {"K1": {**mat, "rows": 3, "cols": 3, "data": [500, 0, 128, 0, 500, 20, 0, 0, 1]},
           "D1": {**mat, "rows": 1, "cols": 5, "data": [0.1, 0, 0, 0, 0]},
           "K2": {**mat, "rows": 3, "cols": 3, "data": [500, 0, 128, 0, 500, 20, 0, 0, 1]},
           "D2": {**mat, "rows": 1, "cols": 5, "data": [0.1, 0, 0, 0, 0]},
           "R": {**mat, "rows": 3, "cols": 3, "data": [1, 0, 0, 0, 1, 0, 0, 0, 1]},
           "T": {**mat, "rows": 3, "cols": 1, "data": [-4.2, 0, 0]}}
    (tmp_path / "raw_calib.json").write_text(json.dumps(raw))
    assert "unrectified rig" in error_of([str(lp), str(rp), "--calib", str(tmp_path / "raw_calib.json")])


def test_truncated_video_warns_that_outputs_stop_early(tmp_path):
    left, right = make_shifted_pair(H, W, SHIFT)
    frames = [np.concatenate([left, right], axis=0)] * 5
    _write_video(tmp_path / "v.avi", frames)
    data = (tmp_path / "v.avi").read_bytes()
    (tmp_path / "cut.avi").write_bytes(data[: int(len(data) * 0.6)])  # the header still says 5 frames
    with pytest.warns(UserWarning, match=r"announced 5 frames but only [0-4] could be read"):
        rc = main(["predict", "--video", str(tmp_path / "cut.avi"), "--layout", "stacked", "--model", "sgbm",
                   "--max-disp", "32", "--device", "cpu", "--out", str(tmp_path / "o")])
    assert rc == 0


def test_scaled_prediction_keeps_holes_holes():
    from stereomamba.inference.predictor import _resize_disparity

    disp = np.full((4, 8), 8.0, np.float32)
    disp[:, :3] = 0.0  # a hole, as SGBM leaves
    up = _resize_disparity(disp, 16, 8)
    assert set(np.unique(up).tolist()) <= {0.0, 16.0}  # no blend of 0 and 16 at the hole's edge
    assert (up[:, :5] == 0).all() and (up[:, 8:] == 16.0).all()
    np.testing.assert_allclose(_resize_disparity(np.full((4, 8), 8.0, np.float32), 16, 8), 16.0)


def test_video_layout_that_cannot_hold_two_views_is_an_error():
    # codecs round frame sizes to even numbers, so the check is exercised on the frame itself
    frame = np.zeros((81, 64, 3), np.uint8)
    with pytest.raises(ValueError, match="height 81 is odd"):
        split_stereo_frame(frame, "stacked", "v.mp4 frame 0")
    with pytest.raises(ValueError, match="width 63 is odd"):
        split_stereo_frame(frame[:80, :63], "side-by-side", "v.mp4 frame 0")
    top, bottom = split_stereo_frame(frame[:80], "stacked", "v.mp4 frame 0")
    assert top.shape == bottom.shape == (40, 64, 3)


def test_cuda_request_without_cuda(tmp_path, capsys):
    if _has_cuda():
        pytest.skip("this machine has CUDA")
    lp, rp = _write_pair(tmp_path / "in")
    assert main(["predict", str(lp), str(rp), "--model", "sgbm", "--device", "cuda", "--out", str(tmp_path)]) == 1
    assert "CUDA is not available" in capsys.readouterr().err


def _has_cuda():
    import torch

    return torch.cuda.is_available()


def test_folder_with_two_images_of_one_name_is_an_error(tmp_path, capsys):
    for i in range(2):
        left, right = make_shifted_pair(H, W, SHIFT, seed=i)
        write_image(tmp_path / "L" / f"{i:03d}.png", left)
        write_image(tmp_path / "R" / f"{i:03d}.png", right)
    write_image(tmp_path / "L" / "001.jpg", make_shifted_pair(H, W, SHIFT, seed=5)[0])
    rc = main(["predict", "--left-dir", str(tmp_path / "L"), "--right-dir", str(tmp_path / "R"),
               "--model", "sgbm", "--max-disp", "32", "--device", "cpu", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 1 and "001.jpg" in err and "001.png" in err and "share the name" in err


def test_colour_video_of_pairs_of_different_sizes_is_an_error_and_predict_json_says_so(tmp_path, capsys):
    sizes = {"000": W, "001": W - 16}  # the second pair is narrower: an mp4 cannot hold it
    for stem, w in sizes.items():
        left, right = make_shifted_pair(H, w, SHIFT)
        write_image(tmp_path / "L" / f"{stem}.png", left)
        write_image(tmp_path / "R" / f"{stem}.png", right)
    out = tmp_path / "o"
    rc = main(["predict", "--left-dir", str(tmp_path / "L"), "--right-dir", str(tmp_path / "R"),
               "--model", "sgbm", "--max-disp", "32", "--device", "cpu", "--out", str(out), "--save-video"])
    err = capsys.readouterr().err
    assert rc == 1 and f"this frame is {W - 16}x{H} but the video is {W}x{H}" in err
    summary = json.loads((out / "predict.json").read_text())
    assert summary["completed"] is False and "video is" in summary["error"]
    assert summary["frames"] == 2  # both pairs were predicted; the video write failed on the second
    # without the video the same folders are fine, and the summary says the run completed
    assert main(["predict", "--left-dir", str(tmp_path / "L"), "--right-dir", str(tmp_path / "R"),
                 "--model", "sgbm", "--max-disp", "32", "--device", "cpu", "--out", str(out), "--force"]) == 0
    summary = json.loads((out / "predict.json").read_text())
    assert summary["completed"] is True and summary["error"] is None and summary["frames"] == 2


def test_failure_mid_run_still_writes_predict_json(tmp_path, capsys):
    for stem in ("000", "001"):
        left, right = make_shifted_pair(H, W, SHIFT)
        write_image(tmp_path / "L" / f"{stem}.png", left)
        write_image(tmp_path / "R" / f"{stem}.png", right)
    (tmp_path / "R" / "001.png").write_bytes(b"corrupt")
    out = tmp_path / "o"
    rc = main(["predict", "--left-dir", str(tmp_path / "L"), "--right-dir", str(tmp_path / "R"),
               "--model", "sgbm", "--max-disp", "32", "--device", "cpu", "--out", str(out)])
    assert rc == 1 and "001.png" in capsys.readouterr().err
    summary = json.loads((out / "predict.json").read_text())
    assert summary["completed"] is False and "001.png" in summary["error"] and summary["frames"] == 1
    assert (out / "000_disp.pfm").is_file() and not (out / "001_disp.pfm").exists()


def test_depth_png_scale_for_a_metre_calibration_keeps_millimetres(tmp_path):
    lp, rp = _write_pair(tmp_path / "in")
    out = tmp_path / "out"
    fx, baseline = 700.0, 0.54  # KITTI-like, in metres: 1 px of disparity is 378 m away
    assert main(["predict", str(lp), str(rp), "--model", "sgbm", "--max-disp", "32", "--device", "cpu",
                 "--out", str(out), "--fx", str(fx), "--baseline", str(baseline)]) == 0
    depth_scale = json.loads((out / "predict.json").read_text())["depth"]["png"]["scale"]
    assert depth_scale == 128.0  # 378 * 128 <= 65535: resolution 1/128 m, where rounding to metres kept nothing
    depth = read_pfm(out / "pair_L_depth.pfm")
    depth16 = cv2.imread(str(out / "pair_L_depth16.png"), cv2.IMREAD_UNCHANGED).astype(np.float64)
    valid = depth > 0
    assert np.abs(depth16[valid] / depth_scale - depth[valid]).max() <= 0.5 / depth_scale + 1e-9
    # an explicit scale is honoured and recorded
    assert main(["predict", str(lp), str(rp), "--model", "sgbm", "--max-disp", "32", "--device", "cpu", "--force",
                 "--out", str(out), "--fx", str(fx), "--baseline", str(baseline), "--depth-png-scale", "1000"]) == 0
    assert json.loads((out / "predict.json").read_text())["depth"]["png"]["scale"] == 1000.0
    depth16 = cv2.imread(str(out / "pair_L_depth16.png"), cv2.IMREAD_UNCHANGED).astype(np.float64)
    np.testing.assert_allclose(depth16[valid] / 1000, depth[valid], atol=0.5e-3 + 1e-9)


def test_a_pair_too_small_at_the_network_is_refused_and_sgbm_reports_its_searched_range():
    from stereomamba.inference.predictor import Predictor, load_model_for_inference

    left, right = make_shifted_pair(96, 160, 4)
    predictor = Predictor(load_model_for_inference("default"), device="cpu", scale=0.1)
    with pytest.raises(ValueError, match=r"96x160 \(HxW\) pair at --scale 0.1 is 10x16 at the network, below 32 px"):
        predictor(left, right)
    # OpenCV searches max_disp rounded up to 16: that is the range outputs and colour maps need
    sgbm = Predictor(load_model_for_inference("sgbm", max_disp=50), device="cpu")
    assert sgbm.max_disp_for(160) == 64.0


def test_an_image_given_as_a_video_is_refused(tmp_path):
    from stereomamba.data.io import write_image
    from stereomamba.inference.sources import StereoVideoSource, TwoVideoSource

    write_image(tmp_path / "frame.png", np.zeros((8, 8, 3)))
    for make in (lambda: StereoVideoSource(tmp_path / "frame.png", "stacked"),
                 lambda: TwoVideoSource(tmp_path / "frame.png", tmp_path / "frame.png")):
        with pytest.raises(ValueError, match="frame.png: an image, not a video"):
            make()


def test_an_input_without_a_readable_frame_is_a_failed_run(tmp_path, capsys):
    writer = cv2.VideoWriter(str(tmp_path / "empty.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 5.0, (W, 2 * H))
    writer.release()  # a valid container with no frame in it
    out = tmp_path / "o"
    assert main(["predict", "--video", str(tmp_path / "empty.avi"), "--model", "sgbm", "--max-disp", "32",
                 "--device", "cpu", "--out", str(out)]) == 1
    assert "no frame could be read" in capsys.readouterr().err
    summary = json.loads((out / "predict.json").read_text())
    assert summary["completed"] is False and summary["frames"] == 0 and "no frame" in summary["error"]


def test_a_short_video_is_recorded_even_under_max_frames(tmp_path):
    left, right = make_shifted_pair(H, W, SHIFT)
    _write_video(tmp_path / "v.avi", [np.concatenate([left, right], axis=0)] * 5)
    data = (tmp_path / "v.avi").read_bytes()
    (tmp_path / "cut.avi").write_bytes(data[: int(len(data) * 0.5)])  # the header still says 5 frames
    out = tmp_path / "o"
    with pytest.warns(UserWarning, match=r"announced 5 frames but only [1-3] could be read"):
        assert main(["predict", "--video", str(tmp_path / "cut.avi"), "--model", "sgbm", "--max-disp", "32",
                     "--device", "cpu", "--out", str(out), "--max-frames", "4"]) == 0
    summary = json.loads((out / "predict.json").read_text())
    assert summary["frames_announced"] == 5 and summary["frames_missing"] == 4 - summary["frames"] > 0


def test_colour_video_of_odd_sized_pairs_keeps_every_pixel(tmp_path):
    h, w = 41, 255
    lp, rp = _write_pair(tmp_path / "in", h=h, w=w)
    out = tmp_path / "o"
    assert main(["predict", str(lp), str(rp), "--model", "sgbm", "--max-disp", "32", "--device", "cpu",
                 "--out", str(out), "--save-video"]) == 0
    cap = cv2.VideoCapture(str(out / "disparity_color.mp4"))
    ok, frame = cap.read()
    cap.release()
    assert ok and frame.shape[:2] == (h + 1, w + 1)  # padded to even with black, not cropped
    # the padding is black (mp4 blurs a little colour into it)
    assert frame[-1].mean() < 0.5 * frame[h // 2].mean() and frame[:, -1].mean() < 0.5 * frame[:, w // 2].mean()


def test_depth_calibration_numbers_and_units():
    from stereomamba.inference.calibration import from_stereo_calibration
    from stereomamba.inference.outputs import DepthCalibration

    for bad in ({"fx": float("nan"), "baseline": 4}, {"fx": 100, "baseline": float("inf")},
                {"fx": 100, "baseline": 4, "cx": float("nan")}):
        with pytest.raises(ValueError, match="finite|fx > 0"):
            DepthCalibration(**bad)
    # a negative doffs moves the 1 px disparity farther: the depth PNG scale must hold it
    calib = DepthCalibration(2000.0, 4.0, doffs=-0.5)
    assert calib.farthest_depth() == pytest.approx(2000 * 4 / 0.5)
    kitti = from_stereo_calibration({"fx": 700.0, "baseline": 0.54, "units": "m", "source": "calib/000000.txt"})
    assert kitti.units == "m"
    # an OpenCV file states no unit: none is claimed (its baseline may be in metres)
    assert from_stereo_calibration({"fx": 700.0, "baseline": 0.12, "units": "mm", "source": "s.json"}).units == ""
    with pytest.raises(ValueError, match="fy=-1"):
        DepthCalibration(100.0, 4.0, fy=-1.0)


def test_colour_video_refuses_pairs_that_differ_only_by_the_odd_pixel(tmp_path):
    from stereomamba.inference.outputs import ColorVideoWriter

    video = ColorVideoWriter(tmp_path / "v.mp4", 10.0, 64.0)
    video.add(np.full((375, 1242), 10.0, np.float32))  # both KITTI sizes pad to 376x1242
    with pytest.raises(ValueError, match="1241x376 but the video is 1242x375"):
        video.add(np.full((376, 1241), 10.0, np.float32))
    video.close()


def test_a_frame_the_png_cannot_hold_writes_none_of_its_files(tmp_path):
    from stereomamba.inference.outputs import OutputOptions, write_frame_outputs

    # e.g. a wider pair through an exported graph, whose range grows with the width
    opts = OutputOptions(tmp_path, png_scale=256.0, vmax=64.0)
    disp = np.full((4, 6), 300.0, np.float32)  # 300 * 256 > 65535
    with pytest.raises(ValueError, match="frame 'b'.*exceeds.*smaller --png-scale"):
        write_frame_outputs(opts, "b", disp, np.zeros((4, 6, 3), np.float32))
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("dtype", ["bfloat16", "float16"])
def test_weights_saved_in_half_precision_predict_from_the_cli(tmp_path, dtype):
    import torch

    from stereomamba.checkpoint import save_model
    from stereomamba.registry import create_model

    torch.manual_seed(0)
    save_model(create_model("stereomamba-tiny").to(getattr(torch, dtype)), tmp_path / "w")
    left, right = make_shifted_pair(64, 96, 3)
    write_image(tmp_path / "l.png", left)
    write_image(tmp_path / "r.png", right)
    for run_dtype in ("float32", "bfloat16"):
        out = tmp_path / f"out_{run_dtype}"
        assert main(["predict", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--weights", str(tmp_path / "w"),
                     "--dtype", run_dtype, "--out", str(out)]) == 0
        assert np.isfinite(read_pfm(out / "l_disp.pfm")).all()


def _predict(*extra, out):
    return main(["predict", *extra, "--model", "sgbm", "--max-disp", "32", "--device", "cpu", "--out", str(out)])


def test_an_earlier_run_in_out_is_refused_and_replaced_whole_with_force(tmp_path, capsys):
    folder = tmp_path / "in"
    for name in ("a", "b"):
        for side, image in zip(("L", "R"), make_shifted_pair(H, W, SHIFT, seed=len(name))):
            write_image(folder / side / f"{name}.png", image)
    out = tmp_path / "o"
    assert _predict("--left-dir", str(folder / "L"), "--right-dir", str(folder / "R"), "--fx", "500", "--baseline",
                    "4", "--ply", out=out) == 0
    earlier = json.loads((out / "predict.json").read_text())["files"]
    assert {"a_disp.pfm", "b_disp16.png", "a_depth.pfm", "b.ply"} <= set(earlier)
    (out / "notes.txt").write_text("mine")  # not predict's: never touched
    capsys.readouterr()
    left, right = folder / "L" / "a.png", folder / "R" / "a.png"
    assert _predict(str(left), str(right), out=out) == 1
    assert "holds an earlier predict run" in capsys.readouterr().err and (out / "b.ply").is_file()
    assert _predict(str(left), str(right), "--force", out=out) == 0
    # only this run's files are left beside predict.json (no depth or PLY of the earlier run)
    now = json.loads((out / "predict.json").read_text())["files"]
    assert sorted(p.name for p in out.iterdir()) == sorted(now + ["predict.json", "notes.txt"])
    assert set(now) == {"a_disp.pfm", "a_disp16.png", "a_color.png"}


def test_max_frames_never_reads_the_pair_after_the_last(tmp_path):
    folder = tmp_path / "in"
    for name in ("a1", "a2"):
        for side, image in zip(("L", "R"), make_shifted_pair(H, W, SHIFT)):
            write_image(folder / side / f"{name}.png", image)
    (folder / "L" / "a2.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    assert _predict("--left-dir", str(folder / "L"), "--right-dir", str(folder / "R"), "--max-frames", "1",
                    out=tmp_path / "o") == 0


def test_two_videos_with_other_lengths_or_rates_are_refused_before_any_frame(tmp_path, capsys):
    left, right = make_shifted_pair(H, W, SHIFT)
    _write_video(tmp_path / "l.avi", [left] * 5)
    _write_video(tmp_path / "r.avi", [right] * 2)
    out = tmp_path / "o"
    assert _predict("--left-video", str(tmp_path / "l.avi"), "--right-video", str(tmp_path / "r.avi"), out=out) == 1
    assert "has 5 frames but" in capsys.readouterr().err and not (out / "frame_000000_disp.pfm").exists()
    # within the shorter one, --max-frames makes it fine
    assert _predict("--left-video", str(tmp_path / "l.avi"), "--right-video", str(tmp_path / "r.avi"),
                    "--max-frames", "2", out=tmp_path / "o2") == 0
    writer = cv2.VideoWriter(str(tmp_path / "r25.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (W, H))
    for _ in range(5):
        writer.write(np.ascontiguousarray((right[..., ::-1] * 255).round().astype(np.uint8)))
    writer.release()
    capsys.readouterr()
    assert _predict("--left-video", str(tmp_path / "l.avi"), "--right-video", str(tmp_path / "r25.avi"),
                    out=tmp_path / "o3") == 1
    assert "runs at 5 fps but" in capsys.readouterr().err


@pytest.mark.parametrize("extra, message", [
    (["--doffs", "5"], "--doffs describe"),
    (["--cx", "5", "--cy", "7"], "--cx, --cy describe"),
    (["--depth-png-scale", "4"], "--depth-png-scale describe"),
    (["--layout", "side-by-side"], "--layout describes a --video"),
])
def test_options_that_would_have_no_effect_are_refused(tmp_path, capsys, extra, message):
    left, right = _write_pair(tmp_path)
    assert _predict(str(left), str(right), *extra, out=tmp_path / "o") == 1
    assert message in capsys.readouterr().err


def test_sgbm_records_where_and_how_it_really_ran(tmp_path):
    left, right = _write_pair(tmp_path)
    with pytest.warns(UserWarning, match="--dtype bf16 do.es. not apply"):
        assert _predict(str(left), str(right), "--dtype", "bf16", out=tmp_path / "o") == 0
    summary = json.loads((tmp_path / "o" / "predict.json").read_text())
    assert summary["dtype"] == "n/a (OpenCV, 8-bit images)" and summary["device"] == "cpu (OpenCV)"


def test_fps_leaves_out_the_first_frame():
    from stereomamba.cli.predict import network_fps

    assert network_fps([5.0, 0.5, 0.5]) == pytest.approx(2.0)
    assert network_fps([0.25]) == pytest.approx(4.0) and network_fps([]) == 0.0


def test_a_depth_png_scale_too_fine_for_the_scene_says_what_it_lost(tmp_path):
    left, right = _write_pair(tmp_path)  # disparity ~6 px: depth ~350 at fx 500, B 4.2
    with pytest.warns(UserWarning, match=r"pixel\(s\) lie beyond 63.999 .* are 0 in its depth16.png"):
        assert _predict(str(left), str(right), "--fx", "500", "--baseline", "4.2", "--depth-png-scale", "1024",
                        out=tmp_path / "o") == 0


def test_a_predict_json_without_a_file_list_is_replaced_only_with_force(tmp_path, capsys):
    left, right = _write_pair(tmp_path)
    out = tmp_path / "o"
    out.mkdir()
    (out / "predict.json").write_text(json.dumps({"completed": True, "frames": 3}))  # an older version's
    assert _predict(str(left), str(right), out=out) == 1
    assert "does not list its run's files" in capsys.readouterr().err
    with pytest.warns(UserWarning, match="lists no files: only it is replaced"):
        assert _predict(str(left), str(right), "--force", out=out) == 0
    assert "pair_L_disp.pfm" in json.loads((out / "predict.json").read_text())["files"]


def test_the_default_depth_png_scale_stores_every_disparity_it_promises_with_a_negative_doffs(tmp_path):
    import warnings

    from stereomamba.inference.outputs import (
        DepthCalibration,
        OutputOptions,
        png_scale_for,
        write_frame_outputs,
    )

    calib = DepthCalibration(fx=1000.0, baseline=5.0, doffs=-20.0)  # rectified without zero-disparity alignment
    opts = OutputOptions(tmp_path, calib=calib, depth_scale=png_scale_for(calib.farthest_depth(), largest=2.0**16))
    disp = np.full((8, 16), 20.5, np.float32)  # d + doffs = 0.5: beyond what the default promises
    disp[:, 8:] = 21.0  # d + doffs = 1: depth 5000, which the default scale must store
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        write_frame_outputs(opts, "f", disp, np.zeros((8, 16, 3), np.float32))
    stored = cv2.imread(str(tmp_path / "f_depth16.png"), cv2.IMREAD_UNCHANGED)
    assert (stored[:, 8:] / opts.depth_scale == pytest.approx(5000.0, abs=0.5 / opts.depth_scale))


def test_the_demo_pair_stays_matchable_in_narrow_images(tmp_path):
    # the bundled model's range is 96 px: the demo's ground truth must still fit a 64 px wide pair
    assert main(["demo", "--size", "64x64", "--out", str(tmp_path / "d")]) == 0


@pytest.mark.parametrize("case, message", [
    ("outside", "not a file predict writes"),
    ("folder", "is a folder where the earlier run wrote a file"),
    ("input", "is an input of this run"),
])
def test_force_never_removes_what_predict_did_not_write(tmp_path, capsys, case, message):
    left, right = _write_pair(tmp_path / "in")
    out = tmp_path / "o"
    assert _predict(str(left), str(right), out=out) == 0
    record = json.loads((out / "predict.json").read_text())
    (out / "notes.txt").write_text("mine")
    if case == "outside":
        record["files"].append("../elsewhere/notes.txt")
    elif case == "folder":
        (out / "pair_L_disp16.png").unlink()
        (out / "pair_L_disp16.png").mkdir()
    (out / "predict.json").write_text(json.dumps(record))
    capsys.readouterr()
    args = (str(out / "pair_L_color.png"), str(out / "pair_L_color.png")) if case == "input" else (str(left), str(right))
    assert _predict(*args, "--force", out=out) == 1
    assert message in capsys.readouterr().err
    # nothing was removed: the earlier run is whole, the user's file untouched
    assert (out / "notes.txt").read_text() == "mine" and (out / "pair_L_disp.pfm").is_file()


def test_a_folder_in_the_place_of_predict_json_is_refused_before_work(tmp_path, capsys):
    left, right = _write_pair(tmp_path / "in")
    (tmp_path / "o" / "predict.json").mkdir(parents=True)
    assert _predict(str(left), str(right), out=tmp_path / "o") == 1
    assert "is in the way" in capsys.readouterr().err
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == ["predict.json"]


def test_the_depth_png_warning_comes_once_per_run(tmp_path):
    import warnings

    folder = tmp_path / "in"
    for name in ("a", "b", "c"):
        for side, image in zip(("L", "R"), make_shifted_pair(H, W, SHIFT)):
            write_image(folder / side / f"{name}.png", image)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert _predict("--left-dir", str(folder / "L"), "--right-dir", str(folder / "R"), "--fx", "500",
                        "--baseline", "4.2", "--depth-png-scale", "1024", out=tmp_path / "o") == 0
    assert sum("depth16.png" in str(w.message) for w in caught) == 1


@pytest.mark.parametrize("frames, refused_up_front", [((5, 4), False), ((5, 3), True)])
def test_two_video_header_counts_a_frame_apart_are_left_to_the_end_check(tmp_path, capsys, frames, refused_up_front):
    left, right = make_shifted_pair(H, W, SHIFT)
    _write_video(tmp_path / "l.avi", [left] * frames[0])
    _write_video(tmp_path / "r.avi", [right] * frames[1])
    out = tmp_path / "o"
    assert _predict("--left-video", str(tmp_path / "l.avi"), "--right-video", str(tmp_path / "r.avi"), out=out) == 1
    assert ("has 5 frames but" in capsys.readouterr().err) == refused_up_front
    assert (out / "frame_000000_disp.pfm").exists() != refused_up_front


def test_force_replaces_the_outputs_of_inputs_with_colons_in_their_names(tmp_path):
    folder = tmp_path / "in"
    for side, image in zip(("L", "R"), make_shifted_pair(H, W, SHIFT)):
        write_image(folder / f"c:scan_{side}.png", image)  # an ordinary POSIX name
    args = (str(folder / "c:scan_L.png"), str(folder / "c:scan_R.png"))
    assert _predict(*args, out=tmp_path / "o") == 0
    assert _predict(*args, "--force", out=tmp_path / "o") == 0


def test_a_depth_that_rounds_into_the_png_is_not_reported_lost(tmp_path):
    import warnings

    from stereomamba.inference.outputs import DepthCalibration, OutputOptions, write_frame_outputs

    calib = DepthCalibration(fx=1000.0, baseline=65.5353)  # d = 1 px: depth 65535.3, stored as 65535
    opts = OutputOptions(tmp_path, calib=calib, depth_scale=1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        write_frame_outputs(opts, "f", np.ones((4, 4), np.float32), np.zeros((4, 4, 3), np.float32))
    assert (cv2.imread(str(tmp_path / "f_depth16.png"), cv2.IMREAD_UNCHANGED) == 65535).all()
