"""Calibration loaders, rectification and disparity <-> 3-D against analytic geometry."""

from __future__ import annotations

import warnings

import cv2
import numpy as np
import pytest

from stereomamba.geometry import (
    CalibrationError,
    StereoCalibration,
    disparity_to_depth,
    disparity_to_points,
    read_ply,
    stereo_rectify,
    write_ply,
)

# Middlebury 2014 "Adirondack" calib.txt, as the dataset ships it
ADIRONDACK = """cam0=[4161.221 0 1445.577; 0 4161.221 984.686; 0 0 1]
cam1=[4161.221 0 1654.636; 0 4161.221 984.686; 0 0 1]
doffs=209.059
baseline=176.252
width=2880
height=1988
ndisp=290
isint=0
vmin=33
vmax=270
dyavg=0
dymax=0
"""


def _rig():
    """A raw (distorted, slightly rotated) stereo rig in mm."""
    K1 = np.array([[1050.0, 0, 640.5], [0, 1048.0, 512.3], [0, 0, 1]])
    K2 = np.array([[1046.0, 0, 652.1], [0, 1047.0, 505.8], [0, 0, 1]])
    D1 = np.array([[-0.21, 0.08, 0.001, -0.0007, 0.0]])
    D2 = np.array([[-0.19, 0.05, -0.0005, 0.0009, 0.0]])
    R, _ = cv2.Rodrigues(np.array([0.01, -0.02, 0.005]))
    T = np.array([[-4.2], [0.05], [0.1]])
    return dict(K1=K1, D1=D1, K2=K2, D2=D2, R=R, T=T)


def test_middlebury_calib_txt(tmp_path):
    (tmp_path / "calib.txt").write_text(ADIRONDACK)
    c = StereoCalibration.load(tmp_path / "calib.txt")
    assert (c.fx, c.cx, c.cy, c.baseline, c.doffs, c.width, c.height) == (
        4161.221, 1445.577, 984.686, 176.252, 209.059, 2880, 1988)
    # depth of disparity 100: f B / (d + doffs), by hand
    assert c.depth(np.array([[100.0]]))[0, 0] == pytest.approx(4161.221 * 176.252 / 309.059, rel=1e-6)
    (tmp_path / "bad.txt").write_text("cam0=[1 2 3]\ncam1=[1 0 0; 0 1 0; 0 0 1]\nbaseline=1\n")
    with pytest.raises(CalibrationError, match="bad.txt.*cam0"):
        StereoCalibration.load(tmp_path / "bad.txt")


@pytest.mark.parametrize("suffix", [".json", ".yaml"])
def test_opencv_files_written_by_opencv(tmp_path, suffix):
    rig = _rig()
    rect = stereo_rectify(StereoCalibration(1, 1, 0, 0, 1, matrices=rig), size=(1280, 1024))
    path = tmp_path / f"stereo_calib{suffix}"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)  # OpenCV's own writer as the reference
    for key in ("K1", "D1", "K2", "D2", "R", "T", "R1", "R2", "P1", "P2", "Q"):
        fs.write(key, rect.calib.matrices[key])
    fs.release()
    c = StereoCalibration.load(path)
    P1, P2 = rect.calib.matrices["P1"], rect.calib.matrices["P2"]
    assert c.fx == pytest.approx(P1[0, 0]) and c.baseline == pytest.approx(abs(P2[0, 3] / P2[0, 0]))
    assert c.baseline == pytest.approx(np.linalg.norm(rig["T"]), rel=1e-9)  # rectification keeps |T|
    np.testing.assert_allclose(c.matrices["Q"], rect.calib.matrices["Q"])


def test_opencv_json_errors(tmp_path):
    p = tmp_path / "stereo_calib.json"
    p.write_text('{"K1": {"type_id": "opencv-matrix", "rows": 3, "cols": 3, "dt": "d", "data": [1, 2]}}')
    with pytest.raises(CalibrationError, match="stereo_calib.json.*K1.*3×3"):
        StereoCalibration.load(p)
    p.write_text("{not json")
    with pytest.raises(CalibrationError, match="stereo_calib.json"):
        StereoCalibration.load(p)


