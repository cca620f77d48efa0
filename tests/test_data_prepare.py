"""scared-prepare / stereomis-prepare on scenes rendered from known geometry through a known,
distorted stereo rig: the produced disparity must match the analytic one (< 0.1 px)."""

from __future__ import annotations

import configparser
import io as pyio
import tarfile

import cv2
import numpy as np
import pytest
import tifffile

from stereomamba.data import build_dataset, io
from stereomamba.data.prepare import scared_prepare, stereomis_prepare
from stereomamba.geometry import StereoCalibration

W, H = 160, 128
K1 = np.array([[150.0, 0, 81.3], [0, 149.0, 63.1], [0, 0, 1]])
K2 = np.array([[151.0, 0, 78.4], [0, 150.5, 65.2], [0, 0, 1]])
D1 = np.array([[-0.15, 0.03, 0.001, -0.0008, 0.0]])
D2 = np.array([[-0.13, 0.02, -0.0006, 0.0005, 0.0]])
R = cv2.Rodrigues(np.array([0.012, -0.018, 0.004]))[0]
T = np.array([[-4.2], [0.06], [0.08]])  # mm: the right camera sits 4.2 mm to the right


def _surfaces(origin, dirs, sphere_centre):
    """Nearest hit of rays on a tilted plane Z = 70 + 0.3 X + 0.2 Y and a sphere (radius 11 mm)."""
    n = np.array([-0.3, -0.2, 1.0])
    t_plane = (70.0 - origin @ n) / (dirs @ n)
    oc = origin - sphere_centre
    b = dirs @ oc
    a = (dirs * dirs).sum(-1)
    disc = b * b - a * ((oc * oc).sum() - 11.0 ** 2)
    t_sphere = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
    t = np.minimum(t_plane, np.where(t_sphere > 0, t_sphere, np.inf))
    return origin + t[..., None] * dirs


def _rays(K, D):
    uv = np.stack(np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64)), -1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-15)
    if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4
        xy = cv2.undistortPointsIter(uv, K, D, np.eye(3), np.eye(3), crit)
    else:  # OpenCV 5 folded the criteria into undistortPoints
        xy = cv2.undistortPoints(uv, K, D, R=np.eye(3), P=np.eye(3), criteria=crit)
    xy = xy.reshape(H, W, 2)
    # check the inversion: re-distorting must land back on the pixel centres
    back, _ = cv2.projectPoints(np.concatenate([xy.reshape(-1, 2), np.ones((H * W, 1))], 1), np.zeros(3),
                                np.zeros(3), K, D)
    assert np.abs(back.reshape(H, W, 2) - uv.reshape(H, W, 2)).max() < 1e-6
    return np.concatenate([xy, np.ones((H, W, 1))], -1)


def _texture(points):
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    r = 0.5 + 0.3 * np.sin(1.1 * x + 0.3 * z) * np.cos(0.9 * y)
    g = 0.5 + 0.3 * np.sin(0.7 * y - 0.5 * x + 1.0)
    b = 0.5 + 0.3 * np.cos(0.8 * x + 0.6 * y)
    return np.stack([r, g, b], -1)


def _render(sphere_centre):
    """Raw left/right images and the raw left point map (mm), like one SCARED frame."""
    left_pts = _surfaces(np.zeros(3), _rays(K1, D1), sphere_centre)
    # right rays in the left frame: X_right = R X_left + T
    origin = (-R.T @ T).ravel()
    right_pts = _surfaces(origin, _rays(K2, D2) @ R, sphere_centre)
    return _texture(left_pts), _texture(right_pts), left_pts


