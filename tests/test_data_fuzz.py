"""Fuzz the readers: random, truncated and bit-flipped bytes give our clear error (naming the
file) or a well-formed array, never a crash, a hang or a partial array."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stereomamba.data import io
from stereomamba.geometry import CalibrationError, StereoCalibration

FUZZ = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _valid_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("valid")
    rng = np.random.default_rng(0)
    io.write_image(d / "img.png", rng.random((24, 20, 3)))
    io.write_image(d / "img.jpg", rng.random((24, 20, 3)))
    io.write_disparity_png(d / "disp.png", rng.random((24, 20)) * 100, 256)
    io.write_pfm(d / "disp.pfm", rng.random((24, 20)).astype(np.float32))
    io.write_pfm(d / "rgb.pfm", rng.random((24, 20, 3)).astype(np.float32))
    import tifffile

    tifffile.imwrite(d / "disp.tiff", rng.random((24, 20)).astype(np.float32))
    np.save(d / "disp.npy", rng.random((24, 20)).astype(np.float32))
    fs = cv2.FileStorage(str(d / "calib.yaml"), cv2.FILE_STORAGE_WRITE)
    for k in ("K1", "K2", "R"):
        fs.write(k, np.eye(3))
    for k in ("D1", "D2"):
        fs.write(k, np.zeros((1, 5)))
    fs.write("T", np.array([[-4.0], [0.0], [0.0]]))
    fs.release()
    fs = cv2.FileStorage(str(d / "stereo_calib.json"), cv2.FILE_STORAGE_WRITE)
    fs.write("P1", np.array([[100.0, 0, 7, 0], [0, 100, 5, 0], [0, 0, 1, 0]]))
    fs.write("P2", np.array([[100.0, 0, 7, -400], [0, 100, 5, 0], [0, 0, 1, 0]]))
    fs.release()
    (d / "calib.ini").write_text("[StereoLeft]\nfc_x = 100\nfc_y = 100\ncc_x = 7\ncc_y = 5\n"
                                 "[StereoRight]\nfc_x = 100\nfc_y = 100\ncc_x = 7\ncc_y = 5\n"
                                 + "".join(f"R_{i} = {float(i % 4 == 0)}\n" for i in range(9))
                                 + "T_0 = -4\nT_1 = 0\nT_2 = 0\n")
    (d / "kitti_calib.txt").write_text("P2: 721.5 0 609.6 44.9 0 721.5 172.9 0.2 0 0 1 0.003\n"
                                       "P3: 721.5 0 609.6 -339.5 0 721.5 172.9 2.2 0 0 1 0.003\n")
    (d / "img.pgm").write_bytes(b"P5\n# a comment\n20 24\n1023\n" + rng.integers(0, 1024, (24, 20)).astype(">u2").tobytes())
    (d / "disp.pgm").write_bytes(b"P5\n20 24\n255\n" + rng.integers(0, 256, (24, 20), dtype=np.uint8).tobytes())
    (d / "calib.txt").write_text("cam0=[100 0 7; 0 100 5; 0 0 1]\ncam1=[100 0 9; 0 100 5; 0 0 1]\n"
                                 "doffs=2\nbaseline=176.25\nwidth=20\nheight=24\n")
    return {p.name: p.read_bytes() for p in d.iterdir()}


@pytest.fixture(scope="module")
def valid(tmp_path_factory):
    return _valid_files(tmp_path_factory)


READERS = {
    "img.png": lambda p: io.read_image(p),
    "img.jpg": lambda p: io.read_image(p),
    "disp.png": lambda p: io.read_disparity(p, "kitti"),
    "img.pgm": lambda p: io.read_image(p),
    "disp.pgm": lambda p: io.read_disparity(p, "middlebury-2003"),
    "disp.pfm": lambda p: io.read_disparity(p, "pfm"),
    "rgb.pfm": lambda p: io.read_pfm(p),
    "disp.tiff": lambda p: io.read_disparity(p, "tiff"),
    "disp.npy": lambda p: io.read_disparity(p, "npy"),
    "calib.yaml": lambda p: StereoCalibration.load(p),
    "calib.txt": lambda p: StereoCalibration.load(p),
    "stereo_calib.json": lambda p: StereoCalibration.load(p),
    "calib.ini": lambda p: StereoCalibration.load(p),
    "kitti_calib.txt": lambda p: StereoCalibration.load(p),
}
EXPECTED_ERRORS = (io.DataFormatError, CalibrationError)


def _check(name, path, original_shape):
    try:
        out = READERS[name](path)
    except EXPECTED_ERRORS as e:
        assert path.name in str(e), f"error does not name the file: {e}"
        return
    if isinstance(out, StereoCalibration):
        # a flipped digit can still be a valid calibration, but never a non-finite or degenerate one
        assert np.isfinite([out.fx, out.fy, out.cx, out.cy, out.baseline]).all()
        assert out.fx > 0 and out.baseline > 0
        return
    # a result must be complete: the original shape, float32, no NaN leaking into disparities
    assert isinstance(out, np.ndarray) and out.dtype == np.float32
    if original_shape is not None:
        assert out.shape[:2] == original_shape, f"partial array {out.shape} from {name}"
    if name.startswith("disp"):
        assert np.isfinite(out).all()


@pytest.mark.parametrize("name", sorted(READERS))
@FUZZ
@given(data=st.data())
def test_truncated_and_flipped(tmp_path, valid, name, data):
    raw = bytearray(valid[name])
    mode = data.draw(st.sampled_from(["truncate", "flip"]))
    if mode == "truncate":
        cut = data.draw(st.integers(0, len(raw) - 1))
        raw = raw[:cut]
    else:
        for _ in range(data.draw(st.integers(1, 4))):
            i = data.draw(st.integers(0, len(raw) - 1))
            raw[i] ^= 1 << data.draw(st.integers(0, 7))
    path = tmp_path / f"fuzzed_{name}"
    path.write_bytes(bytes(raw))
    shape = None if "calib" in name else (24, 20)
    # bit flips may legally change a size field: then a full array of another size is fine
    _check(name, path, shape if mode == "truncate" else None)


@pytest.mark.parametrize("name", sorted(READERS))
@FUZZ
@given(blob=st.binary(max_size=300))
def test_random_bytes(tmp_path, name, blob):
    path = tmp_path / f"random_{name}"
    path.write_bytes(blob)
    _check(name, path, None)


@FUZZ
@given(header=st.text(alphabet="PFf0123456789 -.e\n\tinfa", max_size=40), body=st.binary(max_size=64))
def test_pfm_headers(tmp_path, header, body):
    path = tmp_path / "h.pfm"
    path.write_bytes(header.encode() + body)
    _check("rgb.pfm", path, None)


@FUZZ
@given(magic=st.sampled_from([b"P2", b"P3", b"P5", b"P6", b"P7"]),
       header=st.text(alphabet="0123456789 #\nWIDTHEIGHDPMAXVLNR", max_size=60), body=st.binary(max_size=64))
def test_netpbm_headers(tmp_path, magic, header, body):
    path = tmp_path / "h.pgm"
    path.write_bytes(magic + header.encode() + body)
    _check("img.pgm", path, None)