def test_kitti_calib_by_content(tmp_path):
    (tmp_path / "000000.txt").write_text("P0: 7.0e+02 0 6.0e+02 0 0 7.0e+02 1.7e+02 0 0 0 1 0\n"
                                         "P2: 7.0e+02 0 6.0e+02 4.9e+01 0 7.0e+02 1.7e+02 0 0 0 1 0\n"
                                         "P3: 7.0e+02 0 6.0e+02 -3.36e+02 0 7.0e+02 1.7e+02 0 0 0 1 0\n")
    c = StereoCalibration.load(tmp_path / "000000.txt")
    assert c.fx == 700 and c.baseline == pytest.approx(0.55) and c.units == "m"


def test_stereomis_ini(tmp_path):
    rig = _rig()
    lines = ["[StereoLeft]"]
    for k, K, D in (("StereoLeft", rig["K1"], rig["D1"]), ("StereoRight", rig["K2"], rig["D2"])):
        if k == "StereoRight":
            lines.append("[StereoRight]")
        lines += [f"fc_x = {K[0, 0]}", f"fc_y = {K[1, 1]}", f"cc_x = {K[0, 2]}", f"cc_y = {K[1, 2]}"]
        lines += [f"kc_{i} = {D[0, i] if i < 5 else 0.0}" for i in range(8)]
    lines += [f"R_{i} = {v}" for i, v in enumerate(rig["R"].ravel())]
    lines += [f"T_{i} = {v}" for i, v in enumerate(rig["T"].ravel())] + ["res_x = 1280", "res_y = 1024"]
    (tmp_path / "StereoCalibration.ini").write_text("\n".join(lines) + "\n")
    c = StereoCalibration.load(tmp_path / "StereoCalibration.ini")
    for key in ("K1", "K2", "R", "T", "D1", "D2"):
        np.testing.assert_allclose(c.matrices[key].reshape(rig[key].shape), rig[key])
    assert (c.width, c.height) == (1280, 1024)
    (tmp_path / "x.ini").write_text("[StereoLeft]\nfc_x = 1\n")
    with pytest.raises(CalibrationError, match="StereoRight"):
        StereoCalibration.load(tmp_path / "x.ini")


def _bilinear(img, x, y):
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    return ((1 - fy) * ((1 - fx) * img[y0, x0] + fx * img[y0, x0 + 1])
            + fy * ((1 - fx) * img[y0 + 1, x0] + fx * img[y0 + 1, x0 + 1]))


def test_rectification_against_projected_points():
    rig = _rig()
    rect = stereo_rectify(StereoCalibration(1, 1, 0, 0, 1, matrices=rig), size=(1280, 1024))
    rng = np.random.default_rng(0)
    Z = rng.uniform(40, 150, 200)
    # within +-0.45 of the axis, where the distortion model is one-to-one
    X = np.stack([rng.uniform(-0.45, 0.45, 200) * Z, rng.uniform(-0.35, 0.35, 200) * Z, Z], 1)
    # raw pixels through the distorted cameras (OpenCV as the independent projector)
    pl, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), rig["K1"], rig["D1"])
    pr, _ = cv2.projectPoints(X, cv2.Rodrigues(rig["R"])[0], rig["T"], rig["K2"], rig["D2"])
    m = rect.calib.matrices

    def project(P, Xc):
        h = (P @ np.vstack([Xc.T, np.ones(len(Xc))])).T
        return h[:, :2] / h[:, 2:]

    # rectified pixels by definition: P1 and P2 project points of the rectified left camera frame
    ql = project(m["P1"], (m["R1"] @ X.T).T)
    qr = project(m["P2"], (m["R1"] @ X.T).T)
    # ... which is the right camera's own frame rotated by R2 (same rays)
    via_right = (m["R2"] @ (rig["R"] @ X.T + rig["T"])).T
    np.testing.assert_allclose(project(m["P1"], via_right)[:, 1], qr[:, 1], atol=1e-6)
    # our maps send a rectified pixel to the raw (distorted) pixel where OpenCV projects the point
    for maps, q, p in ((rect.left_maps, ql, pl), (rect.right_maps, qr, pr)):
        sampled = np.stack([_bilinear(mp, q[:, 0], q[:, 1]) for mp in maps], 1)
        inside = (q[:, 0] > 1) & (q[:, 0] < 1278) & (q[:, 1] > 1) & (q[:, 1] < 1022)
        np.testing.assert_allclose(sampled[inside], p.reshape(-1, 2)[inside], atol=0.05)
    np.testing.assert_allclose(ql[:, 1], qr[:, 1], atol=1e-3)  # rows aligned
    disp = ql[:, 0] - qr[:, 0]
    # depth of each point in the rectified left frame: Z' = (R1 X)_z; disparity = fx B / Z'
    z_rect = (m["R1"] @ X.T)[2]
    np.testing.assert_allclose(disp, rect.calib.fx * rect.calib.baseline / z_rect, rtol=1e-5)
    # and back to 3-D with our Q-based reprojection
    grid = np.zeros((1, 200))
    pts, ok = disparity_to_points(grid + disp[None], Q=m["Q"])
    assert ok.all()
    np.testing.assert_allclose(pts[0, :, 2], z_rect, rtol=1e-5)


