"""Readers/writers: round trips, the documented encodings, and clear errors naming the file."""

from __future__ import annotations

import struct
import warnings

import cv2
import numpy as np
import pytest

from stereomamba.data import io


def _rand(shape, seed=0):
    return np.random.default_rng(seed).random(shape, dtype=np.float32) * 200


@pytest.mark.parametrize("channels", [1, 3])
@pytest.mark.parametrize("little", [True, False])
def test_pfm_round_trip(tmp_path, channels, little):
    arr = _rand((7, 11) if channels == 1 else (7, 11, 3))
    arr[0, 0] = np.inf
    path = tmp_path / "a.pfm"
    io.write_pfm(path, arr, little_endian=little)
    back = io.read_pfm(path)
    assert back.dtype == np.float32 and back.shape == arr.shape
    np.testing.assert_array_equal(back, arr)


def test_pfm_hand_built_big_endian_bottom_up(tmp_path):
    # a 2×3 big-endian file written by hand: rows are stored bottom-up
    rows_top_down = [[1, 2, 3], [4, 5, 6]]
    body = b"".join(struct.pack(">3f", *row) for row in reversed(rows_top_down))
    path = tmp_path / "hand.pfm"
    path.write_bytes(b"Pf\n3 2\n1.0\n" + body)
    np.testing.assert_array_equal(io.read_pfm(path), np.array(rows_top_down, np.float32))
    # and its inf becomes 0 (invalid) through read_disparity
    path.write_bytes(b"Pf\n3 2\n-1.0\n" + struct.pack("<6f", 1, 2, np.inf, 4, np.nan, 6))
    d = io.read_disparity(path)
    assert d[1, 2] == 0 and d[0, 1] == 0 and d[0, 0] == 4


@pytest.mark.parametrize("header", [b"Pf\r\n3 2\r\n-1.0\r\n", b"Pf\n3 2\n-1.0 \n", b"Pf\n3 2\n-1\t\r\n",
                                    b"Pf 3 2 -1.0\n"])
def test_pfm_header_line_ends_and_trailing_spaces(tmp_path, header):
    # Windows line ends or a space after the scale must not shift the data by a byte; the first
    # stored value (bottom row, bytes 0A0A0A0A) would itself be eaten by a greedy whitespace match
    values = np.array([[1, 2, 3], [struct.unpack("<f", b"\n\n\n\n")[0], 5, 6]], np.float32)
    path = tmp_path / "crlf.pfm"
    path.write_bytes(header + values[::-1].astype("<f4").tobytes())
    np.testing.assert_array_equal(io.read_pfm(path), values)
    # old Mac line ends (CR only) too, for data that does not start with an LF byte
    path.write_bytes(b"Pf\r3 2\r-1.0\r" + values[::-1, ::-1].astype("<f4").tobytes())
    np.testing.assert_array_equal(io.read_pfm(path), values[:, ::-1])


@pytest.mark.parametrize("kind,scale", [("kitti", 256), ("scared", 128)])
def test_uint16_png_scales(tmp_path, kind, scale):
    disp = np.round(_rand((9, 13)) * scale) / scale
    disp[2, 3] = 0
    path = tmp_path / "d.png"
    io.write_disparity_png(path, disp, scale)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw[4, 5] == round(disp[4, 5] * scale)
    np.testing.assert_allclose(io.read_disparity(path, kind), disp, atol=1e-6)


def test_scared_close_up_beyond_255(tmp_path):
    disp = np.full((4, 4), 300.25, np.float32)
    io.write_disparity_png(tmp_path / "d.png", disp, 128)
    assert io.read_disparity(tmp_path / "d.png", "scared")[0, 0] == pytest.approx(300.25)
    with pytest.raises(ValueError, match="exceeds"):
        io.write_disparity_png(tmp_path / "k.png", np.full((2, 2), 300.0), 256)


@pytest.mark.parametrize("kind,div,factor", [("middlebury-2001", 16, 1), ("middlebury-2003", 4, 1),
                                             ("middlebury-2005", 1, 1), ("middlebury-2005", 1, 2)])
def test_middlebury_uint8(tmp_path, kind, div, factor):
    raw = np.arange(0, 240, 2, dtype=np.uint8).reshape(10, 12)
    for suffix in (".png", ".pgm"):
        path = tmp_path / f"disp{suffix}"
        cv2.imwrite(str(path), raw)
        d = io.read_disparity(path, kind, factor=factor)
        np.testing.assert_allclose(d, raw / div / factor)


