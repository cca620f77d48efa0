"""Calibration files -> :class:`~stereomamba.inference.outputs.DepthCalibration` for depth output.

Parsing belongs to :mod:`stereomamba.geometry` (stereo_calib.json, Middlebury calib.txt, OpenCV
YAML, StereoMIS ini); this only adapts its result to the few numbers depth needs.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .outputs import DepthCalibration


def from_stereo_calibration(calib: Any) -> DepthCalibration:
    """Adapt a geometry ``StereoCalibration`` (or any object / dict with fx, baseline, ...)."""
    from ..geometry.calibration import calibration_field, depth_units, is_unrectified

    def get(key: str, default: Any = None) -> Any:
        return calibration_field(calib, key, default)

    fx, baseline = get("fx"), get("baseline")
    if fx is None or baseline is None:
        raise ValueError(f"calibration {type(calib).__name__} has no fx/baseline")
    if is_unrectified(calib):
        raise ValueError(f"calibration {get('source') or ''} is of an unrectified rig (K1 D1 K2 D2 R T, no P1/P2): "
                         "depth needs the rectified pair's calibration, and the images must be rectified too. "
                         "Rectify first (stereomamba data scared-prepare / stereomis-prepare write rectified frames "
                         "and their stereo_calib.json), then give that file, or --fx and --baseline of the "
                         "rectified pair")
    width, height = get("width"), get("height")
    return DepthCalibration(float(fx), abs(float(baseline)), get("cx"), get("cy"), float(get("doffs", 0.0) or 0.0),
                            get("fy"), (int(width), int(height)) if width and height else None,
                            str(get("source") or ""), depth_units(calib))


def load_depth_calibration(path: str | Path) -> DepthCalibration:
    """stereo_calib.json / OpenCV YAML / Middlebury calib.txt / StereoMIS .ini (by suffix)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--calib {path}: no such file")
    from ..geometry import StereoCalibration

    return from_stereo_calibration(StereoCalibration.load(path))