def test_depth_and_points_pinhole():
    d = np.array([[10.0, 0.0], [-1.0, 20.0]])
    np.testing.assert_allclose(disparity_to_depth(d, 500, 4), [[200, 0], [0, 100]])
    np.testing.assert_allclose(disparity_to_depth(d, 500, 4, doffs=10), [[100, 0], [0, 2000 / 30]], rtol=1e-6)
    # a point at (X, Y, Z) = (3, 2, 50) seen by cameras fx=fy=400, cx=8, cy=6, B=5
    fx, cx, cy, B, X, Y, Z = 400.0, 8.0, 6.0, 5.0, 3.0, 2.0, 50.0
    u, v, disp = cx + fx * X / Z, cy + fx * Y / Z, fx * B / Z
    img = np.zeros((64, 64))
    iu, iv = round(u), round(v)
    img[iv, iu] = disp
    pts, ok = disparity_to_points(img, fx=fx, cx=cx + (iu - u), cy=cy + (iv - v), baseline=B)
    assert ok.sum() == 1
    np.testing.assert_allclose(pts[iv, iu], [X, Y, Z], rtol=1e-5)
    with pytest.raises(ValueError, match="positive"):
        disparity_to_depth(d, 0, 4)


def test_write_ply_round_trip(tmp_path):
    pts = np.random.default_rng(0).normal(size=(4, 5, 3)).astype(np.float32)
    pts[0, 0] = np.nan
    cols = np.random.default_rng(1).random((4, 5, 3))
    n = write_ply(tmp_path / "a.ply", pts, cols)
    assert n == 19
    back, bcols = read_ply(tmp_path / "a.ply")
    np.testing.assert_array_equal(back, pts.reshape(-1, 3)[1:])
    np.testing.assert_array_equal(bcols, np.rint(cols.reshape(-1, 3)[1:] * 255).astype(np.uint8))
    assert (tmp_path / "a.ply").read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\nelement vertex 19\n")


def _rectified(tmp_path):
    rect = stereo_rectify(StereoCalibration(1, 1, 0, 0, 1, matrices=_rig()), size=(1280, 1024))
    return rect.calib


def test_stereo_calib_json_round_trips_with_its_image_size(tmp_path):
    from stereomamba.geometry.calibration import save_opencv_json
    from stereomamba.inference.calibration import load_depth_calibration

    calib = _rectified(tmp_path)
    save_opencv_json(tmp_path / "stereo_calib.json", calib)
    back = StereoCalibration.load(tmp_path / "stereo_calib.json")
    assert (back.width, back.height) == (1280, 1024)
    assert back.fx == pytest.approx(calib.fx) and back.baseline == pytest.approx(calib.baseline)
    # so predict refuses frames of another size (the depths would be off by the resize factor)
    depth_calib = load_depth_calibration(tmp_path / "stereo_calib.json")
    with pytest.raises(ValueError, match="640x512 but the calibration"):
        depth_calib.check_image(640, 512, "frame")
    # a Middlebury calibration saved as JSON loads back to the same numbers (P1/P2 built from them)
    (tmp_path / "calib.txt").write_text(ADIRONDACK)
    mb = StereoCalibration.load(tmp_path / "calib.txt")
    save_opencv_json(tmp_path / "mb.json", mb)
    again = StereoCalibration.load(tmp_path / "mb.json")
    for key in ("fx", "cx", "cy", "baseline", "doffs", "width", "height"):
        assert getattr(again, key) == pytest.approx(getattr(mb, key)), key