def test_kitti_rejects_8bit(tmp_path):
    cv2.imwrite(str(tmp_path / "d.png"), np.ones((3, 3), np.uint8))
    with pytest.raises(io.DataFormatError, match="d.png"):
        io.read_disparity(tmp_path / "d.png", "kitti")


def test_npy_and_tiff(tmp_path):
    import tifffile

    disp = _rand((5, 6))
    np.save(tmp_path / "d.npy", disp)
    tifffile.imwrite(tmp_path / "d.tiff", disp)
    np.testing.assert_array_equal(io.read_disparity(tmp_path / "d.npy"), disp)
    np.testing.assert_array_equal(io.read_disparity(tmp_path / "d.tiff"), disp)
    np.save(tmp_path / "i.npy", np.ones((3, 3), np.int32))
    with pytest.raises(io.DataFormatError, match="floating point"):
        io.read_disparity(tmp_path / "i.npy")


def test_read_image_formats(tmp_path):
    rgb = (np.random.default_rng(1).random((6, 8, 3)) * 255).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "c.png"), rgb[..., ::-1])
    img = io.read_image(tmp_path / "c.png")
    assert img.dtype == np.float32 and img.shape == (6, 8, 3)
    np.testing.assert_allclose(img, rgb / 255.0, atol=1e-7)  # RGB order, [0, 1]
    grey = rgb[..., 0]
    cv2.imwrite(str(tmp_path / "g.png"), grey)
    g = io.read_image(tmp_path / "g.png")
    assert g.shape == (6, 8, 3) and np.allclose(g[..., 1], grey / 255.0)
    cv2.imwrite(str(tmp_path / "w.png"), np.full((2, 2, 3), 65535, np.uint16))
    assert io.read_image(tmp_path / "w.png").max() == 1.0


def test_write_image_float_and_uint8_round_trip_and_refuses_the_rest(tmp_path):
    rgb = (np.random.default_rng(2).random((5, 7, 3)) * 255).astype(np.uint8)
    io.write_image(tmp_path / "u8.png", rgb)  # uint8 is written unchanged, not scaled by 255
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "u8.png"))[..., ::-1], rgb)
    io.write_image(tmp_path / "f.png", rgb / 255.0)
    np.testing.assert_allclose(io.read_image(tmp_path / "f.png"), rgb / 255.0, atol=1e-7)
    io.write_image(tmp_path / "ulp.png", np.full((2, 2), 1.0 + 1e-7))  # rounding overshoot is fine
    for bad, match in [(np.full((2, 2, 3), 2.0), r"\[0, 1\]"), (np.full((2, 2), np.nan), "finite"),
                       (np.zeros((2, 2, 3), np.uint16), "uint16"), (np.zeros((2, 2, 4)), "shape")]:
        with pytest.raises(ValueError, match=match):
            io.write_image(tmp_path / "bad.png", bad)


@pytest.mark.parametrize("content", [b"", b"not an image at all", b"\x89PNG\r\n\x1a\n\x00\x00"])
def test_corrupt_image_names_file(tmp_path, content):
    path = tmp_path / "broken.png"
    path.write_bytes(content)
    with pytest.raises(io.DataFormatError, match="broken.png"):
        io.read_image(path)


def test_truncated_png_and_pfm(tmp_path):
    ok = tmp_path / "ok.png"
    cv2.imwrite(str(ok), (np.random.default_rng(0).random((64, 64, 3)) * 255).astype(np.uint8))
    cut = tmp_path / "cut.png"
    cut.write_bytes(ok.read_bytes()[:200])
    with pytest.raises(io.DataFormatError, match="cut.png"):
        io.read_image(cut)
    io.write_pfm(tmp_path / "ok.pfm", _rand((8, 8)))
    (tmp_path / "cut.pfm").write_bytes((tmp_path / "ok.pfm").read_bytes()[:-5])
    with pytest.raises(io.DataFormatError, match="cut.pfm.*truncated"):
        io.read_pfm(tmp_path / "cut.pfm")


