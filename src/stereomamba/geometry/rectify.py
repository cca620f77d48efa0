"""Stereo rectification with OpenCV (``stereoRectify`` + ``initUndistortRectifyMap``)."""

from __future__ import annotations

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
