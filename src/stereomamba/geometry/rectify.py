"""Stereo rectification with OpenCV (``stereoRectify`` + ``initUndistortRectifyMap``)."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from .calibration import CalibrationError, StereoCalibration


@dataclass
class Rectification:
    """Maps that turn raw left/right images into rectified ones, and the rectified calibration."""

    calib: StereoCalibration  # rectified: fx, baseline from P1 / P2; keeps K D R T R1 R2 P1 P2 Q
    left_maps: tuple[np.ndarray, np.ndarray]
    right_maps: tuple[np.ndarray, np.ndarray]
    size: tuple[int, int]  # (width, height)

    def rectify_left(self, img: np.ndarray, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
        return cv2.remap(img, *self.left_maps, interpolation, borderMode=cv2.BORDER_CONSTANT)

    def rectify_right(self, img: np.ndarray, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
        return cv2.remap(img, *self.right_maps, interpolation, borderMode=cv2.BORDER_CONSTANT)


def stereo_rectify(raw: StereoCalibration, size: tuple[int, int] | None = None, alpha: float = 0.0,
                   zero_disparity: bool = True) -> Rectification:
    """Rectify the raw camera model ``raw`` (needs K1 D1 K2 D2 R T) for images of ``size`` = (W, H).

    ``alpha`` is OpenCV's free-scaling parameter (0: only valid pixels, 1: all source pixels).
    ``zero_disparity`` aligns the principal points (doffs = 0), as the SCARED toolkit does.
    """
    if not (math.isfinite(alpha) and (alpha == -1 or 0 <= alpha <= 1)):
        raise ValueError(f"stereoRectify alpha must be between 0 and 1 (or -1 for OpenCV's default), got {alpha}")
    m = raw.matrices
    missing = [k for k in ("K1", "D1", "K2", "D2", "R", "T") if k not in m]
    if missing:
        raise CalibrationError(f"{raw.source or 'calibration'}: rectification needs {', '.join(missing)}")
    if size is None:
        if raw.width is None or raw.height is None:
            raise CalibrationError(f"{raw.source or 'calibration'}: image size unknown; pass size=(W, H)")
        size = (raw.width, raw.height)
    flags = cv2.CALIB_ZERO_DISPARITY if zero_disparity else 0
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(m["K1"], m["D1"], m["K2"], m["D2"], size, m["R"], m["T"],
                                                flags=flags, alpha=alpha)
    calib = StereoCalibration.from_rectified(P1, P2, Q, source=raw.source, units=raw.units,
                                             K1=m["K1"], D1=m["D1"], K2=m["K2"], D2=m["D2"], R=m["R"], T=m["T"],
                                             R1=R1, R2=R2)
    calib.width, calib.height = size
    left = cv2.initUndistortRectifyMap(m["K1"], m["D1"], R1, P1, size, cv2.CV_32FC1)
    right = cv2.initUndistortRectifyMap(m["K2"], m["D2"], R2, P2, size, cv2.CV_32FC1)
    return Rectification(calib, left, right, size)


# ---------------------------------------------------------------------------------------------
# from the rectified left view back to the raw (unrectified, distorted) left camera


def _rectification_matrices(calib: StereoCalibration) -> tuple[np.ndarray, ...]:
    m = calib.matrices
    missing = [k for k in ("K1", "D1", "R1", "P1") if k not in m]
    if missing:
        raise CalibrationError(f"{calib.source or 'calibration'}: mapping back to the raw left camera needs "
                               f"{', '.join(missing)} (a stereo_calib.json written by scared-prepare has them)")
    return (np.asarray(m["K1"], np.float64).reshape(3, 3), np.asarray(m["D1"], np.float64).ravel(),
            np.asarray(m["R1"], np.float64).reshape(3, 3), np.asarray(m["P1"], np.float64).reshape(3, 4))


def raw_to_rectified_pixels(calib: StereoCalibration, size: tuple[int, int]) -> np.ndarray:
    """H×W×2 rectified-left pixel coordinates (x, y) of every raw left pixel of ``size`` = (W, H).

    The raw pixel's ray is undistorted (iteratively, to 1e-12: OpenCV's default five iterations
    leave errors of a tenth of a pixel under strong endoscope distortion) and rotated by R1.
    """
    return _rectified_grid(calib, size).copy()


def _rectified_grid(calib: StereoCalibration, size: tuple[int, int]) -> np.ndarray:
    """:func:`raw_to_rectified_pixels`, shared and read-only: a SCARED keyframe's hundreds of
    frames share one calibration, so its grid is undistorted once."""
    matrices = _rectification_matrices(calib)
    return _raw_to_rectified_cached(tuple(m.tobytes() for m in matrices), (int(size[0]), int(size[1])))


@functools.lru_cache(maxsize=8)
def _raw_to_rectified_cached(matrix_bytes: tuple[bytes, ...], size: tuple[int, int]) -> np.ndarray:
    K1, D1, R1, P1 = (np.frombuffer(b, np.float64) for b in matrix_bytes)
    K1, R1, P1 = K1.reshape(3, 3), R1.reshape(3, 3), P1.reshape(3, 4)
    width, height = size
    grid = np.stack(np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64)), -1)
    points = grid.reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4
        rect = cv2.undistortPointsIter(points, K1, D1, R1, P1[:, :3], criteria)
    else:  # OpenCV 5 takes the criteria in undistortPoints
        rect = cv2.undistortPoints(points, K1, D1, R=R1, P=P1[:, :3], criteria=criteria)
    rect = rect.reshape(height, width, 2)
    rect.setflags(write=False)
    return rect


def depth_in_raw_left_frame(disparity: np.ndarray, calib: StereoCalibration, size: tuple[int, int]
                            ) -> tuple[np.ndarray, np.ndarray]:
    """(depth, inside) on the raw left image of ``size`` = (W, H) from a rectified left disparity.

    Each raw pixel looks up the disparity where its ray meets the rectified image (bilinear, and
    a hole where that would blend in one; the nearest border pixel where the ray leaves it:
    ``inside`` is False there), triangulates the point in the rectified frame (depth = fx * B /
    (d + doffs)) and rotates it back by R1ᵀ; the depth is that point's z in the raw camera frame,
    in the calibration's units. Rectification
    only rotates the left camera, so the point lies on the raw pixel's own ray. Depth is 0 where
    the disparity there is not positive.
    """
    disp = np.asarray(disparity, dtype=np.float32)
    if disp.ndim != 2:
        raise ValueError(f"disparity must be H×W, got shape {disp.shape}")
    _, _, R1, P1 = _rectification_matrices(calib)
    rect = _rectified_grid(calib, size).astype(np.float32)
    xr, yr = rect[..., 0], rect[..., 1]
    h, w = disp.shape
    inside = (xr >= 0) & (xr <= w - 1) & (yr >= 0) & (yr <= h - 1)
    from .projection import disparity_to_depth, interpolate_disparity

    d = interpolate_disparity(disp, lambda m: cv2.remap(m, xr, yr, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE))

    z_rect = disparity_to_depth(d, calib.fx, calib.baseline, calib.doffs, dtype=np.float64)
    fx, fy, cx, cy = P1[0, 0], P1[1, 1], P1[0, 2], P1[1, 2]
    ray = np.stack([(xr.astype(np.float64) - cx) / fx, (yr.astype(np.float64) - cy) / fy,
                    np.ones(xr.shape)], -1)
    # z of R1ᵀ X_rect: the third column of R1 dotted with X_rect
    depth = z_rect * (ray @ R1[:, 2])
    return depth, inside