def _analytic_disparity(calib: StereoCalibration, sphere_centre):
    """For every rectified left pixel: its ray, the surface it hits, and that point's disparity."""
    m = calib.matrices
    P1, P2 = m["P1"], m["P2"]
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rect_dirs = np.stack([(u - P1[0, 2]) / P1[0, 0], (v - P1[1, 2]) / P1[1, 1], np.ones_like(u)], -1)
    pts = _surfaces(np.zeros(3), rect_dirs @ m["R1"], sphere_centre)  # R1^T applied to each ray
    pr = pts @ m["R1"].T
    xl = P1[0, 0] * pr[..., 0] / pr[..., 2] + P1[0, 2]
    xr = (P2[0, 0] * pr[..., 0] + P2[0, 3]) / pr[..., 2] + P2[0, 2]
    return xl - xr


def _write_calibration_yaml(path):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in (("K1", K1), ("D1", D1), ("K2", K2), ("D2", D2), ("R", R), ("T", T)):
        fs.write(key, value)
    fs.release()


SPHERES = (np.array([4.0, -3.0, 52.0]), np.array([-6.0, 4.0, 48.0]))


def _scared_keyframe(root, with_video):
    kf = root / "dataset_8" / "keyframe_2"
    kf.mkdir(parents=True)
    _write_calibration_yaml(kf / "endoscope_calibration.yaml")
    left, right, points = _render(SPHERES[0])
    points[:, :4] = 0  # an unknown strip, as the structured light leaves
    io.write_image(kf / "Left_Image.png", left)
    io.write_image(kf / "Right_Image.png", right)
    tifffile.imwrite(kf / "left_depth_map.tiff", points.astype(np.float32), photometric="minisblack")
    if with_video:
        (kf / "data").mkdir()
        writer = cv2.VideoWriter(str(kf / "data" / "rgb.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 5, (W, 2 * H))
        with tarfile.open(kf / "data" / "scene_points.tar.gz", "w:gz") as tar:
            for i, centre in enumerate(SPHERES):
                left, right, points = _render(centre)
                writer.write(np.rint(np.concatenate([left, right], 0)[..., ::-1] * 255).astype(np.uint8))
                buf = pyio.BytesIO()
                # the second frame's map stacks left over right points, as some releases do
                stacked = points if i == 0 else np.concatenate([points, np.zeros_like(points)], 0)
                tifffile.imwrite(buf, stacked.astype(np.float32), photometric="minisblack")
                info = tarfile.TarInfo(f"scene_points{i:06d}.tiff")
                info.size = buf.getbuffer().nbytes
                buf.seek(0)
                tar.addfile(info, buf)
        writer.release()
    return kf


def _warp_error(left, right, disp, mask):
    xs, ys = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    warped = cv2.remap(right, xs - disp.astype(np.float32), ys, cv2.INTER_LINEAR)
    return np.abs(warped - left).max(-1)[mask]


def test_scared_prepare_keyframe_matches_analytic_disparity(tmp_path):
    _scared_keyframe(tmp_path / "raw", with_video=False)
    scared_prepare(tmp_path / "raw", tmp_path / "out")
    kf_out = tmp_path / "out" / "test_data" / "dataset_8" / "keyframe_2"
    calib = StereoCalibration.load(kf_out / "stereo_calib.json")
    disp = io.read_disparity(kf_out / "data" / "disparity" / "000000.png", "scared")
    truth = _analytic_disparity(calib, SPHERES[0])
    defined = disp > 0
    assert defined.mean() > 0.8
    err = np.abs(disp - truth)[defined]
    assert err.max() < 0.1, f"max error {err.max():.3f} px"
    # the rectified images agree with that disparity (rows aligned, right view shifted by d)
    left = io.read_image(kf_out / "data" / "left_rectified" / "000000.png")
    right = io.read_image(kf_out / "data" / "right_rectified" / "000000.png")
    inner = defined & (truth < np.arange(W)[None, :] - 2)
    inner[:3], inner[-3:], inner[:, -3:] = False, False, False
    assert np.median(_warp_error(left, right, truth, inner)) < 0.02
    coverage = (kf_out / "coverage.csv").read_text().splitlines()
    assert coverage[0] == "frame,coverage" and coverage[1].startswith("000000,")
    assert float(coverage[1].split(",")[1]) == pytest.approx(defined.mean(), abs=1e-5)
    # and the processed tree is what build_dataset("scared") reads
    ds = build_dataset("scared", tmp_path / "out", split="test", datasets=[8])
    s = ds[0]
    assert (s["dataset"], s["keyframe"]) == (8, 2) and s["calib"]["fx"] == pytest.approx(calib.fx)


def test_scared_prepare_video_frames_and_splat(tmp_path):
    _scared_keyframe(tmp_path / "raw", with_video=True)
    summary = scared_prepare(tmp_path / "raw", tmp_path / "out")
    assert summary["dataset_8/keyframe_2"]["frames"] == 2
    kf_out = tmp_path / "out" / "test_data" / "dataset_8" / "keyframe_2"
    calib = StereoCalibration.load(kf_out / "stereo_calib.json")
    for i, centre in enumerate(SPHERES):
        disp = io.read_disparity(kf_out / "data" / "disparity" / f"{i:06d}.png", "scared")
        defined = disp > 0
        assert defined.mean() > 0.8
        assert np.abs(disp - _analytic_disparity(calib, centre))[defined].max() < 0.1
    left = io.read_image(kf_out / "data" / "left_rectified" / "000001.png")
    assert left.shape == (H, W, 3)
    # the toolkit's forward splatting: right where defined up to its pixel rounding
    scared_prepare(tmp_path / "raw", tmp_path / "splat", method="splat", use_video=False)
    disp = io.read_disparity(tmp_path / "splat" / "test_data" / "dataset_8" / "keyframe_2" / "data" / "disparity"
                             / "000000.png", "scared")
    err = np.abs(disp - _analytic_disparity(calib, SPHERES[0]))[disp > 0]
    assert (disp > 0).mean() > 0.5 and np.median(err) < 0.1


def test_scared_prepare_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="endoscope_calibration.yaml"):
        scared_prepare(tmp_path, tmp_path / "out")


def _stereomis_sequence(root):
    seq = root / "P2_3"
    seq.mkdir(parents=True)
    ini = configparser.ConfigParser()
    for section, K, D in (("StereoLeft", K1, D1), ("StereoRight", K2, D2)):
        values = {"fc_x": K[0, 0], "fc_y": K[1, 1], "cc_x": K[0, 2], "cc_y": K[1, 2],
                  **{f"kc_{i}": (D[0, i] if i < 5 else 0.0) for i in range(8)}, "res_x": W, "res_y": H}
        ini[section] = {k: repr(float(v)) if not isinstance(v, int) else str(v) for k, v in values.items()}
    ini["StereoRight"].update({f"R_{i}": repr(float(v)) for i, v in enumerate(R.ravel())})
    ini["StereoRight"].update({f"T_{i}": repr(float(v)) for i, v in enumerate(T.ravel())})
    with open(seq / "StereoCalibration.ini", "w") as f:
        ini.write(f)
    left, right, _ = _render(SPHERES[1])
    frame = np.rint(np.concatenate([left, right], 0)[..., ::-1] * 255).astype(np.uint8)
    writer = cv2.VideoWriter(str(seq / "video.avi"), cv2.VideoWriter_fourcc(*"FFV1"), 5, (W, 2 * H))
    for _ in range(5):
        writer.write(frame)
    writer.release()


def test_stereomis_prepare_rectifies_from_the_ini(tmp_path):
    _stereomis_sequence(tmp_path / "raw")
    summary = stereomis_prepare(tmp_path / "raw", tmp_path / "out", every=2)
    assert summary == {"P2_3": 3}
    seq = tmp_path / "out" / "P2_3"
    assert sorted(p.name for p in (seq / "left").iterdir()) == ["000000.png", "000002.png", "000004.png"]
    calib = StereoCalibration.load(seq / "stereo_calib.json")
    truth = _analytic_disparity(calib, SPHERES[1])
    left = io.read_image(seq / "left" / "000002.png")
    right = io.read_image(seq / "right" / "000002.png")
    mask = (truth < np.arange(W)[None, :] - 2) & (left.sum(-1) > 0)
    mask[:3], mask[-3:] = False, False
    err = _warp_error(left, right, truth, mask)
    # rows aligned and shifted by exactly the analytic disparity (8-bit quantisation aside)
    assert np.median(err) < 0.02
    assert np.median(_warp_error(left, right, truth + 1.0, mask)) > 2 * np.median(err)
    ds = build_dataset("stereomis", tmp_path / "out")
    assert len(ds) == 3 and ds[0]["calib"]["baseline"] == pytest.approx(float(np.linalg.norm(T)))


# ---------------------------------------------------------------------------------------------
# the scared-challenge protocol: depth back in the raw (distorted, unrectified) left camera


def _raw_calibration() -> StereoCalibration:
    return StereoCalibration(fx=1.0, fy=1.0, cx=0.0, cy=0.0, baseline=1.0,
                             matrices={"K1": K1, "D1": D1, "K2": K2, "D2": D2, "R": R, "T": T})


def _smooth_pixels(z: np.ndarray) -> np.ndarray:
    """Raw pixels whose 5×5 neighbourhood lies on one surface (no depth edge to interpolate over)."""
    edge = (np.abs(np.diff(z, axis=0, prepend=z[:1])) > 0.5) | (np.abs(np.diff(z, axis=1, prepend=z[:, :1])) > 0.5)
    return ~(cv2.dilate(edge.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0)


@pytest.mark.parametrize("alpha", [0.0, 1.0])
def test_depth_in_raw_left_frame_reproduces_the_rendered_points(alpha):
    from stereomamba.geometry import depth_in_raw_left_frame, stereo_rectify

    rect = stereo_rectify(_raw_calibration(), size=(W, H), alpha=alpha)
    _, _, points = _render(SPHERES[0])
    z = points[..., 2]
    depth, inside = depth_in_raw_left_frame(_analytic_disparity(rect.calib, SPHERES[0]), rect.calib, (W, H))
    smooth = _smooth_pixels(z) & inside
    assert smooth.mean() > 0.6
    # the analytic rectified disparity, mapped back through R1 and the distortion, lands on the
    # rendered raw point's depth (up to bilinear sampling of a curved disparity: micrometres)
    err = np.abs(depth - z)[smooth]
    assert np.median(err) < 1e-4 and err.max() < 0.02, (np.median(err), err.max())
    if alpha == 0.0:  # the rectified view crops the distorted corners: their rays leave it
        assert not inside[0, 0] and not inside[-1, -1] and inside[H // 2, W // 2]
    else:
        assert inside.mean() > 0.99


def test_gather_leaves_a_small_depth_step_a_hole_rather_than_blending_it():
    # two fronto-parallel planes 1.6 % apart in depth (under the 2 % depth rule): at this rig's
    # ~15 px a 0.25 px step, which a blend across it would turn into values up to 0.12 px off
    from stereomamba.data.prepare import disparity_by_gather
    from stereomamba.geometry import stereo_rectify

    def depth_of(directions):
        return np.where(directions[..., 0] / directions[..., 2] < 0.02, 50.0, 50.8)

    rays = _rays(K1, D1)
    points = rays * depth_of(rays)[..., None]
    rect = stereo_rectify(_raw_calibration(), size=(W, H), alpha=0.0)
    m = rect.calib.matrices
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    dirs = np.stack([(u - m["P1"][0, 2]) / m["P1"][0, 0], (v - m["P1"][1, 2]) / m["P1"][1, 1], np.ones_like(u)], -1)
    raw_dirs = dirs @ m["R1"]  # R1^T applied to each rectified ray
    truth_pts = raw_dirs / raw_dirs[..., 2:] * depth_of(raw_dirs)[..., None]
    pr = truth_pts @ m["R1"].T
    truth = (m["P1"][0, 0] * pr[..., 0] / pr[..., 2] + m["P1"][0, 2]) - (
        (m["P2"][0, 0] * pr[..., 0] + m["P2"][0, 3]) / pr[..., 2] + m["P2"][0, 2])
    disp = disparity_by_gather(points, rect)
    defined = disp > 0
    assert defined.mean() > 0.9
    assert np.abs(disp - truth)[defined].max() < 0.1


def test_depth_in_raw_left_frame_does_not_blend_holes_into_new_depths():
    from stereomamba.geometry import depth_in_raw_left_frame, stereo_rectify

    rect = stereo_rectify(_raw_calibration(), size=(W, H), alpha=0.0)
    full = np.full((H, W), 20.0, np.float32)
    holed = full.copy()
    holed[:, W // 2] = 0.0  # e.g. an SGBM column without a match
    reference, _ = depth_in_raw_left_frame(full, rect.calib, (W, H))
    depth, _ = depth_in_raw_left_frame(holed, rect.calib, (W, H))
    # each raw pixel has the full map's depth or none: half-weight blends with 0 would double it
    assert (depth == 0).any() and (depth > 0).mean() > 0.9
    np.testing.assert_allclose(depth[depth > 0], reference[depth > 0], rtol=1e-6)


def test_scared_challenge_protocol_end_to_end(tmp_path):
    from stereomamba.inference.evaluation import EvalOptions, evaluate

    _scared_keyframe(tmp_path / "raw", with_video=True)
    scared_prepare(tmp_path / "raw", tmp_path / "out", original_depth=True)
    kf_out = tmp_path / "out" / "test_data" / "dataset_8" / "keyframe_2"
    calib = StereoCalibration.load(kf_out / "stereo_calib.json")
    ds = build_dataset("scared", tmp_path / "out", split="test", datasets=[8])
    truths = [_analytic_disparity(calib, centre) for centre in SPHERES]
    gts = []
    for i, centre in enumerate(SPHERES):
        _, _, points = _render(centre)
        stored = ds[i]["depth_original"].numpy()
        # the written GT is the point map's z, exactly (float32, lossless)
        np.testing.assert_array_equal(stored, points[..., 2].astype(np.float32))
        gts.append(stored.astype(np.float64))

    def oracle(scale):
        frames = iter(truths)
        return lambda left, right: next(frames) * scale

    _, exact = evaluate(oracle(1.0), ds, EvalOptions("scared-challenge"), progress=False)
    _, biased = evaluate(oracle(1.25), ds, EvalOptions("scared-challenge"), progress=False)
    assert exact["overall_mean_over"] == "datasets" and set(exact["datasets"]) == {"dataset_8"}
    # a perfect disparity errs only where bilinear sampling straddles the sphere's rim
    assert exact["overall"]["depth_mae"] < 0.3
    # 1.25x the disparity is 0.8x the depth: the error is 0.2 z, computed from the GT alone
    expected = np.mean([0.2 * gt[gt > 0].mean() for gt in gts])
    assert biased["overall"]["depth_mae"] == pytest.approx(expected, abs=exact["overall"]["depth_mae"] + 0.02)
    assert biased["overall"]["depth_mae"] > 5 * exact["overall"]["depth_mae"]
    # without the raw-camera GT the protocol says how to get it
    plain = tmp_path / "plain"
    scared_prepare(tmp_path / "raw", plain, use_video=False)
    with pytest.raises(ValueError, match="--original-depth"):
        evaluate(oracle(1.0), build_dataset("scared", plain, split="test", datasets=[8]),
                 EvalOptions("scared-challenge"), progress=False)


def test_raw_frame_mapping_and_depth_gt_refuse_bad_input(tmp_path):
    from stereomamba.data.datasets import PairEntry, load_entry
    from stereomamba.geometry import CalibrationError, depth_in_raw_left_frame

    rectified_only = StereoCalibration(fx=100.0, fy=100.0, cx=5.0, cy=5.0, baseline=4.0, source="x/stereo_calib.json")
    with pytest.raises(CalibrationError, match=r"x/stereo_calib.json: mapping back .* needs K1, D1, R1, P1"):
        depth_in_raw_left_frame(np.ones((H, W)), rectified_only, (W, H))
    left, right = tmp_path / "l.png", tmp_path / "r.png"
    io.write_image(left, np.zeros((H, W, 3)))
    io.write_image(right, np.zeros((H, W, 3)))
    tifffile.imwrite(tmp_path / "points.tiff", np.zeros((H, W, 3), np.float32), photometric="minisblack")
    with pytest.raises(io.DataFormatError, match="points.tiff: expected an H×W float depth map"):
        load_entry(PairEntry("x", left, right, depth_original=tmp_path / "points.tiff"))


# ---------------------------------------------------------------------------------------------
# converters never mix runs, never drop frames silently, and name the bad input


def _rewrite_archive(kf, edit):
    """Replace data/scene_points.tar.gz by ``edit(members)``, members a list of (name, bytes)."""
    path = kf / "data" / "scene_points.tar.gz"
    with tarfile.open(path) as tar:
        members = [(m.name, tar.extractfile(m).read()) for m in tar.getmembers()]
    with tarfile.open(path, "w:gz") as tar:
        for name, data in edit(members):
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, pyio.BytesIO(data))


def _kf_out(out):
    return out / "test_data" / "dataset_8" / "keyframe_2"


def test_a_second_conversion_into_the_same_output_needs_force_and_leaves_no_stale_frame(tmp_path):
    _scared_keyframe(tmp_path / "raw", with_video=True)
    scared_prepare(tmp_path / "raw", tmp_path / "out")
    assert sorted(p.name for p in (_kf_out(tmp_path / "out") / "data" / "disparity").iterdir()) == [
        "000000.png", "000001.png"]
    with pytest.raises(FileExistsError, match=r"keyframe_2: already holds dataset 8 keyframe 2 .* --force"):
        scared_prepare(tmp_path / "raw", tmp_path / "out", max_frames=1)
    scared_prepare(tmp_path / "raw", tmp_path / "out", max_frames=1, force=True)
    # the replaced keyframe holds this run's frame only, matching its coverage.csv
    assert [p.name for p in (_kf_out(tmp_path / "out") / "data" / "disparity").iterdir()] == ["000000.png"]
    assert len((_kf_out(tmp_path / "out") / "coverage.csv").read_text().splitlines()) == 2
    assert len(build_dataset("scared", tmp_path / "out", split="test", datasets=[8])) == 1
    with pytest.raises(ValueError, match="--max-frames must be >= 1"):
        scared_prepare(tmp_path / "raw", tmp_path / "other", max_frames=0)
    # StereoMIS, likewise
    _stereomis_sequence(tmp_path / "mis")
    stereomis_prepare(tmp_path / "mis", tmp_path / "mis_out", every=2)
    with pytest.raises(FileExistsError, match="P2_3: already holds sequence P2_3"):
        stereomis_prepare(tmp_path / "mis", tmp_path / "mis_out", every=3)
    stereomis_prepare(tmp_path / "mis", tmp_path / "mis_out", every=3, force=True)
    assert sorted(p.name for p in (tmp_path / "mis_out" / "P2_3" / "left").iterdir()) == ["000000.png", "000003.png"]


def test_frames_the_inputs_do_not_provide_are_reported(tmp_path):
    kf = _scared_keyframe(tmp_path / "raw", with_video=True)
    # the archive lacks frame 0's map but has one for frame 5, past the video's two frames
    _rewrite_archive(kf, lambda ms: [ms[1], ("scene_points000005.tiff", ms[0][1])])
    with pytest.warns(UserWarning) as caught:
        summary = scared_prepare(tmp_path / "raw", tmp_path / "out")
    text = " | ".join(str(w.message) for w in caught)
    assert "no point map for 1 video frame(s) (0)" in text
    assert "ends after 2 frame(s)" in text and "1 point map(s) beyond (5)" in text
    assert summary["dataset_8/keyframe_2"]["frames"] == 1
    assert summary["dataset_8/keyframe_2"]["frames_without_points"] == 1
    # a video without its archive: only the keyframe is converted, and the user is told
    (kf / "data" / "scene_points.tar.gz").unlink()
    with pytest.warns(UserWarning, match=r"rgb.mp4 is there but .*scene_points.tar.gz is not"):
        summary = scared_prepare(tmp_path / "raw", tmp_path / "out2")
    assert summary["dataset_8/keyframe_2"]["frames"] == 1


def test_archive_members_are_matched_by_frame_and_bad_ones_named(tmp_path):
    kf = _scared_keyframe(tmp_path / "raw", with_video=True)
    junk = [("._scene_points000001.tiff", b"\x00\x05\x16\x07 AppleDouble"), ("readme.txt", b"hello")]
    _rewrite_archive(kf, lambda ms: ms + junk)  # macOS resource forks and other files are ignored
    summary = scared_prepare(tmp_path / "raw", tmp_path / "out")
    assert summary["dataset_8/keyframe_2"]["frames"] == 2
    _rewrite_archive(kf, lambda ms: [m for m in ms if not m[0].startswith(("._", "readme"))]
                     + [("copy/scene_points000001.tiff", ms[1][1])])
    with pytest.raises(io.DataFormatError, match=r"scene_points000001.tiff and copy/scene_points000001.tiff "
                                                 "both claim frame 1"):
        scared_prepare(tmp_path / "raw", tmp_path / "dup")
    _rewrite_archive(kf, lambda ms: [ms[0], (ms[1][0], ms[1][1][: len(ms[1][1]) // 3])])
    with pytest.raises(io.DataFormatError, match=r"scene_points.tar.gz\[scene_points000001.tiff\]: cannot read"):
        scared_prepare(tmp_path / "raw", tmp_path / "cut")
    # the keyframe that failed part-way is removed: nothing half-converted is left to load
    assert not _kf_out(tmp_path / "cut").exists()


def test_gt_beyond_the_png_range_is_written_unknown_and_counted(tmp_path):
    kf = _scared_keyframe(tmp_path / "raw", with_video=False)
    points = tifffile.imread(kf / "left_depth_map.tiff")
    points[56:66, 76:86] *= 0.02  # a patch of points a millimetre from the lens: disparity > 512 px
    tifffile.imwrite(kf / "left_depth_map.tiff", points, photometric="minisblack")
    with pytest.warns(UserWarning, match=r"GT pixel\(s\) had disparity > 511.99 px"):
        summary = scared_prepare(tmp_path / "raw", tmp_path / "out")
    assert summary["dataset_8/keyframe_2"]["pixels_beyond_png_range"] > 0
    disp = io.read_disparity(_kf_out(tmp_path / "out") / "data" / "disparity" / "000000.png", "scared")
    assert disp.max() < 512 and (disp > 0).mean() > 0.8


def test_stereomis_side_by_side_and_a_wrong_cut(tmp_path):
    _stereomis_sequence(tmp_path / "raw")
    seq = tmp_path / "raw" / "P2_3"
    frames = []
    cap = cv2.VideoCapture(str(seq / "video.avi"))
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    cap.release()
    writer = cv2.VideoWriter(str(seq / "video.avi"), cv2.VideoWriter_fourcc(*"FFV1"), 5, (2 * W, H))
    for frame in frames:
        writer.write(np.concatenate([frame[:H], frame[H:]], 1))  # left beside right
    writer.release()
    assert stereomis_prepare(tmp_path / "raw", tmp_path / "sbs", every=2, layout="side-by-side") == {"P2_3": 3}
    left = io.read_image(tmp_path / "sbs" / "P2_3" / "left" / "000002.png")
    calib = StereoCalibration.load(tmp_path / "sbs" / "P2_3" / "stereo_calib.json")
    truth = _analytic_disparity(calib, SPHERES[1])
    right = io.read_image(tmp_path / "sbs" / "P2_3" / "right" / "000002.png")
    mask = (truth < np.arange(W)[None, :] - 2) & (left.sum(-1) > 0)
    mask[:3], mask[-3:] = False, False
    assert np.median(_warp_error(left, right, truth, mask)) < 0.02
    # cut the wrong way, the view size contradicts the ini; without res_x/res_y in the ini the
    # principal points do
    with pytest.raises(ValueError, match=r"calibration is for 160×128 but each video view is 320×64"):
        stereomis_prepare(tmp_path / "raw", tmp_path / "wrong", every=2)
    text = (seq / "StereoCalibration.ini").read_text()
    (seq / "StereoCalibration.ini").write_text("\n".join(line for line in text.splitlines()
                                                         if not line.startswith(("res_x", "res_y"))))
    with pytest.raises(ValueError, match=r"K1's principal point \(81.3, 63.1\) is far from the centre of the 320×64 view"):
        stereomis_prepare(tmp_path / "raw", tmp_path / "wrong", every=2)
    assert not (tmp_path / "wrong" / "P2_3").exists()


def test_a_keyframe_appears_under_its_name_only_when_converted_whole(tmp_path, monkeypatch):
    from stereomamba.data import prepare

    _scared_keyframe(tmp_path / "raw", with_video=False)
    dest = _kf_out(tmp_path / "out")
    # a run killed outright (SIGKILL, a scheduler's SIGTERM) earlier left its staging folder
    stale = dest.parent / ".keyframe_2.partial"
    (stale / "data" / "left_rectified").mkdir(parents=True)
    seen = []
    real_write = prepare.io.write_disparity_png

    def watching(path, *args, **kwargs):
        seen.append(dest.exists())  # mid-conversion: no keyframe_2 a dataset could read yet
        return real_write(path, *args, **kwargs)

    monkeypatch.setattr(prepare.io, "write_disparity_png", watching)
    scared_prepare(tmp_path / "raw", tmp_path / "out")
    assert seen == [False] and dest.is_dir() and not stale.exists()
    assert len(build_dataset("scared", tmp_path / "out", split="test", datasets=[8])) == 1


def test_a_keyframe_or_sequence_found_twice_under_raw_is_refused(tmp_path):
    _scared_keyframe(tmp_path / "raw" / "a", with_video=False)
    _scared_keyframe(tmp_path / "raw" / "b", with_video=False)
    with pytest.raises(ValueError, match=r"dataset 8 keyframe 2 is found twice under RAW \(.*a/dataset_8/keyframe_2 "
                                         r"and .*b/dataset_8/keyframe_2\)"):
        scared_prepare(tmp_path / "raw", tmp_path / "out")
    _stereomis_sequence(tmp_path / "mis" / "x")
    _stereomis_sequence(tmp_path / "mis" / "y")
    with pytest.raises(ValueError, match="sequence P2_3 is found twice under RAW"):
        stereomis_prepare(tmp_path / "mis", tmp_path / "mis_out")


def test_a_failed_forced_rerun_keeps_the_earlier_output(tmp_path):
    _scared_keyframe(tmp_path / "raw", with_video=True)
    scared_prepare(tmp_path / "raw", tmp_path / "out", original_depth=False)
    dest = _kf_out(tmp_path / "out")
    before = sorted(p.relative_to(dest) for p in dest.rglob("*"))
    (tmp_path / "raw" / "dataset_8" / "keyframe_2" / "data" / "scene_points.tar.gz").write_bytes(b"not an archive")
    with pytest.raises(io.DataFormatError):
        scared_prepare(tmp_path / "raw", tmp_path / "out", force=True)
    assert sorted(p.relative_to(dest) for p in dest.rglob("*")) == before  # the earlier keyframe is intact
    assert not any(p.name.startswith(".") for p in dest.parent.iterdir())