def test_one_projection_alone_or_swapped_views_are_refused(tmp_path):
    import json

    from stereomamba.geometry.calibration import matrices_to_opencv_json

    calib = _rectified(tmp_path)
    mats = {k: v for k, v in calib.matrices.items() if k != "P2"}
    (tmp_path / "no_p2.json").write_text(json.dumps(matrices_to_opencv_json(mats)))
    with pytest.raises(CalibrationError, match="has P1 but no P2"):
        StereoCalibration.load(tmp_path / "no_p2.json")
    swapped = dict(calib.matrices, P1=calib.matrices["P2"], P2=calib.matrices["P1"])
    (tmp_path / "swapped.json").write_text(json.dumps(matrices_to_opencv_json(swapped)))
    with pytest.raises(CalibrationError, match="right camera lies left of the left one"):
        StereoCalibration.load(tmp_path / "swapped.json")


@pytest.mark.parametrize("key,rows,cols,message", [
    ("P1", 3, 3, "P1 must be 3×4"), ("Q", 3, 4, "Q must be 4×4"), ("T", 4, 1, "T must have 3 values"),
    ("D1", 1, 3, "D1 must have 4, 5, 8, 12 or 14"),
])
def test_wrong_shaped_matrices_are_named(tmp_path, key, rows, cols, message):
    import json

    from stereomamba.geometry.calibration import matrices_to_opencv_json

    mats = dict(_rectified(tmp_path).matrices)
    mats[key] = np.ones((rows, cols))
    (tmp_path / "c.json").write_text(json.dumps(matrices_to_opencv_json(mats)))
    with pytest.raises(CalibrationError, match=f"c.json: {message}"):
        StereoCalibration.load(tmp_path / "c.json")


def test_a_matrix_that_is_not_a_rotation_is_refused(tmp_path):
    import json

    from stereomamba.geometry.calibration import matrices_to_opencv_json

    rig = _rig()
    rig["R"] = rig["R"].copy()
    rig["R"][0, 0] = 5.0
    (tmp_path / "raw.json").write_text(json.dumps(matrices_to_opencv_json(rig)))
    with pytest.raises(CalibrationError, match="R is not a rotation matrix"):
        StereoCalibration.load(tmp_path / "raw.json")


def test_text_formats_with_a_byte_order_mark_and_inconsistent_values(tmp_path):
    (tmp_path / "calib.txt").write_bytes("\ufeff".encode() + ADIRONDACK.encode())  # Windows Notepad's UTF-8
    assert StereoCalibration.load(tmp_path / "calib.txt").fx == 4161.221
    (tmp_path / "twice.txt").write_text(ADIRONDACK + "baseline=1.0\n")
    with pytest.raises(CalibrationError, match="'baseline' is given twice"):
        StereoCalibration.load(tmp_path / "twice.txt")
    (tmp_path / "focal.txt").write_text(ADIRONDACK.replace("cam1=[4161.221", "cam1=[3000"))
    with pytest.raises(CalibrationError, match="differ in fx"):
        StereoCalibration.load(tmp_path / "focal.txt")
    (tmp_path / "ndisp.txt").write_text(ADIRONDACK.replace("ndisp=290", "ndisp=abc"))
    with pytest.raises(CalibrationError, match="malformed number"):
        StereoCalibration.load(tmp_path / "ndisp.txt")


def test_yaml_errors_say_where(tmp_path):
    (tmp_path / "c.yaml").write_text("%YAML:1.0\n---\nK1: !!opencv-matrix\n  rows: 3\n   cols: [3\n")
    with pytest.raises(CalibrationError, match=r"c.yaml: not valid OpenCV YAML \(.* at line \d+, column \d+\)"):
        StereoCalibration.load(tmp_path / "c.yaml")


def test_stereomis_ini_needs_its_distortion_terms(tmp_path):
    rig = _rig()
    lines = []
    for section, K in (("StereoLeft", rig["K1"]), ("StereoRight", rig["K2"])):
        lines += [f"[{section}]", f"fc_x = {K[0, 0]}", f"fc_y = {K[1, 1]}", f"cc_x = {K[0, 2]}", f"cc_y = {K[1, 2]}"]
    lines += [f"R_{i} = {v}" for i, v in enumerate(rig["R"].ravel())]
    lines += [f"T_{i} = {v}" for i, v in enumerate(rig["T"].ravel())]
    (tmp_path / "StereoCalibration.ini").write_text("\n".join(lines) + "\n")
    with pytest.raises(CalibrationError, match=r"\[StereoLeft\] has no 'kc_0'"):
        StereoCalibration.load(tmp_path / "StereoCalibration.ini")


