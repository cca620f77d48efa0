"""Writers for what ``stereomamba predict`` produces, one set of files per frame.

For a frame named ``N`` under ``--out DIR``:

* ``N_disp.pfm`` (or ``N_disp.npy`` with ``--save-numpy``): lossless float32 disparity (px);
* ``N_disp16.png``: uint16 PNG of ``round(disparity * scale)``, 0 = invalid; the scale is
  recorded in ``DIR/predict.json``;
* ``N_color.png``: colour map over the **fixed** range [0, vmax] so video frames do not flicker;
  pixels without a disparity (<= 0) are black;
* with a calibration: ``N_depth.pfm``/``.npy`` (depth in the baseline's unit) and
  ``N_depth16.png``, uint16 ``round(depth * depth_scale)``: the scale (a power of two, in
  ``predict.json``) is the largest that still holds the depth of a 1 px disparity, so a metre
  calibration keeps millimetres and a millimetre one keeps fractions; 0 = no depth or beyond;
* with ``--ply``: ``N.ply``, the valid pixels as coloured 3-D points (binary PLY).

Depth, points and PLY come from :mod:`stereomamba.geometry`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..geometry import disparity_to_depth, disparity_to_points, write_ply

COLORMAPS = {"turbo": cv2.COLORMAP_TURBO, "jet": cv2.COLORMAP_JET, "magma": cv2.COLORMAP_MAGMA,
             "inferno": cv2.COLORMAP_INFERNO, "viridis": cv2.COLORMAP_VIRIDIS, "gray": -1}


@dataclass(frozen=True)
class DepthCalibration:
    """What depth and point clouds need: rectified focal length (px), baseline, principal point."""

    fx: float
    baseline: float
    cx: float | None = None  # None: the image centre
    cy: float | None = None
    doffs: float = 0.0
    fy: float | None = None  # None: fx (square pixels)
    size: tuple[int, int] | None = None  # (W, H) of the images it describes, where the file says
    source: str = ""
    units: str = ""  # the baseline's (and so the depth's) unit, where the file says

    def __post_init__(self) -> None:
        numbers = {"fx": self.fx, "baseline": self.baseline, "doffs": self.doffs, "cx": self.cx, "cy": self.cy,
                   "fy": self.fy}
        bad = [f"{k}={v}" for k, v in numbers.items() if v is not None and not np.isfinite(v)]
        if bad:
            raise ValueError(f"calibration numbers must be finite, got {', '.join(bad)}")
        if not (self.fx > 0 and self.baseline > 0 and (self.fy is None or self.fy > 0)):
            raise ValueError(f"calibration needs fx, fy > 0 and baseline > 0, got fx={self.fx}, fy={self.fy}, "
                             f"baseline={self.baseline}")

    def farthest_depth(self) -> float:
        """Depth at a 1 px disparity (with doffs): the farthest a stereo match can place a point.
        A negative doffs moves it farther (d + doffs < 1); where d + doffs <= 0 there is no depth."""
        denominator = 1.0 + self.doffs
        return self.fx * self.baseline / (denominator if denominator > 0 else 1.0)

    def check_image(self, width: int, height: int, name: str) -> None:
        """Refuse images of another size than the calibration's: focal length and principal point
        would be wrong by that ratio, and so would every depth. Where the file states no size, a
        principal point far outside the image (more than half its size) catches the grossest
        mismatches only (a calibration for images 3x larger or more), not a 2x one."""
        from ..geometry.calibration import CalibrationError, check_image_size

        check_image_size(self.size, width, height, name, self.source)
        for axis, centre, side in (("cx", self.cx, width), ("cy", self.cy, height)):
            if self.size is None and centre is not None and not -0.5 * side <= centre <= 1.5 * side:
                given = f"the calibration {self.source}" if self.source else f"--{axis}"
                raise CalibrationError(f"{name}: {given} puts the principal point at {axis} = "
                                       f"{centre:g}, far outside this {width}x{height} image: it describes images of "
                                       "another size (resize the calibration or the images)")


def colorize_disparity(disp: np.ndarray, vmax: float, vmin: float = 0.0, colormap: str = "turbo") -> np.ndarray:
    """H x W x 3 uint8 **BGR** (ready for cv2) over the fixed range [vmin, vmax]; invalid -> black."""
    if vmax <= vmin:
        raise ValueError(f"--vmax ({vmax}) must be greater than vmin ({vmin})")
    if colormap not in COLORMAPS:
        raise ValueError(f"colour map must be one of {', '.join(COLORMAPS)}, got {colormap!r}")
    disp = np.asarray(disp, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(disp) & (disp > 0)
    levels = np.zeros(disp.shape, dtype=np.uint8)
    levels[valid] = np.rint(np.clip((disp[valid] - vmin) / (vmax - vmin), 0, 1) * 255).astype(np.uint8)
    if COLORMAPS[colormap] < 0:
        bgr = np.repeat(levels[..., None], 3, axis=2)
    else:
        bgr = cv2.applyColorMap(levels, COLORMAPS[colormap])
    bgr[~valid] = 0
    return bgr


def png_scale_for(max_value: float, largest: float = 256.0) -> float:
    """The largest power-of-two PNG scale (at most ``largest``; 256 is KITTI's for disparity) that
    stores ``max_value`` in 16 bits (at least 1/64)."""
    scale = float(largest)
    while max_value * scale > 65535 and scale > 1 / 64:
        scale /= 2
    return scale


def write_png(path: Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.is_dir():
        raise IsADirectoryError(f"{path}: a folder of that name is in the way of the PNG")
    if not cv2.imwrite(str(path), image):
        raise RuntimeError(f"{path}: OpenCV could not write this PNG")


def depth_png(depth: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """uint16 ``round(depth * scale)``; 0 where there is none or it does not fit in 16 bits."""
    if scale <= 0:
        raise ValueError(f"the depth PNG scale must be positive, got {scale}")
    with np.errstate(invalid="ignore", over="ignore"):
        coded = np.rint(np.asarray(depth, dtype=np.float64) * scale)
    coded[(coded <= 0) | (coded > 65535) | ~np.isfinite(coded)] = 0
    return coded.astype(np.uint16)


@dataclass
class OutputOptions:
    out_dir: Path
    save_numpy: bool = False
    png_scale: float = 256.0
    vmax: float = 192.0
    colormap: str = "turbo"
    calib: DepthCalibration | None = None
    ply: bool = False
    depth_scale: float = 1.0  # N_depth16.png stores round(depth * depth_scale)
    depth_range_warned: bool = field(default=False, compare=False)  # once per run, not per frame


def write_frame_outputs(opts: OutputOptions, name: str, disp: np.ndarray, left_rgb: np.ndarray) -> dict[str, Path]:
    """Write every requested file for one frame; returns {kind: path}. What can fail (a
    calibration for other images, a disparity the PNG cannot hold) fails before the first file."""
    from ..data.io import encode_disparity_png, write_pfm

    if opts.ply and opts.calib is None:
        raise ValueError("--ply needs a calibration (--calib FILE or --fx F --baseline B)")
    if opts.calib is not None:
        opts.calib.check_image(disp.shape[1], disp.shape[0], name)
    try:
        disparity_png = encode_disparity_png(disp, opts.png_scale)
    except ValueError as e:
        raise ValueError(f"frame {name!r}: {e} (give a smaller --png-scale)") from None
    out = opts.out_dir
    written: dict[str, Path] = {}
    lossless = out / f"{name}_disp.{'npy' if opts.save_numpy else 'pfm'}"
    _write_float(lossless, disp, write_pfm)
    written["disparity"] = lossless
    written["disparity_png"] = out / f"{name}_disp16.png"
    write_png(written["disparity_png"], disparity_png)
    written["color"] = out / f"{name}_color.png"
    write_png(written["color"], colorize_disparity(disp, opts.vmax, colormap=opts.colormap))
    if opts.calib is not None:
        depth = disparity_to_depth(disp, opts.calib.fx, opts.calib.baseline, opts.calib.doffs)
        written["depth"] = out / f"{name}_depth.{'npy' if opts.save_numpy else 'pfm'}"
        _write_float(written["depth"], depth.astype(np.float32), write_pfm)
        written["depth_png"] = out / f"{name}_depth16.png"
        coded = depth_png(depth, opts.depth_scale)
        write_png(written["depth_png"], coded)
        _warn_depth_beyond_png(opts, name, coded, depth, disp)
    if opts.ply:
        c = opts.calib
        assert c is not None  # checked above
        h, w = disp.shape
        points, _ = disparity_to_points(disp, fx=c.fx, fy=c.fy, cx=(w - 1) / 2 if c.cx is None else c.cx,
                                        cy=(h - 1) / 2 if c.cy is None else c.cy, baseline=c.baseline, doffs=c.doffs)
        written["ply"] = out / f"{name}.ply"
        write_ply(written["ply"], points, left_rgb)  # pixels without a point are left out
    return written


def _warn_depth_beyond_png(opts: OutputOptions, name: str, coded: np.ndarray, depth: np.ndarray,
                           disp: np.ndarray) -> None:
    """The default depth scale stores the depth of every disparity with d + doffs of 1 px or more
    (:meth:`DepthCalibration.farthest_depth`); a scale given larger codes some of those as 0
    ("beyond"), which is said once, with how many."""
    doffs = opts.calib.doffs if opts.calib is not None else 0.0
    with np.errstate(invalid="ignore"):
        beyond = int(((coded == 0) & (depth > 0) & (disp + doffs >= 1)).sum())
    if beyond and not opts.depth_range_warned:
        opts.depth_range_warned = True
        warnings.warn(f"frame {name!r}: {beyond} pixel(s) lie beyond {65535 / opts.depth_scale:g} (65535 / the depth "
                      f"PNG scale {opts.depth_scale:g}) and are 0 in its depth16.png (the float depth file keeps "
                      "them); a smaller --depth-png-scale stores them (said once per run)", stacklevel=3)


def _write_float(path: Path, array: np.ndarray, write_pfm) -> None:  # type: ignore[no-untyped-def]
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".npy":
        np.save(path, np.asarray(array, dtype=np.float32))
    else:
        write_pfm(path, array)


class ColorVideoWriter:
    """Colourised disparity frames into an mp4 (fixed range, so colours mean the same in every frame)."""

    def __init__(self, path: Path, fps: float | None, vmax: float, colormap: str = "turbo") -> None:
        self.path, self.fps, self.vmax, self.colormap = path, fps or 10.0, vmax, colormap
        self._writer: cv2.VideoWriter | None = None
        self._size = (0, 0)

    def add(self, disp: np.ndarray) -> None:
        frame = colorize_disparity(disp, self.vmax, colormap=self.colormap)
        h, w = frame.shape[:2]  # compared unpadded: 375x1242 and 376x1241 are two sizes
        if self._writer is not None and (w, h) != self._size:
            # OpenCV drops frames of another size without a word: the video would be short
            raise ValueError(f"{self.path}: this frame is {w}x{h} but the video is {self._size[0]}x{self._size[1]}; "
                             "a video needs every pair the same size (leave out --save-video)")
        if self._writer is None:
            self._size = (w, h)
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps,
                                           (w + w % 2, h + h % 2))
            if not self._writer.isOpened():
                raise RuntimeError(f"{self.path}: OpenCV cannot write an mp4 video here")
        # the mp4 encoder takes even sizes only and would crop an odd one silently: pad it with
        # the colour of "no disparity" (black) instead, so every pixel of the frame is in the video
        self._writer.write(np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0))))

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None
