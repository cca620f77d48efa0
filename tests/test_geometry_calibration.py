"""Calibration loaders, rectification and disparity <-> 3-D against analytic geometry."""

from __future__ import annotations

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
    # a point at (X, Y, Z) = (3, -2, 50) seen by cameras fx=fy=400, cx=8, cy=6, B=5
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