def test_q_honours_fy():
    calib = StereoCalibration(fx=500.0, fy=400.0, cx=10.0, cy=20.0, baseline=5.0)
    points, valid = disparity_to_points(np.full((40, 30), 10.0), calib)
    z = 500.0 * 5.0 / 10.0
    assert valid.all()
    np.testing.assert_allclose(points[30, 5], [(5 - 10) * z / 500, (30 - 20) * z / 400, z], rtol=1e-6)


def test_write_ply_colour_types_and_shapes(tmp_path):
    pts = np.array([[0, 0, 1], [1, 0, 2]], dtype=np.float32)
    write_ply(tmp_path / "a.ply", pts, np.array([[65535, 0, 257], [0, 65535, 0]], dtype=np.uint16))
    np.testing.assert_array_equal(read_ply(tmp_path / "a.ply")[1], [[255, 0, 1], [0, 255, 0]])
    with pytest.raises(ValueError, match="ambiguous"):
        write_ply(tmp_path / "b.ply", pts, np.array([[128, 64, 32], [1, 2, 3]], dtype=np.int64))
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        write_ply(tmp_path / "b.ply", pts, np.array([[128.0, 64, 32], [1, 2, 3]]))
    with pytest.raises(ValueError, match="N×3 or H×W×3"):
        write_ply(tmp_path / "b.ply", np.zeros((3, 4)))
    with pytest.raises(ValueError, match="RGB of the points' shape"):
        write_ply(tmp_path / "b.ply", pts, np.zeros((2, 4), dtype=np.uint8))


def _stereomis_lines(rig, right_extra=(), left_extra=()):
    lines = []
    for section, K, D, extra in (("StereoLeft", rig["K1"], rig["D1"], left_extra),
                                 ("StereoRight", rig["K2"], rig["D2"], right_extra)):
        lines += [f"[{section}]", f"fc_x = {K[0, 0]}", f"fc_y = {K[1, 1]}", f"cc_x = {K[0, 2]}", f"cc_y = {K[1, 2]}"]
        lines += [f"kc_{i} = {D[0, i] if i < 5 else 0.0}" for i in range(8)] + list(extra)
    lines += [f"R_{i} = {v}" for i, v in enumerate(rig["R"].ravel())]
    return lines + [f"T_{i} = {v}" for i, v in enumerate(rig["T"].ravel())]


def test_every_loader_validates_what_it_returns(tmp_path):
    from stereomamba.geometry.calibration import load_middlebury_calib, load_stereomis_ini

    rig = _rig()
    rig["K2"] = rig["K2"].copy()
    rig["K2"][0, 0] = 0.0  # a zero focal length on the right camera: rectification would give NaN
    (tmp_path / "p.ini").write_text("\n".join(_stereomis_lines(rig)) + "\n")
    with pytest.raises(CalibrationError, match="p.ini: K2 must have positive focal lengths"):
        load_stereomis_ini(tmp_path / "p.ini")  # as the StereoMIS layout and converter call it
    for line, message in (("baseline=-176.252", "baseline must be positive"), ("baseline=0", "baseline must be"),
                          ("doffs=nan", "non-finite values in doffs")):
        key = line.split("=")[0]
        text = "\n".join(line if row.startswith(key + "=") else row for row in ADIRONDACK.splitlines())
        (tmp_path / "calib.txt").write_text(text)
        with pytest.raises(CalibrationError, match=message):
            load_middlebury_calib(tmp_path / "calib.txt")
    with pytest.raises(CalibrationError, match="non-finite"):
        StereoCalibration.from_rectified(np.array([[np.nan, 0, 5, 0], [0, 1, 5, 0], [0, 0, 1, 0]]),
                                         np.array([[1.0, 0, 5, -1], [0, 1, 5, 0], [0, 0, 1, 0]]))


