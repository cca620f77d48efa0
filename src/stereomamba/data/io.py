"""Readers and writers for stereo images and disparity maps.

Every reader names the offending file in its error (:class:`DataFormatError`, a ``ValueError``)
and validates what it decodes, so a corrupt or truncated file can never come back as a partial
or garbage array. Disparity conventions (see ``shared/spec/data-and-protocols.md``):

=====================  ==============================  ==========
kind                   encoding                        invalid
=====================  ==============================  ==========
``kitti``              uint16 PNG, value / 256         0
``scared``             uint16 PNG, value / 128         0
``middlebury-2001``    uint8 PNG, value / 16           0
``middlebury-2003``    uint8 PNG/PGM, value / 4        0
``middlebury-2005``    uint8 PNG, value / 1 (``/2``, ``/3`` for half / third size: pass a factor)  0
``pfm``                float32 PFM                     inf / nan
``npy``                float ``.npy``                  inf / nan
``tiff``               float TIFF                      inf / nan
=====================  ==============================  ==========

Decoded disparities are float32 H×W with every invalid pixel set to 0.
"""

from __future__ import annotations

import numbers
import os
import re
import sys
import tempfile
import threading
import warnings
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

PathLike = str | Path

# the largest image side we accept: a header claiming more is corrupt, not a real image
MAX_SIDE = 1 << 15

PNG_SCALES: dict[str, float] = {
    "kitti": 256.0,
    "scared": 128.0,
    "middlebury-2001": 16.0,
    "middlebury-2003": 4.0,
    "middlebury-2005": 1.0,
}
FLOAT_KINDS = ("pfm", "npy", "tiff")


class DataFormatError(ValueError):
    """A file that is missing, corrupt, truncated or not of the expected type."""


def _existing_file(path: PathLike) -> Path:
    p = Path(path)
    if p.is_dir():
        raise IsADirectoryError(f"{p}: is a folder, expected a file")
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such file")
    return p


def _read_bytes(path: PathLike) -> bytes:
    return _existing_file(path).read_bytes()


def _check_complete(raw: bytes, path: PathLike) -> None:
    """Refuse PNG / JPEG streams without their end marker: some decoders return a partial image."""
    if raw.startswith(b"\x89PNG\r\n\x1a\n"):
        if not _png_has_end(raw):
            raise DataFormatError(f"{path}: truncated PNG (its chunks end before the IEND chunk)")
        # a corrupt header can claim gigapixels: refuse before the decoder allocates them
        width, height = int.from_bytes(raw[16:20], "big"), int.from_bytes(raw[20:24], "big")
        if not (0 < width <= MAX_SIDE and 0 < height <= MAX_SIDE):
            raise DataFormatError(f"{path}: implausible PNG size {width}x{height}")
    if raw.startswith(b"\xff\xd8"):
        # image data stuffs every 0xFF byte (FF 00), so an FF D9 after the first scan header is the
        # end marker (bytes after it, as some cameras append, are not the image's)
        scan = raw.find(b"\xff\xda")
        if scan < 0 or raw.find(b"\xff\xd9", scan) < 0:
            raise DataFormatError(f"{path}: truncated JPEG (no end-of-image marker after its image data)")
        size = _jpeg_size(raw)
        if size is None:
            raise DataFormatError(f"{path}: corrupt JPEG (no frame header)")
        width, height = size
        # a header can claim 30000x30000 in a few kB: the decoder would allocate gigabytes of grey
        if not (0 < width <= MAX_SIDE and 0 < height <= MAX_SIDE) or width * height > MAX_JPEG_PIXELS_PER_BYTE * len(raw):
            raise DataFormatError(f"{path}: implausible JPEG size {width}x{height} for a {len(raw)}-byte file")


def _png_has_end(raw: bytes) -> bool:
    """Whether the chunk sequence (length, type, data, CRC) reaches IEND within ``raw``."""
    i = 8
    while i + 8 <= len(raw):
        length = int.from_bytes(raw[i:i + 4], "big")
        if raw[i + 4:i + 8] == b"IEND":
            return i + 12 <= len(raw)
        i += 12 + length
    return False