def test_missing_file_and_unknown_kind(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.pfm"):
        io.read_pfm(tmp_path / "nope.pfm")
    (tmp_path / "d.png").write_bytes(b"x")
    with pytest.raises(ValueError, match="pass kind"):
        io.read_disparity(tmp_path / "d.png")
    with pytest.raises(ValueError, match="unknown kind"):
        io.read_disparity(tmp_path / "d.png", "kiti")


def test_write_disparity_by_suffix(tmp_path):
    disp = _rand((4, 5))
    for name in ("a.pfm", "a.npy"):
        io.write_disparity(tmp_path / name, disp)
        np.testing.assert_array_equal(io.read_disparity(tmp_path / name), disp)
    with pytest.raises(ValueError, match="scale"):
        io.write_disparity(tmp_path / "a.png", disp)


def test_a_jpeg_header_claiming_gigapixels_is_refused_before_decoding(tmp_path):
    import cv2

    ok, buf = cv2.imencode(".jpg", np.full((64, 64, 3), 90, np.uint8))
    raw = bytearray(buf.tobytes())
    sof = raw.find(b"\xff\xc0")
    raw[sof + 5:sof + 9] = (30000).to_bytes(2, "big") + (30000).to_bytes(2, "big")  # height, width
    (tmp_path / "big.jpg").write_bytes(bytes(raw))
    with pytest.raises(io.DataFormatError, match="implausible JPEG size 30000x30000"):
        io.read_image(tmp_path / "big.jpg")
    (tmp_path / "ok.jpg").write_bytes(buf.tobytes())
    assert io.read_image(tmp_path / "ok.jpg").shape == (64, 64, 3)


def test_integer_disparities_without_a_trustworthy_scale_are_refused(tmp_path):
    import cv2

    cv2.imwrite(str(tmp_path / "d.tif"), np.full((4, 5), 2560, np.uint16))  # LZW, as OpenCV writes it
    with pytest.raises(io.DataFormatError, match="TIFF disparity must be floating point"):
        io.read_disparity(tmp_path / "d.tif")
    # OpenCV's LZW TIFFs read even without tifffile's optional codecs, channels in RGB order
    rgb = np.zeros((4, 5, 3), np.uint16)
    rgb[..., 0] = 65535
    cv2.imwrite(str(tmp_path / "red.tif"), rgb[..., ::-1])
    img = io.read_image(tmp_path / "red.tif")
    assert img[0, 0].tolist() == [1.0, 0.0, 0.0]
    cv2.imwrite(str(tmp_path / "d8.png"), np.full((4, 5), 10, np.uint8))
    with pytest.raises(io.DataFormatError, match="8-bit PNG cannot hold disparities x256"):
        io.read_disparity(tmp_path / "d8.png", 256)
    assert io.read_disparity(tmp_path / "d8.png", "middlebury-2003")[0, 0] == 2.5  # 8-bit at x4 is fine


def test_pgm_maxval_sets_white(tmp_path):
    header = b"P5\n# a 12-bit sensor\n3 2\n4095\n"
    pixels = np.array([[0, 2048, 4095], [4095, 1024, 0]], dtype=">u2").tobytes()
    (tmp_path / "a.pgm").write_bytes(header + pixels)
    img = io.read_image(tmp_path / "a.pgm")
    np.testing.assert_allclose(img[..., 0], [[0, 2048 / 4095, 1], [1, 1024 / 4095, 0]], rtol=1e-6)


def test_a_jpeg_cut_short_with_an_end_marker_appended_is_refused(tmp_path):
    import cv2

    g = np.random.default_rng(0)
    img = cv2.GaussianBlur((g.random((96, 128, 3)) * 255).astype(np.uint8), (0, 0), 2)
    raw = cv2.imencode(".jpg", img)[1].tobytes()
    # the decoder would return the image with grey blocks where the data stopped
    (tmp_path / "cut.jpg").write_bytes(raw[: len(raw) * 6 // 10] + b"\xff\xd9")
    with pytest.raises(io.DataFormatError, match=r"cut.jpg: corrupt JPEG: the image data ends early"):
        io.read_image(tmp_path / "cut.jpg")
    (tmp_path / "whole.jpg").write_bytes(raw)
    assert np.abs(io.read_image(tmp_path / "whole.jpg") * 255 - img[..., ::-1]).mean() < 3


def test_complete_images_with_bytes_after_their_end_are_read(tmp_path):
    import cv2

    img = (np.random.default_rng(0).random((16, 16, 3)) * 255).astype(np.uint8)
    for suffix in (".jpg", ".png"):
        raw = cv2.imencode(suffix, img)[1].tobytes()
        (tmp_path / f"trailer{suffix}").write_bytes(raw + b"\x00" * 7 + b"camera trailer \xff\xd8 data")
        assert io.read_image(tmp_path / f"trailer{suffix}").shape == (16, 16, 3)
        (tmp_path / f"cut{suffix}").write_bytes(raw[: len(raw) - 20])
        with pytest.raises(io.DataFormatError, match=f"cut{suffix}: truncated"):
            io.read_image(tmp_path / f"cut{suffix}")


# --- strictness found by the 2026-12-17 audit ------------------------------------------------


@pytest.mark.parametrize("header, extra", [
    (b"Pf\n4 3 7\n-1.0\n", b""),     # a fourth number on the size line: "7" read as the scale
    (b"Pf\n4 3\n-1.0 junk\n", b""),  # text after the scale: the data would start at "junk"
    (b"Pf\n4 3\n-1.0\n", bytes(48)),  # twice the data the header announces
])
def test_pfm_header_misread_or_extra_data_is_refused(tmp_path, header, extra):
    path = tmp_path / "a.pfm"
    path.write_bytes(header + np.arange(12, dtype="<f4").tobytes() + extra)
    with pytest.raises(io.DataFormatError, match="a.pfm: malformed PFM"):
        io.read_pfm(path)


def test_pfm_cr_line_ends_with_a_first_data_byte_of_0x0a(tmp_path):
    values = np.array([[struct.unpack("<f", b"\x0a\x00\x80\x3f")[0], 2.0]], dtype=np.float32)
    path = tmp_path / "cr.pfm"
    path.write_bytes(b"Pf\r2 1\r-1.0\r" + values.astype("<f4").tobytes())
    np.testing.assert_array_equal(io.read_pfm(path), values)
    # the same bytes with CRLF line ends, cut one byte short, stay truncated
    path.write_bytes(b"Pf\r\n2 1\r\n-1.0\r\n" + values.astype("<f4").tobytes()[:-1])
    with pytest.raises(io.DataFormatError, match="truncated"):
        io.read_pfm(path)


def test_corrupt_lzw_tiff_is_refused_not_half_decoded(tmp_path):
    import tifffile

    good = tmp_path / "x.tif"
    cv2.imwrite(str(good), (np.random.default_rng(0).random((64, 64, 3)) * 255).astype(np.uint8))  # LZW
    page = tifffile.TiffFile(good).pages[0]
    start, count = page.dataoffsets[-1], page.databytecounts[-1]
    raw = bytearray(good.read_bytes())
    raw[start + count // 3:start + count] = bytes(count - count // 3)
    bad = tmp_path / "y.tif"
    bad.write_bytes(bytes(raw))
    assert io.read_image(good).shape == (64, 64, 3)
    with pytest.raises(io.DataFormatError, match="y.tif: corrupt TIFF"):
        io.read_image(bad)
    # also when the user silenced OpenCV's log, through which libtiff's errors come
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        with pytest.raises(io.DataFormatError, match="corrupt TIFF"):
            io.read_image(bad)
    finally:
        cv2.utils.logging.setLogLevel(level)
    # libtiff's warnings are not errors: OpenCV's own BGRA TIFF (no ExtraSamples tag) reads
    cv2.imwrite(str(tmp_path / "bgra.tif"), np.full((8, 8, 4), 200, np.uint8))
    with pytest.warns(UserWarning, match="bgra.tif: the TIFF decoder said"):
        assert io.read_image(tmp_path / "bgra.tif").shape == (8, 8, 3)


def test_tiff_writer_stores_one_interleaved_page_that_other_readers_see(tmp_path):
    points = np.random.default_rng(1).random((4, 5, 3)).astype(np.float32)
    io.write_tiff(tmp_path / "p.tif", points)
    np.testing.assert_array_equal(io.read_tiff(tmp_path / "p.tif"), points)
    assert cv2.imread(str(tmp_path / "p.tif"), cv2.IMREAD_UNCHANGED).shape == (4, 5, 3)  # libtiff agrees
    two = np.random.default_rng(2).random((4, 5, 2)).astype(np.float32)
    io.write_tiff(tmp_path / "q.tif", two)
    np.testing.assert_array_equal(io.read_tiff(tmp_path / "q.tif"), two)


def test_tiff_planar_palette_and_white_is_zero_images(tmp_path):
    import tifffile

    rgb = (np.random.default_rng(3).random((4, 5, 3)) * 255).astype(np.uint8)
    tifffile.imwrite(tmp_path / "planar.tif", np.ascontiguousarray(rgb.transpose(2, 0, 1)), photometric="rgb",
                     planarconfig="separate", metadata=None)  # another writer's planar RGB
    np.testing.assert_allclose(io.read_image(tmp_path / "planar.tif"), rgb / 255.0, atol=1e-6)
    colormap = np.zeros((3, 256), np.uint16)
    colormap[:, 1] = (65535, 0, 0)  # index 1 = red
    colormap[:, 2] = (0, 0, 65535)  # index 2 = blue
    tifffile.imwrite(tmp_path / "pal.tif", np.array([[1, 2]], np.uint8), photometric="palette", colormap=colormap)
    np.testing.assert_allclose(io.read_image(tmp_path / "pal.tif"), [[[1, 0, 0], [0, 0, 1]]])
    tifffile.imwrite(tmp_path / "white.tif", np.array([[0, 255]], np.uint8), photometric="miniswhite")
    np.testing.assert_allclose(io.read_image(tmp_path / "white.tif")[..., 0], [[1.0, 0.0]])


def test_ascii_pgm_maxvals(tmp_path):
    (tmp_path / "a.pgm").write_bytes(b"P2\n2 1\n4095\n0 4095\n")
    np.testing.assert_allclose(io.read_image(tmp_path / "a.pgm")[..., 0], [[0.0, 1.0]])
    # below 256 OpenCV already stretches ASCII samples to 0..255: not divided a second time
    (tmp_path / "b.pgm").write_bytes(b"P2\n3 1\n100\n0 50 100\n")
    np.testing.assert_allclose(io.read_image(tmp_path / "b.pgm")[..., 0], [[0.0, 127 / 255, 1.0]])


def test_middlebury_disparity_must_be_8_bit(tmp_path):
    cv2.imwrite(str(tmp_path / "k.png"), np.array([[2560, 12800]], np.uint16))  # a KITTI-style file
    for kind in ("middlebury-2003", "middlebury-2005"):
        with pytest.raises(io.DataFormatError, match="k.png: .*must be an 8-bit"):
            io.read_disparity(tmp_path / "k.png", kind)
    np.testing.assert_allclose(io.read_disparity(tmp_path / "k.png", np.int64(256)), [[10.0, 50.0]])


def test_disparity_png_keeps_tiny_positive_disparities_valid_and_refuses_bad_scales(tmp_path):
    path = tmp_path / "d.png"
    io.write_disparity_png(path, np.array([[1e-3, 0.0, -2.0, np.nan, 3.0]]), 256)
    np.testing.assert_array_equal(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), [[1, 0, 0, 0, 768]])
    for scale in (float("nan"), float("inf"), 0, -1):
        with pytest.raises(ValueError, match="scale must be a positive number"):
            io.write_disparity_png(path, np.ones((2, 2)), scale)


def test_multi_page_tiff_without_metadata_is_read_whole(tmp_path):
    import tifffile

    stack = np.random.default_rng(4).random((3, 6, 8)).astype(np.float32)
    tifffile.imwrite(tmp_path / "s.tif", stack, photometric="minisblack", metadata=None)  # 3 pages
    np.testing.assert_array_equal(io.read_tiff(tmp_path / "s.tif"), stack)


def test_writers_refuse_what_the_readers_would_refuse(tmp_path):
    with pytest.raises(ValueError, match="non-empty"):
        io.write_pfm(tmp_path / "e.pfm", np.zeros((0, 4), np.float32))
    for suffix in (".pfm", ".npy"):
        with pytest.raises(ValueError, match="H×W disparity"):
            io.write_disparity(tmp_path / f"c{suffix}", np.zeros((4, 5, 3), np.float32))


def test_jpeg_exif_orientation_is_not_applied(tmp_path):
    img = np.zeros((2, 6, 3), np.uint8)
    img[:, :3] = 255
    ok, buf = cv2.imencode(".jpg", img)
    raw = buf.tobytes()
    # an APP1 Exif segment with Orientation = 6 (rotate 90° clockwise), inserted after SOI
    tiff = b"MM\x00\x2a\x00\x00\x00\x08" + b"\x00\x01" + b"\x01\x12\x00\x03\x00\x00\x00\x01\x00\x06\x00\x00" + b"\x00" * 4
    app1 = b"Exif\x00\x00" + tiff
    jpeg = raw[:2] + b"\xff\xe1" + (len(app1) + 2).to_bytes(2, "big") + app1 + raw[2:]
    (tmp_path / "r.jpg").write_bytes(jpeg)
    assert cv2.imread(str(tmp_path / "r.jpg")).shape == (6, 2, 3)  # a viewer turns it
    # the sensor's grid, which calibrations and epipolar lines describe, as for PNG and TIFF
    assert io.read_image(tmp_path / "r.jpg").shape == (2, 6, 3)


def test_a_folder_given_as_a_file_is_named_as_a_folder(tmp_path):
    with pytest.raises(IsADirectoryError, match="is a folder"):
        io.read_image(tmp_path)


def test_tiff_header_claiming_a_huge_size_and_page_stacks_where_one_image_is_expected(tmp_path):
    import struct

    import tifffile

    path = tmp_path / "big.tif"
    cv2.imwrite(str(path), np.zeros((8, 8, 3), np.uint8))  # LZW: decoded by OpenCV here
    with tifffile.TiffFile(path) as tif:
        tags = {t.name: (t.valueoffset, int(t.dtype)) for t in tif.pages[0].tags.values()}
    raw = bytearray(path.read_bytes())
    for name in ("ImageWidth", "ImageLength"):
        offset, dtype = tags[name]
        struct.pack_into("<H" if dtype == 3 else "<I", raw, offset, 60000)
    path.write_bytes(bytes(raw))
    with pytest.raises(io.DataFormatError, match="big.tif"):
        io.read_image(path)
    stack = np.zeros((2, 6, 8), np.float32)
    tifffile.imwrite(tmp_path / "stack.tif", stack, photometric="minisblack", metadata=None)
    for read in (io.read_image, io.read_disparity):
        with pytest.raises(io.DataFormatError, match="a multi-page TIFF \\(2 pages\\)"):
            read(tmp_path / "stack.tif")


# ---------------------------------------------------------------------------------------------
# damaged files that decoders return as plausible arrays (found by fuzzing)


def test_a_tiff_whose_directories_loop_is_refused_quickly(tmp_path):
    import struct

    def ifd(height, next_ifd):  # one 4 x height float32 strip at offset 512
        entries = [(256, 4, 1, 4), (257, 4, 1, height), (258, 3, 1, 32), (273, 4, 1, 512), (277, 3, 1, 1),
                   (278, 4, 1, 4), (279, 4, 1, 64), (339, 3, 1, 3)]
        return struct.pack("<H", len(entries)) + b"".join(struct.pack("<HHII", *e) for e in entries) + \
            struct.pack("<I", next_ifd)

    second = 8 + len(ifd(0, 0))  # page 0 points to page 1, which points to itself
    raw = (b"II*\0" + struct.pack("<I", 8) + ifd(0, second) + ifd(4, second)).ljust(512, b"\0") + bytes(64)
    (tmp_path / "loop.tif").write_bytes(raw)
    import subprocess
    import sys

    # in a child process: a regression would spin forever (tifffile's series iteration did)
    code = ("import sys\nfrom stereomamba.data import io\ntry:\n    io.read_disparity(sys.argv[1], 'tiff')\n"
            "except io.DataFormatError as e:\n    print('refused:', e)\nelse:\n    print('read')")
    done = subprocess.run([sys.executable, "-c", code, str(tmp_path / "loop.tif")], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith(("refused:", "read")) and ("loop.tif" in done.stdout or done.stdout == "read\n")


def test_a_tiff_with_a_short_or_missing_segment_is_refused(tmp_path):
    import tifffile

    disp = np.arange(24 * 20, dtype=np.float32).reshape(24, 20)
    tifffile.imwrite(tmp_path / "tiled.tif", disp, tile=(16, 16))
    raw = (tmp_path / "tiled.tif").read_bytes()
    last = tifffile.TiffFile(tmp_path / "tiled.tif").pages[0].dataoffsets[-1]
    (tmp_path / "cut.tif").write_bytes(raw[:last + 128])  # the last tile cut short
    with pytest.raises(io.DataFormatError, match=r"cut.tif: corrupt TIFF"):
        io.read_disparity(tmp_path / "cut.tif", "tiff")
    # a strip whose byte count is 0 ("sparse"): tifffile would fill it with zeros
    tifffile.imwrite(tmp_path / "strips.tif", disp, rowsperstrip=4)
    page = tifffile.TiffFile(tmp_path / "strips.tif").pages[0]
    tag = page.tags["StripByteCounts"]
    patched = bytearray((tmp_path / "strips.tif").read_bytes())
    offset = tag.valueoffset + 4 * 2  # the third strip's count (LONG values stored out of line)
    patched[offset:offset + 4] = (0).to_bytes(4, "little")
    (tmp_path / "sparse.tif").write_bytes(bytes(patched))
    with pytest.raises(io.DataFormatError, match=r"sparse.tif: corrupt TIFF: strip/tile \d+ is missing"):
        io.read_disparity(tmp_path / "sparse.tif", "tiff")
    np.testing.assert_array_equal(io.read_disparity(tmp_path / "strips.tif", "tiff"), disp)  # intact: read


def test_a_crlf_pfm_one_byte_short_is_truncated_not_shifted(tmp_path):
    body = (np.arange(4, dtype="<f4").reshape(2, 2) + 1)[::-1].tobytes()
    for header in (b"Pf\n2 2\n-1\r\n", b"Pf 2 2 -1\r\n"):
        (tmp_path / "x.pfm").write_bytes(header + body[:-1])
        with pytest.raises(io.DataFormatError, match="truncated PFM"):
            io.read_pfm(tmp_path / "x.pfm")
    # the CR-only header whose first data byte is 0x0A still reads
    data = np.array([[np.frombuffer(b"\x0a\x00\x00\x00", "<f4")[0], 1.0]], np.float32)
    (tmp_path / "cr.pfm").write_bytes(b"Pf\r2 1\r-1\r" + data[::-1].astype("<f4").tobytes())
    np.testing.assert_array_equal(io.read_pfm(tmp_path / "cr.pfm"), data)


def test_an_npy_whose_header_shape_was_damaged_is_refused(tmp_path):
    np.save(tmp_path / "d.npy", np.ones((24, 20), np.float32))
    raw = (tmp_path / "d.npy").read_bytes()
    (tmp_path / "d.npy").write_bytes(raw.replace(b"(24, 20)", b"(24, 2) "))
    with pytest.raises(io.DataFormatError, match=r"d.npy: its header describes a \(24, 2\) float32 array"):
        io.read_disparity(tmp_path / "d.npy", "npy")


def test_jpeg_data_corruption_is_an_error_padding_before_the_end_a_warning(tmp_path):
    from stereomamba.data.io import _jpeg_data_corrupt

    assert _jpeg_data_corrupt("Corrupt JPEG data: bad Huffman code")
    assert _jpeg_data_corrupt("Corrupt JPEG data: 12 extraneous bytes before marker 0xd3")
    assert _jpeg_data_corrupt("Corrupt JPEG data: found marker 0xd5 instead of RST2")
    assert _jpeg_data_corrupt("Inconsistent progression sequence for component 0 coefficient 1")
    assert not _jpeg_data_corrupt("Corrupt JPEG data: 3 extraneous bytes before marker 0xd9")
    rng = np.random.default_rng(0)
    io.write_image(tmp_path / "a.jpg", rng.random((64, 64, 3)))
    raw = (tmp_path / "a.jpg").read_bytes()
    scan = raw.find(b"\xff\xda")
    refused = 0
    for k in range(scan + 40, len(raw) - 4, 7):  # flip bits in the entropy-coded data
        damaged = bytearray(raw)
        damaged[k] ^= 0x10
        (tmp_path / "b.jpg").write_bytes(bytes(damaged))
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                io.read_image(tmp_path / "b.jpg")
        except io.DataFormatError as e:
            assert "b.jpg: corrupt JPEG" in str(e)
            refused += 1
    assert refused > 0


def test_netpbm_headers_are_parsed_whole(tmp_path):
    # a comment longer than any fixed window still leaves the maxval found
    (tmp_path / "c.pgm").write_bytes(b"P5\n#" + b"x" * 600 + b"\n2 2\n100\n" + bytes([0, 50, 100, 100]))
    np.testing.assert_allclose(io.read_image(tmp_path / "c.pgm")[..., 0], [[0, 0.5], [1, 1]])
    (tmp_path / "p.pam").write_bytes(b"P7\nWIDTH 2\nHEIGHT 1\nDEPTH 1\nMAXVAL 100\nTUPLTYPE GRAYSCALE\nENDHDR\n"
                                     + bytes([0, 100]))
    from stereomamba.data.io import _netpbm_header

    header = _netpbm_header((tmp_path / "p.pam").read_bytes(), "p.pam")
    assert (header.width, header.height, header.channels, header.maxval) == (2, 1, 1, 100)
    # a size digit damaged: more samples than the header's image is an error, not a crop
    (tmp_path / "s.pgm").write_bytes(b"P5\n4 1\n255\n" + bytes(8))
    with pytest.raises(io.DataFormatError, match=r"s.pgm: 4 bytes after the 4x1 image"):
        io.read_image(tmp_path / "s.pgm")
    # a disparity PGM must keep its stored integers: a maxval other than 255 would be stretched
    (tmp_path / "d.pgm").write_bytes(b"P2\n2 1\n100\n0 100\n")
    with pytest.raises(io.DataFormatError, match="disparity PGM must have maxval 255"):
        io.read_disparity(tmp_path / "d.pgm", "middlebury-2003")
    (tmp_path / "ok.pgm").write_bytes(b"P5\n2 1\n255\n" + bytes([0, 40]))
    np.testing.assert_array_equal(io.read_disparity(tmp_path / "ok.pgm", "middlebury-2003"), [[0, 10]])


def test_a_png_whose_header_height_was_damaged_is_refused(tmp_path):
    import zlib

    io.write_image(tmp_path / "a.png", np.random.default_rng(0).random((24, 20, 3)))
    raw = bytearray((tmp_path / "a.png").read_bytes())
    raw[20:24] = (19).to_bytes(4, "big")  # IHDR height 24 -> 19, CRC recomputed
    raw[29:33] = zlib.crc32(bytes(raw[12:29])).to_bytes(4, "big")
    (tmp_path / "b.png").write_bytes(bytes(raw))
    with pytest.raises(io.DataFormatError, match=r"(?i)b.png: corrupt PNG: .*too much image data"):
        io.read_image(tmp_path / "b.png")


def _set_strip_counts(path, out, change):
    import struct

    import tifffile

    raw = bytearray(path.read_bytes())
    with tifffile.TiffFile(path) as tif:
        page = tif.pages[0]
        tag = page.tags["StripByteCounts"]
        counts = change(list(page.databytecounts))
    fmt = {3: "H", 4: "I", 16: "Q"}[tag.dtype]
    for i, value in enumerate(counts):
        struct.pack_into("<" + fmt, raw, tag.valueoffset + i * struct.calcsize(fmt), value)
    out.write_bytes(bytes(raw))


def test_old_writers_tiff_strip_quirks_still_read(tmp_path):
    import tifffile

    image = np.random.default_rng(1).integers(0, 256, (97, 131), dtype=np.uint8)
    tifffile.imwrite(tmp_path / "one.tif", image, rowsperstrip=97, compression=None, metadata=None)
    tifffile.imwrite(tmp_path / "ten.tif", image, rowsperstrip=10, compression=None, metadata=None)
    quirks = {
        # a single strip with a bogus count of 0 (libtiff's "Plexus" case) or one past the end
        "zero.tif": ("one.tif", lambda c: [0]),
        "past_end.tif": ("one.tif", lambda c: [c[0] + 4096]),
        # the last strip declared at full rows-per-strip, ending at the end of the file
        "last_full.tif": ("ten.tif", lambda c: c[:-1] + [10 * 131]),
        "padded.tif": ("ten.tif", lambda c: [x + 16 for x in c[:-1]] + c[-1:]),
    }
    for name, (source, change) in quirks.items():
        _set_strip_counts(tmp_path / source, tmp_path / name, change)
        got = io.read_image(tmp_path / name)
        np.testing.assert_array_equal(got[..., 0], image / 255.0 if got.dtype == np.float64 else
                                      (image / np.float32(255)).astype(got.dtype), err_msg=name)


def test_jpeg_junk_between_header_segments_is_not_corruption(tmp_path):
    io.write_image(tmp_path / "a.jpg", np.random.default_rng(0).random((32, 32, 3)))
    raw = (tmp_path / "a.jpg").read_bytes()
    dht = raw.find(b"\xff\xc4")
    (tmp_path / "junk.jpg").write_bytes(raw[:dht] + b"\x00" + raw[dht:])  # as some webcams write
    with pytest.warns(UserWarning, match="extraneous bytes before marker 0xc4"):
        np.testing.assert_array_equal(io.read_image(tmp_path / "junk.jpg"), io.read_image(tmp_path / "a.jpg"))


def test_binary_pgm_disparities_keep_any_maxval(tmp_path):
    # OpenCV returns a binary P5's samples as stored whatever its maxval (only ASCII is stretched)
    (tmp_path / "d.pgm").write_bytes(b"P5\n2 1\n99\n" + bytes([0, 40]))
    np.testing.assert_array_equal(io.read_disparity(tmp_path / "d.pgm", "middlebury-2003"), [[0, 10]])


def test_decoder_message_capture_is_safe_across_threads(tmp_path):
    import os
    import zlib
    from concurrent.futures import ThreadPoolExecutor

    good = np.random.default_rng(0).random((24, 20, 3))
    io.write_image(tmp_path / "good.png", good)
    raw = bytearray((tmp_path / "good.png").read_bytes())
    raw[20:24] = (19).to_bytes(4, "big")
    raw[29:33] = zlib.crc32(bytes(raw[12:29])).to_bytes(4, "big")
    (tmp_path / "bad.png").write_bytes(bytes(raw))  # libpng: "Too much image data"
    before = os.readlink("/proc/self/fd/2") if os.path.exists("/proc/self/fd/2") else None

    def read(k):
        name = "bad.png" if k % 10 == 0 else "good.png"
        try:
            io.read_image(tmp_path / name)
            return name, "ok"
        except io.DataFormatError as e:
            return name, "refused" if name in str(e) else f"wrong file named: {e}"

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with ThreadPoolExecutor(4) as pool:
            outcomes = list(pool.map(read, range(200)))
    assert {o for n, o in outcomes if n == "good.png"} == {"ok"}  # never another thread's message
    assert {o for n, o in outcomes if n == "bad.png"} == {"refused"}
    if before is not None:
        assert os.readlink("/proc/self/fd/2") == before  # stderr restored