@pytest.mark.parametrize("old, new, message", [
    ("cam0=[4161.221 0 1445.577", "cam0=[4161.221 3 1445.577", "no skew"),
    ("0 0 1]\ncam1", "0 0 2]\ncam1", "last row"),
    ("doffs=209.059", "doffs=150", "doffs = 150 but cam1's cx - cam0's cx = 209.059"),
    ("width=2880", "width=-5", "width must be a whole number of pixels from 1"),
    ("ndisp=290", "ndisp=0", "ndisp must be positive"),
])
def test_calib_txt_inconsistencies_are_refused(tmp_path, old, new, message):
    assert old in ADIRONDACK
    (tmp_path / "calib.txt").write_text(ADIRONDACK.replace(old, new, 1))
    with pytest.raises(CalibrationError, match=message):
        StereoCalibration.load(tmp_path / "calib.txt")


def test_yaml_image_size_and_stereomis_resolutions(tmp_path):
    calib = _rectified(tmp_path)
    path = tmp_path / "stereo_calib.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key in ("P1", "P2"):
        fs.write(key, calib.matrices[key])
    fs.write("image_size", np.array([[1280, 1024]], dtype=np.float64))
    fs.release()
    back = StereoCalibration.load(path)
    assert (back.width, back.height) == (1280, 1024)
    lines = _stereomis_lines(_rig(), right_extra=["res_x = 1280", "res_y = 1024"],
                             left_extra=["res_x = 1920", "res_y = 1080"])
    (tmp_path / "StereoCalibration.ini").write_text("\n".join(lines) + "\n")
    with pytest.raises(CalibrationError, match="different resolutions .*1920x1080 vs 1280x1024"):
        StereoCalibration.load(tmp_path / "StereoCalibration.ini")
    with pytest.raises(IsADirectoryError, match="is a folder"):
        StereoCalibration.load(tmp_path)


def test_damaged_calibration_files_name_themselves(tmp_path):
    # found by fuzzing: each used to load wrong numbers, hang, or raise a bare Python error
    cut = ADIRONDACK[:ADIRONDACK.index("baseline=176") + len("baseline=17")]  # a file cut short
    (tmp_path / "calib.txt").write_text(cut)
    with pytest.warns(UserWarning, match=r"calib.txt: ends without a newline in its 'baseline' line"):
        StereoCalibration.load(tmp_path / "calib.txt")
    (tmp_path / "calib.txt").write_text(ADIRONDACK.rstrip("\n"))  # complete, only the last newline missing
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # its last line (dyavg=) is none depth needs: no warning
        assert StereoCalibration.load(tmp_path / "calib.txt").baseline == pytest.approx(176.252)
    # nested YAML aliases would expand to gigabytes; OpenCV never writes aliases
    bomb = "%YAML:1.0\na0: &a0 [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]\n" + "".join(
        f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 10)}]\n" for i in range(1, 8)) + "P1: *a7\n"
    (tmp_path / "bomb.yaml").write_text(bomb)
    with pytest.raises(CalibrationError, match=r"bomb.yaml: not valid OpenCV YAML \(an alias"):
        StereoCalibration.load(tmp_path / "bomb.yaml")
    cases = {
        "deep.json": '{"P1": ' + "[" * 100000 + "]" * 100000 + "}",
        "huge.json": '{"P1": {"rows": 1e400, "cols": 4, "data": []}}',
        "digits.json": '{"P1": [[' + "9" * 400 + ", 0, 0, 0]]}",
        "bool.json": '{"K1": [[1,0,0],[0,1,0],[0,0,1]], "D1": [0,0,0,0,0], "K2": [[1,0,0],[0,1,0],[0,0,1]], '
                     '"D2": [0,0,0,0,0], "R": [[1,0,0],[0,1,0],[0,0,1]], "T": [-1, 0, 0], "width": true, "height": 4}',
        "size.json": '{"K1": [[1,0,0],[0,1,0],[0,0,1]], "D1": [0,0,0,0,0], "K2": [[1,0,0],[0,1,0],[0,0,1]], '
                     '"D2": [0,0,0,0,0], "R": [[1,0,0],[0,1,0],[0,0,1]], "T": [-1, 0, 0], "image_size": "64"}',
    }
    for name, text in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(CalibrationError, match=name):
            StereoCalibration.load(tmp_path / name)
    (tmp_path / "kitti.txt").write_text("P2: " + " ".join(["1"] * 12) + "\nP3: " + " ".join(["1"] * 12) +
                                        "\nP3: " + " ".join(["2"] * 12) + "\n")
    from stereomamba.geometry.calibration import load_kitti_calib

    with pytest.raises(CalibrationError, match="'P3' is given twice"):
        load_kitti_calib(tmp_path / "kitti.txt")
    # blank lines (hand-edited files) are no keys
    p2 = "7.215377e+02 0 6.095593e+02 4.485728e+01 0 7.215377e+02 1.728540e+02 2.163791e-01 0 0 1 2.745884e-03"
    p3 = "7.215377e+02 0 6.095593e+02 -3.395242e+02 0 7.215377e+02 1.728540e+02 2.199936e+00 0 0 1 2.729905e-03"
    (tmp_path / "kitti.txt").write_text(f"calib_time: x\n\nP2: {p2}\n\nP3: {p3}\n\n\n")
    assert load_kitti_calib(tmp_path / "kitti.txt").baseline == pytest.approx((44.85728 + 339.5242) / 721.5377)
    with pytest.raises(CalibrationError, match="width must be a whole number of pixels from 1 to 32768"):
        StereoCalibration(fx=1.0, fy=1.0, cx=0.0, cy=0.0, baseline=1.0, width=10 ** 300, height=4).validated()