# even a flat grey JPEG needs about a bit per 8x8 block; 5,000 pixels per byte is far beyond any real file
MAX_JPEG_PIXELS_PER_BYTE = 5000
_JPEG_FRAME_MARKERS = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg_size(raw: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's start-of-frame segment, walking the marker segments."""
    return _walk_jpeg_header(raw)[0]


def _walk_jpeg_header(raw: bytes) -> tuple[tuple[int, int] | None, bool]:
    """((width, height) of the frame header or None, whether junk sat between segments), walking
    the segments up to the first scan. Junk between segments is skipped up to the next 0xFF, as
    libjpeg resynchronises on it."""
    size, junk = None, False
    i = 2
    while i + 4 <= len(raw):
        if raw[i] != 0xFF:
            junk = True
            following = raw.find(b"\xff", i)
            if following < 0:
                break
            i = following
            continue
        marker = raw[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # segments without a length
            i += 2
            continue
        length = int.from_bytes(raw[i + 2:i + 4], "big")
        if marker in _JPEG_FRAME_MARKERS and size is None:
            if i + 9 > len(raw):
                break
            size = int.from_bytes(raw[i + 7:i + 9], "big"), int.from_bytes(raw[i + 5:i + 7], "big")
        if marker == 0xDA or length < 2:  # the image data (or a broken segment): the header ends
            break
        i += 2 + length
    return size, junk


def _decode(path: PathLike, flags: int, raw: bytes | None = None) -> np.ndarray:
    """Decode ``path`` (its bytes ``raw`` when the caller has read them already)."""
    raw = _read_bytes(path) if raw is None else raw
    if not raw:
        raise DataFormatError(f"{path}: empty file")
    _check_complete(raw, path)
    is_jpeg = raw.startswith(b"\xff\xd8")
    is_png = raw.startswith(b"\x89PNG\r\n\x1a\n")
    # IMREAD_UNCHANGED also ignores a JPEG's EXIF orientation, deliberately: a calibration and the
    # epipolar geometry describe the sensor's pixel grid, which a rotation for display would turn
    # (epipolar lines vertical), and PNG / TIFF carry no such tag for the other view to match
    try:
        with _decoder_messages() if is_jpeg or is_png else nullcontext([]) as messages:
            img = cv2.imdecode(np.frombuffer(raw, dtype=np.uint8), flags)
    except cv2.error as e:  # OpenCV rejects some corrupt headers by raising
        raise DataFormatError(f"{path}: cannot decode image ({e.msg if hasattr(e, 'msg') else e})") from None
    if is_jpeg:
        _check_jpeg_messages(messages, path, raw)
    if is_png:
        _check_png_messages(messages, path)
    if img is None or img.size == 0:
        raise DataFormatError(f"{path}: not a readable image (corrupt, truncated or unsupported format)")
    return img


# libjpeg's warnings that mean blocks were missing and the decoder filled them with grey
_JPEG_DATA_LOST = ("premature end of data segment", "premature end of jpeg file")


_STDERR_CAPTURE = threading.RLock()  # re-entrant: a nested capture must not deadlock


@contextmanager
def _decoder_messages() -> Iterator[list[str]]:
    """Collect what the C decoders print to file descriptor 2 during the block.

    libjpeg reports a scan that ended early (a file cut short, with an end marker after the
    cut) only as a printed warning, and OpenCV returns the image with grey blocks; libtiff's
    errors on a corrupt strip reach OpenCV's log, and the half-decoded image is returned anyway:
    the only way to notice is to read what they print. Anything else printed meanwhile (other
    warnings, or another thread's output) comes back as a Python warning naming the file.
    """
    messages: list[str] = []
    # fd 2 is the process's: two threads redirecting it at once would read each other's messages
    # and could leave it pointing at a deleted file
    with _STDERR_CAPTURE:
        try:
            sys.stderr.flush()
            capture = tempfile.TemporaryFile()
        except (OSError, ValueError):  # no usable stderr or temporary folder: decode without listening
            yield messages
            return
        with capture:
            try:
                saved = os.dup(2)
            except OSError:  # no fd 2 (a daemon)
                yield messages
                return
            os.dup2(capture.fileno(), 2)
            try:
                yield messages
            finally:
                os.dup2(saved, 2)
                os.close(saved)
            capture.seek(0)
            text = capture.read()
    if text:
        messages.extend(text.decode(errors="replace").splitlines())


@contextmanager
def _opencv_log_level(level: int) -> Iterator[None]:
    """OpenCV's log at least this verbose during the block: libtiff's errors reach us only through
    it, and OPENCV_LOG_LEVEL=SILENT (or ERROR) would hide them (or the warnings)."""
    previous = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(max(previous, level))
    try:
        yield
    finally:
        cv2.utils.logging.setLogLevel(previous)


def _check_tiff_messages(messages: list[str], path: PathLike) -> None:
    # libtiff's errors (a strip that does not decode, a directory that cannot be read) mean the
    # image is incomplete; its warnings (unknown tags, extra samples) do not
    errors = [m.strip() for m in messages if "tiff_error" in m.lower()]
    if errors:
        raise DataFormatError(f"{path}: corrupt TIFF: libtiff reported {errors[0]}")
    _warn_decoder_said("TIFF", messages, path)


def _warn_decoder_said(kind: str, messages: list[str], path: PathLike) -> None:
    """What a decoder printed that is no error (or another thread printed meanwhile), as one
    Python warning naming the file, attributed to the reader's caller."""
    others = [m.strip() for m in messages if m.strip()]
    if others:
        warnings.warn(f"{path}: the {kind} decoder said: {' | '.join(others)}", stacklevel=5)


def _check_png_messages(messages: list[str], path: PathLike) -> None:
    # libpng's "Too much image data": more rows than the header's height, which it drops (a
    # damaged IHDR returns a cropped image); other warnings leave the image whole
    cropped = [m for m in messages if "too much image data" in m.lower()]
    if cropped:
        raise DataFormatError(f"{path}: corrupt PNG: {cropped[0].strip()} (its header's size does not match the "
                              "image data; the decoder would crop it)")
    failed = [m for m in messages if "libpng error" in m.lower()]
    if failed:
        raise DataFormatError(f"{path}: corrupt PNG: {failed[0].strip()}")
    _warn_decoder_said("PNG", messages, path)


def _check_jpeg_messages(messages: list[str], path: PathLike, raw: bytes) -> None:
    lost = [m for m in messages if any(k in m.lower() for k in _JPEG_DATA_LOST)]
    if lost:
        raise DataFormatError(f"{path}: corrupt JPEG: the image data ends early ({lost[0].strip()}); "
                              "the decoder would fill the rest with grey")
    # whether junk sits between the header's segments: only asked when libjpeg complained
    header_junk = any("corrupt jpeg data" in m.lower() for m in messages) and _walk_jpeg_header(raw)[1]
    corrupt = [m for m in messages if _jpeg_data_corrupt(m, header_junk)]
    if corrupt:
        raise DataFormatError(f"{path}: corrupt JPEG: {corrupt[0].strip()} (the decoded image would be wrong)")
    # e.g. "3 extraneous bytes before marker 0xd9": padding before the end marker, the image is complete
    _warn_decoder_said("JPEG", messages, path)


def _jpeg_data_corrupt(message: str, header_junk: bool = False) -> bool:
    """libjpeg's "Corrupt JPEG data" (a bad Huffman code, a missing restart marker, junk inside the
    scan) and "Inconsistent progression" mean wrong pixels. Junk right before the end marker
    (0xd9) comes after every pixel and is only padding; junk between the header's segments (some
    webcams and encoders write it: ``header_junk``) before a marker that is no restart marker
    comes before any pixel."""
    text = message.lower()
    if "inconsistent progression" in text:
        return True
    if "corrupt jpeg data" not in text:
        return False
    junk = re.search(r"extraneous bytes before marker 0x([0-9a-f]{2})\b", text)
    if junk is None:
        return True
    marker = int(junk.group(1), 16)
    return not (marker == 0xD9 or (header_junk and not 0xD0 <= marker <= 0xD7))


# ---------------------------------------------------------------------------------------------
# images


def read_image(path: PathLike) -> np.ndarray:
    """Read an image as float32 H×W×3 RGB in [0, 1].

    Grayscale is replicated to three channels, alpha is dropped, 8- and 16-bit integer images are
    scaled by their type's maximum; float images must already lie in [0, 1].
    """
    if Path(path).suffix.lower() in (".tif", ".tiff"):
        img = _read_tiff_array(path, as_image=True, single_image=True)
    else:
        raw = _read_bytes(path)
        img = _decode(path, cv2.IMREAD_UNCHANGED, raw)
        if img.ndim == 3:
            img = img[..., 2::-1] if img.shape[2] >= 3 else img  # BGR(A) -> RGB
        netpbm = _checked_netpbm_header(raw, path)
        maxval = None if netpbm is None else netpbm.maxval
        if maxval is not None and raw[:2] in (b"P2", b"P3") and maxval < 256:
            maxval = None  # OpenCV already stretches an ASCII file's samples to 0..255
        if maxval is not None and maxval not in (255, 65535):
            # a 12-bit PGM (maxval 4095) is white at 4095, not at the 65535 of its uint16 samples
            return _to_rgb_float(img, path, scale=float(maxval))
    return _to_rgb_float(img, path)


@dataclass(frozen=True)
class _NetpbmHeader:
    magic: bytes
    width: int
    height: int
    channels: int
    maxval: int | None
    data_start: int  # where the samples begin


_NETPBM_CHANNELS = {b"P1": 1, b"P2": 1, b"P3": 3, b"P4": 1, b"P5": 1, b"P6": 3}
_NETPBM_HEADER_LIMIT = 1 << 16  # comments may be long, but not a header of 64 kB


def _netpbm_header(raw: bytes, path: PathLike) -> _NetpbmHeader | None:
    """Parse a netpbm header token by token (comments of any length anywhere in it); None when
    ``raw`` is no netpbm file."""
    magic = raw[:2]
    if magic == b"P7":
        return _pam_header(raw, path)
    if magic not in _NETPBM_CHANNELS:
        return None
    wanted = 2 if magic in (b"P1", b"P4") else 3
    tokens: list[int] = []
    i, end = 2, min(len(raw), _NETPBM_HEADER_LIMIT)
    while len(tokens) < wanted:
        while i < end and raw[i:i + 1].isspace():
            i += 1
        if i < end and raw[i:i + 1] == b"#":
            i = raw.find(b"\n", i, end)
            if i < 0:
                break
            continue
        start = i
        while i < end and raw[i:i + 1].isdigit():
            i += 1
        if i == start:
            break
        tokens.append(int(raw[start:i]))
    if len(tokens) < wanted or i >= len(raw) or not raw[i:i + 1].isspace():
        raise DataFormatError(f"{path}: malformed {magic.decode()} header (width, height"
                              f"{', maxval' if wanted == 3 else ''} expected)")
    maxval = tokens[2] if wanted == 3 else None
    return _NetpbmHeader(magic, tokens[0], tokens[1], _NETPBM_CHANNELS[magic], maxval, i + 1)


def _pam_header(raw: bytes, path: PathLike) -> _NetpbmHeader:
    """P7 (PAM): ``KEY value`` lines up to ``ENDHDR``."""
    end = raw.find(b"ENDHDR", 0, _NETPBM_HEADER_LIMIT)
    if end < 0 or raw[end + 6:end + 7] != b"\n":
        raise DataFormatError(f"{path}: malformed PAM header (no ENDHDR line)")
    fields: dict[str, int] = {}
    for line in raw[2:end].splitlines():
        parts = line.split(b"#", 1)[0].split()
        if len(parts) == 2 and parts[0] in (b"WIDTH", b"HEIGHT", b"DEPTH", b"MAXVAL") and parts[1].isdigit():
            fields[parts[0].decode()] = int(parts[1])
    missing = [k for k in ("WIDTH", "HEIGHT", "DEPTH", "MAXVAL") if k not in fields]
    if missing:
        raise DataFormatError(f"{path}: malformed PAM header (no {', '.join(missing)})")
    return _NetpbmHeader(b"P7", fields["WIDTH"], fields["HEIGHT"], fields["DEPTH"], fields["MAXVAL"], end + 7)


def _checked_netpbm_header(raw: bytes, path: PathLike) -> _NetpbmHeader | None:
    """:func:`_netpbm_header`, and a binary file must hold exactly one image's samples: more would
    be a second image (which we do not read) or a header whose size was damaged, which a decoder
    would crop silently."""
    header = _netpbm_header(raw, path)
    if header is None or header.magic not in (b"P5", b"P6", b"P7") or header.maxval is None:
        return header
    size = header.width * header.height * header.channels * (1 if header.maxval < 256 else 2)
    extra = raw[header.data_start + size:]
    if extra.strip():  # a trailing newline is harmless
        raise DataFormatError(f"{path}: {len(extra)} bytes after the {header.width}x{header.height} image its "
                              f"header describes (a damaged size, or several images in one file, which is not read)")
    return header


def _to_rgb_float(img: np.ndarray, path: PathLike, scale: float | None = None) -> np.ndarray:
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    elif img.ndim == 3 and img.shape[2] == 1:
        img = np.repeat(img, 3, axis=2)
    elif img.ndim == 3 and img.shape[2] in (3, 4):
        img = img[..., :3]
    else:
        raise DataFormatError(f"{path}: expected a grayscale or RGB image, got shape {img.shape}")
    if scale is not None and img.dtype in (np.uint8, np.uint16):
        out = np.minimum(img.astype(np.float32) / np.float32(scale), 1.0)
    elif img.dtype == np.uint8:
        out = img.astype(np.float32) / 255.0
    elif img.dtype == np.uint16:
        out = img.astype(np.float32) / 65535.0
    elif img.dtype in (np.float32, np.float64):
        out = img.astype(np.float32)
        if not np.isfinite(out).all() or out.min() < 0 or out.max() > 1:
            raise DataFormatError(f"{path}: float image values must be finite and in [0, 1]")
    else:
        raise DataFormatError(f"{path}: unsupported image dtype {img.dtype}")
    return np.ascontiguousarray(out)


def write_image(path: PathLike, img: np.ndarray) -> None:
    """Write RGB (H×W×3 or H×W) as an 8-bit image (format from the suffix): float in [0, 1], or
    uint8 written unchanged. Anything else is refused rather than guessed (a uint8 image scaled
    as if it were float would saturate to white)."""
    arr = np.asarray(img)
    if arr.ndim not in (2, 3) or (arr.ndim == 3 and arr.shape[2] != 3):
        raise ValueError(f"write_image({path}): expected H×W or H×W×3, got shape {arr.shape}")
    if arr.dtype == np.uint8:
        u8 = arr
    elif np.issubdtype(arr.dtype, np.floating):
        # float rounding (interpolation of values in [0, 1]) may overshoot by an ulp: tolerated
        if arr.size and (not np.isfinite(arr).all() or arr.min() < -1e-4 or arr.max() > 1 + 1e-4):
            raise ValueError(f"write_image({path}): float images must be finite and in [0, 1] "
                             f"(got {np.min(arr):.4g}..{np.max(arr):.4g})")
        u8 = np.clip(np.rint(arr.astype(np.float64) * 255.0), 0, 255).astype(np.uint8)
    else:
        raise ValueError(f"write_image({path}): expected float in [0, 1] or uint8, got {arr.dtype}")
    if u8.ndim == 3:
        u8 = u8[..., ::-1]
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.ascontiguousarray(u8)):
        raise ValueError(f"{path}: OpenCV could not write this image (check the suffix)")


# ---------------------------------------------------------------------------------------------
# PFM

# the scale's line may end in LF, CRLF or CR, after optional spaces: the data starts right after
# that line end, so one byte too few or too many here would shift every value silently
_PFM_HEADER = re.compile(rb"^(PF|Pf)\s+(\d+)\s+(\d+)\s+([^\s]+)(?:[ \t]*(?:\r\n|\n|\r)|\s)")


def read_pfm(path: PathLike) -> np.ndarray:
    """Read a PFM: float32 H×W (``Pf``) or H×W×3 (``PF``), rows top-down, values as stored."""
    raw = _read_bytes(path)
    # the header is three short whitespace-separated lines; 64 bytes is plenty
    m = _PFM_HEADER.match(raw[:128])
    if m is None:
        raise DataFormatError(f"{path}: not a PFM file (expected 'PF'/'Pf', width, height, scale)")
    channels = 3 if m.group(1) == b"PF" else 1
    width, height = int(m.group(2)), int(m.group(3))
    if not (0 < width <= MAX_SIDE and 0 < height <= MAX_SIDE):
        raise DataFormatError(f"{path}: implausible PFM size {width}x{height}")
    try:
        scale = float(m.group(4))
    except ValueError:
        raise DataFormatError(f"{path}: PFM scale {m.group(4)!r} is not a number") from None
    if not np.isfinite(scale) or scale == 0:
        raise DataFormatError(f"{path}: PFM scale must be a non-zero number, got {scale}")
    # the sign of the scale gives the byte order: negative = little-endian
    dtype = np.dtype("<f4" if scale < 0 else ">f4")
    expected = width * height * channels * 4
    start = m.end()
    cr_only = raw[2:3] == b"\r" and raw[3:4] != b"\n"  # the header's lines end in CR alone
    if len(raw) - start == expected - 1 and raw[start - 2:start] == b"\r\n" and cr_only:
        # a header of CR-ended lines whose first data byte happens to be 0x0A: that byte is data
        start -= 1
    payload = raw[start:]
    if len(payload) < expected:
        raise DataFormatError(f"{path}: truncated PFM ({len(payload)} of {expected} data bytes)")
    if len(payload) > expected:
        # a header misread (a fourth number on the size line, text after the scale) shifts the
        # data and leaves bytes over: a reader that ignored them would return shifted values
        raise DataFormatError(f"{path}: malformed PFM: {len(payload)} data bytes after the header, but "
                              f"{width}x{height}x{channels} float32 need {expected} (extra header fields, or "
                              "trailing bytes)")
    data = np.frombuffer(payload, dtype=dtype).astype(np.float32)
    shape = (height, width, 3) if channels == 3 else (height, width)
    # PFM stores rows bottom-up
    return np.ascontiguousarray(data.reshape(shape)[::-1])


def write_pfm(path: PathLike, array: np.ndarray, little_endian: bool = True) -> None:
    """Write float32 H×W or H×W×3 as PFM (rows top-down in ``array``)."""
    arr = np.asarray(array, dtype=np.float32)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[..., 0]
    if arr.ndim not in (2, 3) or (arr.ndim == 3 and arr.shape[2] != 3) or arr.size == 0:
        raise ValueError(f"write_pfm({path}): expected a non-empty H×W or H×W×3, got shape {arr.shape}")
    magic = "PF" if arr.ndim == 3 else "Pf"
    h, w = arr.shape[:2]
    header = f"{magic}\n{w} {h}\n{-1.0 if little_endian else 1.0}\n".encode("ascii")
    body = arr[::-1].astype("<f4" if little_endian else ">f4").tobytes()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_bytes(header + body)


# ---------------------------------------------------------------------------------------------
# TIFF / NPY


def _read_tiff_array(path: PathLike, as_image: bool = False, single_image: bool = False) -> np.ndarray:
    """The first series of a TIFF: H×W or H×W×C (a page stack as N×H×W unless ``single_image``,
    which refuses it); ``as_image`` also applies its colour interpretation (palette colours,
    inverted grey) for use as a picture."""
    import tifffile

    raw = _read_bytes(path)  # existence check with our message
    try:
        with tifffile.TiffFile(str(path)) as tif:
            page = tif.pages[0]
            # counting the pages walks the chain of directories with tifffile's loop detection:
            # a chain that points back into itself would otherwise make tif.series spin forever
            if len(tif.pages) > MAX_TIFF_PAGES:
                raise DataFormatError(f"{path}: {len(tif.pages)} TIFF pages, more than the {MAX_TIFF_PAGES} read")
            # the first series: the array as written (tifffile's shape metadata) or a page stack
            series = tif.series[0]
            for part in series.pages:
                _check_tiff_segments(part, len(raw), path)
            if single_image and len(series.pages) > 1 and not tif.is_shaped:
                raise DataFormatError(f"{path}: a multi-page TIFF ({len(series.pages)} pages) where one image is "
                                      "expected")
            arr = series.asarray()
            planar = page.planarconfig == tifffile.PLANARCONFIG.SEPARATE and page.samplesperpixel > 1
            if planar and arr.ndim == 3 and arr.shape[0] == page.samplesperpixel and \
                    (as_image or not tif.is_shaped):
                arr = np.moveaxis(arr, 0, -1)  # planar (one plane per channel) -> H×W×C
            if as_image:
                arr = _tiff_colours(arr, page, path)
    except DataFormatError:
        raise
    except Exception as e:  # tifffile raises many types for corrupt input
        if "imagecodecs" not in str(e):
            raise DataFormatError(f"{path}: not a readable TIFF ({type(e).__name__}: {e})") from None
        arr = _decode_tiff_with_opencv(raw, path, e)
    arr = np.asarray(arr)
    if arr.ndim not in (2, 3) or arr.size == 0:
        raise DataFormatError(f"{path}: expected a 2-D or H×W×C TIFF, got shape {arr.shape}")
    return arr


MAX_TIFF_PAGES = 1 << 16


def _check_tiff_segments(page: object, file_size: int, path: PathLike) -> None:
    """Every strip / tile present and inside the file: tifffile fills a missing ("sparse", byte
    count 0) segment with zeros and reshapes a short one into the image's corner, without a word.
    Uncompressed segments are judged by the samples they must hold, as readers do: a single strip
    with a bogus count of 0, or one that runs past the end, still reads whole where its samples are
    in the file (old writers' quirks, which libtiff repairs too)."""
    offsets = getattr(page, "dataoffsets", None)
    counts = getattr(page, "databytecounts", None)
    if page is None or offsets is None or counts is None:
        return
    needed = _uncompressed_segment_bytes(page, len(offsets))
    for index, (offset, count) in enumerate(zip(offsets, counts)):
        if needed is None:
            if count <= 0 or offset + count > file_size:
                raise DataFormatError(f"{path}: corrupt TIFF: a strip/tile of {count} bytes at {offset} is "
                                      f"{'missing' if count <= 0 else 'beyond the end of the file'} "
                                      f"({file_size} bytes)")
            continue
        want = needed[index]
        if count == 0 and len(offsets) > 1:
            raise DataFormatError(f"{path}: corrupt TIFF: strip/tile {index} is missing (byte count 0)")
        if 0 < count < want:
            raise DataFormatError(f"{path}: corrupt TIFF: a strip/tile of {count} bytes where {want} are needed")
        if offset + want > file_size:
            raise DataFormatError(f"{path}: corrupt TIFF: strip/tile {index} ends beyond the end of the file "
                                  f"({offset} + {want} > {file_size} bytes)")


def _uncompressed_segment_bytes(page: object, segments: int) -> list[int] | None:
    """The bytes each strip / tile of an uncompressed page holds (None when compressed, not whole
    bytes per sample, or laid out in a way not accounted for here)."""
    import tifffile

    bits = getattr(page, "bitspersample", 0)
    if getattr(page, "compression", None) != 1 or not bits or bits % 8:
        return None
    itemsize = bits // 8
    if getattr(page, "is_tiled", False):
        return [int(np.prod(page.chunks)) * itemsize] * segments  # type: ignore[attr-defined]
    height, width = int(page.imagelength), int(page.imagewidth)  # type: ignore[attr-defined]
    spp = int(page.samplesperpixel)  # type: ignore[attr-defined]
    separate = page.planarconfig == tifffile.PLANARCONFIG.SEPARATE and spp > 1  # type: ignore[attr-defined]
    planes, samples = (spp, 1) if separate else (1, spp)
    rows_per_strip = max(1, min(int(page.rowsperstrip), height))  # type: ignore[attr-defined]
    per_plane = -(-height // rows_per_strip)
    if per_plane * planes != segments or getattr(page, "imagedepth", 1) != 1:
        return None
    rows = [min(rows_per_strip, height - k * rows_per_strip) for k in range(per_plane)] * planes
    return [r * width * samples * itemsize for r in rows]


def _tiff_colours(arr: np.ndarray, page: object, path: PathLike) -> np.ndarray:
    import tifffile

    photometric = getattr(page, "photometric", None)
    if photometric == tifffile.PHOTOMETRIC.PALETTE:
        colormap = getattr(page, "colormap", None)
        if colormap is None or not np.issubdtype(arr.dtype, np.integer) or arr.ndim != 2:
            raise DataFormatError(f"{path}: palette TIFF without a usable colour map")
        colours = np.asarray(colormap, dtype=np.uint16)
        if colours.max(initial=0) <= 255:  # some writers store 8-bit entries (libtiff checks alike)
            colours = colours * np.uint16(257)
        return np.ascontiguousarray(colours.T[arr])  # 16-bit RGB
    if photometric == tifffile.PHOTOMETRIC.MINISWHITE:
        if arr.dtype == bool:
            return ~arr
        if not np.issubdtype(arr.dtype, np.unsignedinteger):
            raise DataFormatError(f"{path}: white-is-zero TIFF of {arr.dtype} samples is not supported")
        return np.iinfo(arr.dtype).max - arr  # stored with 0 as white
    return arr


def _decode_tiff_with_opencv(raw: bytes, path: PathLike, cause: Exception) -> np.ndarray:
    """A compression tifffile decodes only with the optional imagecodecs (LZW, as OpenCV and many
    cameras write): OpenCV's libtiff reads it, and what libtiff reports decides whether it is whole."""
    try:
        with _opencv_log_level(cv2.utils.logging.LOG_LEVEL_WARNING), _decoder_messages() as messages:
            arr = cv2.imdecode(np.frombuffer(raw, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as e:  # e.g. a header claiming a size OpenCV refuses to allocate
        raise DataFormatError(f"{path}: cannot decode this TIFF ({e.msg if hasattr(e, 'msg') else e})") from None
    _check_tiff_messages(messages, path)
    if arr is None:
        raise DataFormatError(f"{path}: not a readable TIFF ({type(cause).__name__}: {cause})") from None
    if arr.ndim == 3 and arr.shape[2] in (3, 4):
        arr = arr[..., [2, 1, 0, *range(3, arr.shape[2])]]  # OpenCV's BGR(A) -> the file's RGB(A)
    return arr


def read_tiff(path: PathLike) -> np.ndarray:
    """Read a TIFF as stored (e.g. SCARED's H×W×3 float point maps in mm)."""
    return _read_tiff_array(path)


def write_tiff(path: PathLike, array: np.ndarray) -> None:
    """Write an array losslessly as a zlib-compressed single-page TIFF (float maps: depth, point
    maps): H×W grey, H×W×3 RGB-ordered samples, other H×W×C as C samples per pixel."""
    import tifffile

    arr = np.asarray(array)
    if arr.ndim not in (2, 3) or arr.size == 0:
        raise ValueError(f"write_tiff({path}): expected a non-empty H×W or H×W×C, got shape {arr.shape}")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    # one page with C interleaved samples, as other readers (OpenCV, libtiff) expect; tifffile's
    # default for H×W×C grey would be H pages of W×C, readable only through its own metadata
    photometric = "rgb" if arr.ndim == 3 and arr.shape[2] == 3 else "minisblack"
    tifffile.imwrite(str(path), arr, compression="zlib", photometric=photometric,
                     planarconfig="contig" if arr.ndim == 3 else None, metadata=None)


def _read_npy(path: PathLike) -> np.ndarray:
    _existing_file(path)
    try:
        arr = np.load(str(path), allow_pickle=False)
    except Exception as e:
        raise DataFormatError(f"{path}: not a readable .npy array ({type(e).__name__}: {e})") from None
    if not isinstance(arr, np.ndarray):
        raise DataFormatError(f"{path}: expected a single array, got {type(arr).__name__}")
    _check_npy_size(path, arr)
    return arr


def _check_npy_size(path: PathLike, arr: np.ndarray) -> None:
    """np.load reads the samples its header's shape asks for and ignores the rest: a damaged shape
    would come back as a smaller array built from the first values."""
    with open(path, "rb") as f:
        version = np.lib.format.read_magic(f)
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        read_header(f)
        data_bytes = os.fstat(f.fileno()).st_size - f.tell()
    if data_bytes != arr.nbytes:
        raise DataFormatError(f"{path}: its header describes a {arr.shape} {arr.dtype} array ({arr.nbytes} bytes) but "
                              f"the file holds {data_bytes} data bytes (a damaged header, or several arrays in one "
                              "file?)")


# ---------------------------------------------------------------------------------------------
# disparity


def _single_channel(arr: np.ndarray, path: PathLike) -> np.ndarray:
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[..., 0]
    if arr.ndim == 3 and arr.shape[2] >= 3:
        # some tools save grey disparities as RGB; accept only when the channels agree
        if not (np.array_equal(arr[..., 0], arr[..., 1]) and np.array_equal(arr[..., 0], arr[..., 2])):
            raise DataFormatError(f"{path}: disparity must be single-channel, got {arr.shape[2]} differing channels")
        arr = arr[..., 0]
    if arr.ndim != 2:
        raise DataFormatError(f"{path}: disparity must be H×W, got shape {arr.shape}")
    return arr


def _clean(disp: np.ndarray) -> np.ndarray:
    out = disp.astype(np.float32, copy=True)
    out[~np.isfinite(out)] = 0.0
    return out


def read_disparity(path: PathLike, kind: str | float = "auto", factor: float = 1.0) -> np.ndarray:
    """Read a disparity map as float32 H×W with invalid pixels set to 0.

    ``kind`` is one of :data:`PNG_SCALES`' names, ``pfm``, ``npy``, ``tiff``, a number (the
    integer PNG's scale: disparity = value / scale) or ``auto`` (by suffix; integer PNGs need an
    explicit kind because their scale is not recorded in the file). ``factor`` divides the decoded
    values further (Middlebury 2005/06 half size: 2, third size: 3).
    """
    if not (np.isfinite(factor) and factor > 0):
        raise ValueError(f"read_disparity({path}): factor must be a positive number, got {factor}")
    suffix = Path(path).suffix.lower()
    if kind == "auto":
        by_suffix = {".pfm": "pfm", ".npy": "npy", ".tif": "tiff", ".tiff": "tiff"}
        if suffix not in by_suffix:
            raise ValueError(f"{path}: cannot guess the disparity encoding of '{suffix}' files; "
                             f"pass kind= one of {', '.join([*PNG_SCALES, *FLOAT_KINDS])} or a scale")
        kind = by_suffix[suffix]
    if kind == "pfm":
        disp = _single_channel(read_pfm(path), path)
    elif kind == "npy":
        disp = _single_channel(_read_npy(path), path)
        if not np.issubdtype(disp.dtype, np.floating):
            raise DataFormatError(f"{path}: .npy disparity must be floating point, got {disp.dtype}")
    elif kind == "tiff":
        disp = _single_channel(_read_tiff_array(path, single_image=True), path)
        if not np.issubdtype(disp.dtype, np.floating):
            # its scale is not recorded: reading 2560 (KITTI-style x256) as 2560 px would be silent
            raise DataFormatError(f"{path}: TIFF disparity must be floating point (pixels), got {disp.dtype}; "
                                  "store float32, or a PNG with a declared scale")
    else:
        scale = _png_scale(kind, path)
        data = _read_bytes(path)
        netpbm = _checked_netpbm_header(data, path)
        if netpbm is not None and netpbm.magic in (b"P2", b"P3") and netpbm.maxval not in (255, 65535):
            # OpenCV stretches an ASCII file's samples to the full range (binary ones come back as
            # stored): the disparity's stored integers would not
            raise DataFormatError(f"{path}: an ASCII disparity PGM must have maxval 255 (or 65535), got "
                                  f"{netpbm.maxval}")
        raw = _single_channel(_decode(path, cv2.IMREAD_UNCHANGED, data), path)
        if raw.dtype not in (np.uint8, np.uint16):
            raise DataFormatError(f"{path}: integer disparity PNG must be 8- or 16-bit, got {raw.dtype}")
        if isinstance(kind, str) and kind in ("kitti", "scared") and raw.dtype != np.uint16:
            raise DataFormatError(f"{path}: {kind} disparity must be a 16-bit PNG, got {raw.dtype}")
        if isinstance(kind, str) and kind.startswith("middlebury") and raw.dtype != np.uint8:
            # a KITTI-style x256 file read as Middlebury would give 2560 px for 10 px
            raise DataFormatError(f"{path}: {kind} disparity must be an 8-bit PNG/PGM, got {raw.dtype} "
                                  "(a 16-bit file needs its own scale: pass it as the kind)")
        if raw.dtype == np.uint8 and scale > 16:
            # 8 bits at scale 256 would cap disparities at 1 px: the scale belongs to a 16-bit file
            raise DataFormatError(f"{path}: an 8-bit PNG cannot hold disparities x{scale:g} (the largest would be "
                                  f"{255 / scale:.2f} px); is the scale meant for a 16-bit file?")
        disp = raw.astype(np.float32) / np.float32(scale)
    disp = _clean(disp)
    return disp / np.float32(factor) if factor != 1.0 else disp


def _png_scale(kind: str | float, path: PathLike) -> float:
    if isinstance(kind, numbers.Real) and not isinstance(kind, (bool, np.bool_)):
        if not (np.isfinite(float(kind)) and kind > 0):
            raise ValueError(f"read_disparity({path}): scale must be a positive number, got {kind}")
        return float(kind)
    if kind not in PNG_SCALES:
        raise ValueError(f"read_disparity({path}): unknown kind {kind!r}; expected one of "
                         f"{', '.join([*PNG_SCALES, *FLOAT_KINDS])}, 'auto' or a number")
    return PNG_SCALES[kind]


def write_disparity_png(path: PathLike, disp: np.ndarray, scale: float) -> None:
    """Write disparity as uint16 PNG of ``round(disp * scale)`` (see :func:`encode_disparity_png`)."""
    coded = encode_disparity_png(disp, scale, where=f"write_disparity_png({path})")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), coded):
        raise ValueError(f"{path}: OpenCV could not write a PNG here")


def encode_disparity_png(disp: np.ndarray, scale: float, where: str = "disparity PNG") -> np.ndarray:
    """The uint16 array of ``round(disp * scale)`` that a disparity PNG stores.

    Non-finite or <= 0 is "no disparity" (the package's convention for unmatched pixels) and
    becomes 0, the format's invalid code. A positive disparity below half a step is written as
    the smallest code, 1, so that it stays valid (off by at most 1 / scale, the format's
    resolution). Raises if a value would not fit 16 bits rather than wrapping it silently.
    """
    arr = np.asarray(disp, dtype=np.float64)
    if arr.ndim != 2 or arr.size == 0:
        raise ValueError(f"{where}: expected a non-empty H×W array, got shape {arr.shape}")
    if isinstance(scale, (bool, np.bool_)) or not (isinstance(scale, numbers.Real) and np.isfinite(float(scale))
                                                   and scale > 0):
        raise ValueError(f"{where}: scale must be a positive number, got {scale}")
    valid = np.isfinite(arr) & (arr > 0)
    coded = np.zeros(arr.shape, dtype=np.float64)
    coded[valid] = np.maximum(np.rint(arr[valid] * scale), 1.0)
    if coded.max(initial=0) > 65535:
        raise ValueError(f"{where}: disparity {arr[valid].max():.2f} exceeds "
                         f"{65535 / scale:.2f}, the largest that scale {scale} can store in 16 bits")
    return coded.astype(np.uint16)


def write_disparity(path: PathLike, disp: np.ndarray, scale: float | None = None) -> None:
    """Lossless write chosen by suffix: ``.pfm``, ``.npy``, or ``.png`` (needs ``scale``)."""
    suffix = Path(path).suffix.lower()
    arr = np.asarray(disp, dtype=np.float32)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[..., 0]
    if arr.ndim != 2 or arr.size == 0:
        # what read_disparity reads back: one channel
        raise ValueError(f"write_disparity({path}): expected a non-empty H×W disparity, got shape {arr.shape}")
    if suffix == ".pfm":
        write_pfm(path, arr)
    elif suffix == ".npy":
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        np.save(str(path), arr)
    elif suffix == ".png":
        if scale is None:
            raise ValueError(f"write_disparity({path}): a PNG needs its scale (e.g. 256 for KITTI, 128 for SCARED)")
        write_disparity_png(path, arr, scale)
    else:
        raise ValueError(f"write_disparity({path}): unsupported suffix '{suffix}' (use .pfm, .npy or .png)")
