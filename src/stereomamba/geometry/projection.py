"""Disparity to depth and 3-D points, and a binary PLY writer."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .calibration import StereoCalibration


def interpolate_disparity(disp: np.ndarray, interpolate: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """``interpolate`` (a float32 H×W -> H'×W' resampling such as a bilinear resize or remap)
    applied to a disparity map with holes (not positive or not finite): an output pixel that would
    blend in a hole is a hole (0), since blending invents disparities between 0 and the valid ones."""
    valid = np.isfinite(disp) & (disp > 0)
    values = interpolate(np.where(valid, disp, 0).astype(np.float32))
    if valid.all():
        return values
    coverage = interpolate(valid.astype(np.float32))
    return np.where(coverage > 1 - 1e-6, values, 0.0).astype(np.float32)


def _check_pinhole(who: str, **values: float) -> None:
    """Focal lengths and baseline positive, every value finite (a NaN passes ``<= 0`` tests)."""
    for key, value in values.items():
        if not np.isfinite(value) or (key in ("fx", "fy", "baseline") and value <= 0):
            kind = "positive" if key in ("fx", "fy", "baseline") else "finite"
            raise ValueError(f"{who}: {key} must be {kind}, got {value}")


def reprojection_matrix(fx: float, fy: float, cx: float, cy: float, baseline: float, doffs: float = 0.0) -> np.ndarray:
    """OpenCV's 4×4 Q of a rectified pair: ``[x y d 1] -> [X Y Z W]`` with Z = fx·B / (d + doffs),
    X = (x − cx)·Z / fx and Y = (y − cy)·Z / fy (pixel centres at whole coordinates)."""
    _check_pinhole("reprojection_matrix", fx=fx, fy=fy, cx=cx, cy=cy, baseline=baseline, doffs=doffs)
    aspect = fx / fy
    return np.array([[1, 0, 0, -cx], [0, aspect, 0, -cy * aspect], [0, 0, 0, fx],
                     [0, 0, 1.0 / baseline, doffs / baseline]], dtype=np.float64)


def disparity_to_depth(disp: np.ndarray, fx: float, baseline: float, doffs: float = 0.0,
                       dtype: type = np.float32) -> np.ndarray:
    """``depth = fx * baseline / (disp + doffs)``; 0 where the disparity is invalid (<= 0, non-finite).

    A disparity <= 0 is this package's "no match" code everywhere, so it has no depth even where
    ``disp + doffs`` would be positive (a pair rectified without zero-disparity alignment, whose
    true disparities can be negative, must first be shifted by its doffs).

    Units: those of ``baseline`` (mm for SCARED and Middlebury). The metrics ask for ``np.float64`` so
    that a depth MAE is not rounded; outputs written to disk stay float32.
    """
    d = np.asarray(disp, dtype=np.float64)
    _check_pinhole("disparity_to_depth", fx=fx, baseline=baseline, doffs=doffs)
    denom = d + doffs
    ok = np.isfinite(d) & (d > 0) & (denom > 0)
    depth = np.zeros(d.shape, dtype=np.float64)
    depth[ok] = fx * baseline / denom[ok]
    return depth.astype(dtype, copy=False)


def disparity_to_points(disp: np.ndarray, calib: StereoCalibration | None = None, *, Q: np.ndarray | None = None,
                        fx: float | None = None, fy: float | None = None, cx: float | None = None,
                        cy: float | None = None, baseline: float | None = None, doffs: float = 0.0
                        ) -> tuple[np.ndarray, np.ndarray]:
    """3-D points (H×W×3, left rectified camera frame) and the mask of pixels that have one.

    Geometry from ``Q`` (OpenCV's 4×4 reprojection matrix), else from ``calib``, else from the
    pinhole parameters. Pixels with invalid disparity get NaN points and ``False`` in the mask.
    """
    d = np.asarray(disp, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"disparity_to_points: expected an H×W disparity, got shape {d.shape}")
    if Q is None:
        if calib is not None:
            Q = calib.Q
        else:
            if None in (fx, cx, cy, baseline):
                raise ValueError("disparity_to_points: pass Q, a StereoCalibration, or fx, cx, cy and baseline")
            assert fx is not None and cx is not None and cy is not None and baseline is not None
            Q = reprojection_matrix(fx, fx if fy is None else fy, cx, cy, baseline, doffs)
    Q = np.asarray(Q, dtype=np.float64)
    if Q.shape != (4, 4):
        raise ValueError(f"disparity_to_points: Q must be 4×4, got {Q.shape}")
    h, w = d.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    homog = np.stack([xs, ys, d, np.ones_like(d)], axis=-1) @ Q.T
    with np.errstate(divide="ignore", invalid="ignore"):
        points = homog[..., :3] / homog[..., 3:4]
    valid = np.isfinite(d) & (d > 0) & (homog[..., 3] > 0) & np.isfinite(points).all(-1)
    points[~valid] = np.nan
    return points.astype(np.float32), valid


def write_ply(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None) -> int:
    """Write a binary little-endian PLY of the finite points (N×3 or H×W×3); returns the count.

    ``colors`` (same leading shape, 3 channels) may be uint8, uint16 or float in [0, 1].
    """
    raw_points = np.asarray(points)
    if raw_points.ndim < 2 or raw_points.shape[-1] != 3:
        raise ValueError(f"write_ply({path}): points must be N×3 or H×W×3, got shape {raw_points.shape}")
    pts = raw_points.astype(np.float32).reshape(-1, 3)
    keep = np.isfinite(pts).all(axis=1)
    pts = pts[keep]
    cols = None
    if colors is not None:
        c = np.asarray(colors)
        if c.shape[:-1] != raw_points.shape[:-1] or c.shape[-1] != 3:
            raise ValueError(f"write_ply({path}): colours must be RGB of the points' shape {raw_points.shape}, "
                             f"got {c.shape}")
        cols = _colours_uint8(c.reshape(-1, 3), path)[keep]
    props = "property float x\nproperty float y\nproperty float z\n"
    dtype = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if cols is not None:
        props += "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        dtype += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    rec = np.empty(pts.shape[0], dtype=dtype)
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if cols is not None:
        rec["red"], rec["green"], rec["blue"] = cols[:, 0], cols[:, 1], cols[:, 2]
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {pts.shape[0]}\n{props}end_header\n"
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_bytes(header.encode("ascii") + rec.tobytes())
    return int(pts.shape[0])


def _colours_uint8(c: np.ndarray, path: str | Path) -> np.ndarray:
    """8-bit colours from uint8, uint16 (/257) or float in [0, 1]; anything else is ambiguous."""
    if c.dtype == np.uint8:
        return c
    if c.dtype == np.uint16:
        return np.rint(c / 257.0).astype(np.uint8)
    if not np.issubdtype(c.dtype, np.floating):
        raise ValueError(f"write_ply({path}): colours of dtype {c.dtype} are ambiguous; give uint8, uint16 or "
                         "float in [0, 1]")
    finite = c[np.isfinite(c)]
    if finite.size and (finite.min() < -1e-6 or finite.max() > 1 + 1e-6):
        raise ValueError(f"write_ply({path}): float colours must be in [0, 1], got {finite.min():.4g}.."
                         f"{finite.max():.4g} (divide 8-bit values by 255)")
    return np.clip(np.rint(np.nan_to_num(c.astype(np.float64)) * 255), 0, 255).astype(np.uint8)


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read back a binary little-endian PLY written by :func:`write_ply` (points, colours)."""
    raw = Path(path).read_bytes()
    end = raw.find(b"end_header\n")
    if not raw.startswith(b"ply\n") or end < 0:
        raise ValueError(f"{path}: not a PLY file")
    header = raw[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise ValueError(f"{path}: only binary little-endian PLY is supported")
    count = next(int(line.split()[2]) for line in header if line.startswith("element vertex"))
    has_colour = any("red" in line for line in header)
    dtype = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")] + ([("r", "u1"), ("g", "u1"), ("b", "u1")] if has_colour else [])
    rec = np.frombuffer(raw[end + len(b"end_header\n"):], dtype=dtype, count=count)
    pts = np.stack([rec["x"], rec["y"], rec["z"]], axis=1)
    cols = np.stack([rec["r"], rec["g"], rec["b"]], axis=1) if has_colour else None
    return pts, cols