def _json(tmp_path, name, mats):
    import json

    from stereomamba.geometry.calibration import matrices_to_opencv_json

    (tmp_path / name).write_text(json.dumps(matrices_to_opencv_json(mats)))
    return tmp_path / name


def test_points_with_doffs_against_the_pinhole_model():
    # a rig rectified without zero-disparity alignment: cx_right = cx_left + doffs
    fx, fy, cx, cy, B, doffs = 600.0, 580.0, 30.0, 20.0, 4.0, 12.0
    X, Y, Z = 0.7, -0.4, 60.0
    u, v = cx + fx * X / Z, cy + fy * Y / Z
    disp = (u - (cx + doffs + fx * (X - B) / Z))  # x_left - x_right
    img = np.zeros((48, 64))
    iu, iv = round(u), round(v)
    img[iv, iu] = disp
    shifted = dict(cx=cx + (iu - u), cy=cy + (iv - v))  # the point sits exactly on a pixel centre
    pts, ok = disparity_to_points(img, fx=fx, fy=fy, baseline=B, doffs=doffs, **shifted)
    np.testing.assert_allclose(pts[iv, iu], [X, Y, Z], rtol=1e-6)
    calib = StereoCalibration(fx=fx, fy=fy, baseline=B, doffs=doffs, **shifted)
    np.testing.assert_allclose(disparity_to_points(img, calib)[0][iv, iu], [X, Y, Z], rtol=1e-6)
    assert calib.depth(img)[iv, iu] == pytest.approx(Z, rel=1e-6)
    for bad in ({"baseline": 0.0}, {"fx": -500.0}, {"doffs": float("nan")}, {"baseline": float("nan")}):
        with pytest.raises(ValueError, match="must be"):
            disparity_to_points(img, **({"fx": fx, "cx": cx, "cy": cy, "baseline": B} | bad))
    with pytest.raises(ValueError, match="doffs must be finite"):
        disparity_to_depth(img, fx, B, doffs=float("nan"))


@pytest.mark.parametrize("edit, message", [
    (lambda m: m["P2"].__setitem__((0, 0), m["P2"][0, 0] * 0.9), r"P2\[0,0\]"),
    (lambda m: m["P2"].__setitem__((1, 2), m["P2"][1, 2] + 20), r"P2\[1,2\]"),
    (lambda m: m["P2"].__setitem__((2, 2), 2.0), r"P2\[2,2\]"),
    (lambda m: m.__setitem__("Q", np.diag([0.1, 0.1, 0.1, 1.0]) @ m["Q"]), "Q disagrees with P1/P2"),  # Q in cm
    (lambda m: m["Q"].__setitem__((1, 3), m["Q"][1, 3] + 2), "Q disagrees with P1/P2"),  # cy moved 2 px
    (lambda m: m["Q"].__setitem__(1, m["Q"][1] * 3), "Q disagrees with P1/P2"),  # Y tripled
])
def test_projections_and_q_must_describe_one_rectified_rig(tmp_path, edit, message):
    mats = {k: v.copy() for k, v in _rectified(tmp_path).matrices.items()}
    assert StereoCalibration.load(_json(tmp_path, "ok.json", mats)).matrices["Q"] is not None  # OpenCV's own Q
    edit(mats)
    with pytest.raises(CalibrationError, match=message):
        StereoCalibration.load(_json(tmp_path, "c.json", mats))


def test_scaled_follows_cv2_resize_pixel_centres(tmp_path):
    calib = StereoCalibration(fx=800.0, fy=800.0, cx=319.5, cy=239.5, baseline=5.0, doffs=4.0, width=640, height=480)
    half = calib.scaled(0.5)
    # cv2.resize maps pixel centre x to (x + 0.5) * s - 0.5: the image centre stays the centre
    assert (half.cx, half.cy, half.fx, half.doffs, half.width, half.height) == (159.5, 119.5, 400.0, 2.0, 320, 240)
    # a point's depth is unchanged: its disparity halves along with fx and doffs
    assert half.depth(np.array([[30.0]]))[0, 0] == pytest.approx(calib.depth(np.array([[60.0]]))[0, 0])
    for factor in (0, -1, float("nan")):
        with pytest.raises(CalibrationError, match="scale factor must be a positive number"):
            calib.scaled(factor)
    raw = StereoCalibration(1, 1, 0, 0, 1, matrices=_rig())
    with pytest.raises(CalibrationError, match="raw rig's calibration .* cannot be scaled"):
        raw.scaled(0.5)


def test_rotations_as_written_by_people_and_reflections(tmp_path):
    rig = _rig()
    base = StereoCalibration.load(_json(tmp_path, "raw.json", rig))
    rounded = dict(rig, R=np.round(rig["R"], 4))  # 4 decimals: off by ~1e-4, still a rotation
    assert StereoCalibration.load(_json(tmp_path, "r4.json", rounded)).matrices["R"] is not None
    vector = dict(rig, R=cv2.Rodrigues(rig["R"])[0])  # a rotation vector, as cv2.stereoRectify takes
    np.testing.assert_allclose(StereoCalibration.load(_json(tmp_path, "rv.json", vector)).matrices["R"],
                               base.matrices["R"], atol=1e-12)
    mirrored = dict(rig, R=rig["R"] @ np.diag([1.0, 1.0, -1.0]))  # orthonormal, det -1
    with pytest.raises(CalibrationError, match="R is not a rotation matrix"):
        StereoCalibration.load(_json(tmp_path, "m.json", mirrored))


def test_xml_files_carry_their_image_size(tmp_path):
    rig = _rig()
    path = tmp_path / "rig.xml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in rig.items():
        fs.write(key, value)
    fs.write("image_size", np.array([[1280, 1024]], dtype=np.float64))
    fs.release()
    c = StereoCalibration.load(path)
    assert (c.width, c.height) == (1280, 1024)


def test_calib_txt_sizes_written_as_decimals(tmp_path):
    (tmp_path / "calib.txt").write_text(ADIRONDACK.replace("width=2880", "width=2880.0"))
    assert StereoCalibration.load(tmp_path / "calib.txt").width == 2880
    (tmp_path / "calib.txt").write_text(ADIRONDACK.replace("width=2880", "width=2880.5"))
    with pytest.raises(CalibrationError, match="calib.txt: malformed number"):
        StereoCalibration.load(tmp_path / "calib.txt")


@pytest.mark.parametrize("baseline, zero_disparity", [(120.0, True), (150.0, False), (300.0, False)])
def test_projections_and_q_written_with_four_decimals_are_one_rig(tmp_path, baseline, zero_disparity):
    rig = dict(_rig(), T=np.array([[-baseline], [0.5], [1.0]]))
    flags = cv2.CALIB_ZERO_DISPARITY if zero_disparity else 0
    R1, R2, P1, P2, Q, *_ = cv2.stereoRectify(rig["K1"], rig["D1"], rig["K2"], rig["D2"], (1280, 1024), rig["R"],
                                              rig["T"], flags=flags, alpha=0)
    calib = StereoCalibration(1, 1, 0, 0, 1, matrices=dict(rig, R1=R1, R2=R2, P1=P1, P2=P2, Q=Q))
    rounded = {k: np.round(v, 4) for k, v in calib.matrices.items()}
    loaded = StereoCalibration.load(_json(tmp_path, "r.json", rounded))
    assert loaded.baseline == pytest.approx(np.linalg.norm(rig["T"]), rel=1e-4)
    with pytest.raises(CalibrationError, match="Q has non-finite values"):
        StereoCalibration.from_rectified(calib.matrices["P1"], calib.matrices["P2"], np.full((4, 4), np.nan))
