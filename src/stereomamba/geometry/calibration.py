"""Stereo calibration: one typed record and loaders for the formats our datasets use.

``StereoCalibration`` describes a *rectified* pair by ``fx, fy, cx, cy, baseline, doffs`` (so
that ``depth = fx * baseline / (disparity + doffs)``, in the file's length unit) and keeps the
raw camera model (``K1 D1 K2 D2 R T``) and the rectification (``R1 R2 P1 P2 Q``) where known.
Loaders: OpenCV-JSON ``stereo_calib.json`` (each matrix ``{"type_id", "rows", "cols", "dt",
"data"}``), OpenCV YAML (``cv2.FileStorage``), Middlebury / ETH3D ``calib.txt`` and StereoMIS
``StereoCalibration.ini``. Every error names the file.
"""

from __future__ import annotations

import configparser
import json
import re
import warnings
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from ..config import yaml_error_text

MATRIX_KEYS = ("K1", "D1", "K2", "D2", "R", "T", "R1", "R2", "P1", "P2", "Q")


class CalibrationError(ValueError):
    """A calibration file that is missing keys, malformed or inconsistent."""


@dataclass
class StereoCalibration:
    fx: float
    fy: float
    cx: float
    cy: float
    baseline: float  # positive distance between the optical centres, in ``units``
    doffs: float = 0.0  # cx_right - cx_left of the rectified cameras (Middlebury convention)
    width: int | None = None
    height: int | None = None
    units: str = "mm"
    source: str = ""
    matrices: dict[str, np.ndarray] = field(default_factory=dict)

    # -----------------------------------------------------------------------------------------
    def depth(self, disparity: np.ndarray) -> np.ndarray:
        from .projection import disparity_to_depth

        return disparity_to_depth(disparity, self.fx, self.baseline, self.doffs)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (matrices as nested lists)."""
        # unknown sizes are left out rather than None, so that torch's default collate accepts it
        out: dict[str, Any] = {f.name: getattr(self, f.name) for f in fields(self)
                               if f.name != "matrices" and getattr(self, f.name) is not None}
        out["matrices"] = {k: np.asarray(v).tolist() for k, v in self.matrices.items()}
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> StereoCalibration:
        mats = {k: np.asarray(v, dtype=np.float64) for k, v in data.get("matrices", {}).items()}
        return cls(**{k: v for k, v in data.items() if k != "matrices"}, matrices=mats)

    @property
    def Q(self) -> np.ndarray:
        """The 4×4 reprojection matrix (from the file, or built from the pinhole parameters)."""
        if "Q" in self.matrices:
            return self.matrices["Q"]
        from .projection import reprojection_matrix

        return reprojection_matrix(self.fx, self.fy, self.cx, self.cy, self.baseline, self.doffs)

    def scaled(self, factor: float) -> StereoCalibration:
        """The calibration of rectified images resized by ``factor`` with cv2.resize's pixel-centre
        convention (disparities scale alike). Its matrices are left out: they describe the
        original size."""
        if not (isinstance(factor, (int, float, np.number)) and np.isfinite(factor) and factor > 0):
            raise CalibrationError(f"{self.source or 'calibration'}: scale factor must be a positive number, got {factor!r}")
        if is_unrectified(self):
            # its K1 D1 K2 D2 R T would be dropped, and the raw rig would pass for a rectified one
            raise CalibrationError(f"{self.source or 'calibration'}: a raw rig's calibration (K1 D1 K2 D2 R T) cannot be "
                                   "scaled; rectify first and scale the rectified calibration")
        return replace(self, fx=self.fx * factor, fy=self.fy * factor, cx=(self.cx + 0.5) * factor - 0.5,
                       cy=(self.cy + 0.5) * factor - 0.5, doffs=self.doffs * factor,
                       width=None if self.width is None else round(self.width * factor),
                       height=None if self.height is None else round(self.height * factor), matrices={}).validated()

    # -----------------------------------------------------------------------------------------
    @classmethod
    def from_rectified(cls, P1: np.ndarray, P2: np.ndarray, Q: np.ndarray | None = None, source: str = "",
                       units: str = "mm", **matrices: np.ndarray) -> StereoCalibration:
        P1, P2 = np.asarray(P1, np.float64).reshape(3, 4), np.asarray(P2, np.float64).reshape(3, 4)
        fx = P1[0, 0]
        if fx <= 0:
            raise CalibrationError(f"{source}: P1[0,0] (fx) must be positive, got {fx}")
        # P[0,3] = -fx * Tx for a camera at +Tx (KITTI's left P is not at the origin either)
        baseline = (P1[0, 3] - P2[0, 3]) / P2[0, 0]
        if baseline == 0:
            raise CalibrationError(f"{source}: P2 has no horizontal baseline (P2[0,3] = 0)")
        if baseline < 0:
            # every disparity of such a pair is negative: depth and point clouds would come out empty
            raise CalibrationError(f"{source}: the right camera lies left of the left one (P2[0,3] = {P2[0, 3]:g} > "
                                   f"P1[0,3] = {P1[0, 3]:g}): the views are swapped, or T is given the other way "
                                   "round; swap left and right (or negate T) before using it")
        _check_same_rectified_camera(P1, P2, source)
        mats = {"P1": P1, "P2": P2, **{k: np.asarray(v, np.float64) for k, v in matrices.items()}}
        # validated: a NaN fx or baseline passes every comparison above
        calib = cls(fx=float(fx), fy=float(P1[1, 1]), cx=float(P1[0, 2]), cy=float(P1[1, 2]),
                    baseline=float(baseline), doffs=float(P2[0, 2] - P1[0, 2]), units=units, source=source,
                    matrices=mats).validated()
        if Q is not None:
            Q = np.asarray(Q, np.float64).reshape(4, 4)
            _check_q_agrees(Q, calib)  # depth maps use P1/P2, point clouds Q: they must say the same
            calib.matrices["Q"] = Q
        return calib

    @classmethod
    def load(cls, path: str | Path) -> StereoCalibration:
        """Pick the loader by name/suffix: ``.json``, ``.yaml``/``.yml``/``.xml``, ``calib.txt``, ``.ini``."""
        p = Path(path)
        if p.is_dir():
            raise IsADirectoryError(f"{p}: is a folder, expected a calibration file")
        if not p.is_file():
            raise FileNotFoundError(f"{p}: no such calibration file")
        suffix = p.suffix.lower()
        loaders = {".json": load_opencv_json, ".yaml": load_opencv_yaml, ".yml": load_opencv_yaml,
                   ".xml": load_opencv_yaml, ".txt": load_middlebury_calib, ".ini": load_stereomis_ini}
        if suffix not in loaders:
            raise CalibrationError(f"{p}: unknown calibration format '{suffix}' (expected .json, .yaml, calib.txt or .ini)")
        if suffix == ".txt" and _looks_like_kitti(p):
            return load_kitti_calib(p).validated()
        return loaders[suffix](p).validated()

    def validated(self) -> StereoCalibration:
        """Raise unless the pinhole numbers and all matrices are finite, focal and baseline positive."""
        where = self.source or "calibration"
        numbers = {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "baseline": self.baseline,
                   "doffs": self.doffs}
        bad = [k for k, v in numbers.items() if not np.isfinite(v)]
        bad += [k for k, v in self.matrices.items() if not np.isfinite(np.asarray(v, dtype=np.float64)).all()]
        if bad:
            raise CalibrationError(f"{where}: non-finite values in {', '.join(bad)}")
        for key in ("fx", "fy", "baseline"):
            if numbers[key] <= 0:
                raise CalibrationError(f"{where}: {key} must be positive, got {numbers[key]}")
        for key in ("K1", "K2", "P1", "P2"):  # each camera's own focal lengths, where given
            if key in self.matrices:
                m = np.asarray(self.matrices[key], dtype=np.float64)
                if m.ndim == 2 and m.shape[0] >= 2 and m.shape[1] >= 2 and not (m[0, 0] > 0 and m[1, 1] > 0):
                    raise CalibrationError(f"{where}: {key} must have positive focal lengths, got "
                                           f"{m[0, 0]:g}, {m[1, 1]:g}")
        from ..data.io import MAX_SIDE

        for key in ("width", "height"):
            value = getattr(self, key)
            if value is not None and not (isinstance(value, (int, np.integer)) and not isinstance(value, bool)
                                          and 0 < value <= MAX_SIDE):
                raise CalibrationError(f"{where}: {key} must be a whole number of pixels from 1 to {MAX_SIDE}, "
                                       f"got {value!r}")
        return self


def _check_same_rectified_camera(P1: np.ndarray, P2: np.ndarray, source: str) -> None:
    """Rectified views share fx, fy, cy and the image plane; only cx (doffs) and the baseline
    column may differ. Anything else is not a rectified pair, or a matrix was edited."""
    scale = max(abs(P1[0, 0]), 1.0)
    same = [(0, 0), (0, 1), (1, 0), (1, 1), (1, 2), (2, 0), (2, 1), (2, 2)]
    off = [f"P2[{i},{j}] = {P2[i, j]:g} vs P1[{i},{j}] = {P1[i, j]:g}" for i, j in same
           if abs(P2[i, j] - P1[i, j]) > 1e-4 * (scale if i < 2 else 1.0)]
    if not off and (abs(P1[2, :3] - (0, 0, 1)).max() > 1e-6):
        off = [f"P1's last row is {P1[2].tolist()}, not [0, 0, 1, *]"]
    if off:
        raise CalibrationError(f"{source}: P1 and P2 are not the two views of one rectified rig ({'; '.join(off)})")


def _check_q_agrees(Q: np.ndarray, calib: StereoCalibration) -> None:
    """Refuse a Q whose 3-D points (X, Y and depth) differ from those of the pinhole numbers taken
    from P1/P2 (a Q rescaled to other units, or from another rectification)."""
    where = calib.source or "calibration"
    if not np.isfinite(Q).all():
        raise CalibrationError(f"{where}: Q has non-finite values")
    d = max(1.0, 0.1 * calib.fx - calib.doffs)  # a disparity of a near point (d + doffs = fx / 10)
    probe = np.array([[calib.cx - 100, calib.cy - 100, d, 1], [calib.cx + 100, calib.cy + 100, 10 * d, 1]],
                     dtype=np.float64)
    got, want = probe @ Q.T, probe @ calib.Q.T  # calib has no Q yet: its Q is the pinhole one
    if np.any(np.abs(got[:, 3]) < 1e-12):
        raise CalibrationError(f"{where}: Q maps disparities to points at infinity (its last row is {Q[3].tolist()})")
    got_xyz, want_xyz = got[:, :3] / got[:, 3:], want[:, :3] / want[:, 3:]
    # depth to 5e-3, plus what writing P2 and Q with 4 decimals costs: Q's 1/B rounded is ~5e-5·B
    # relative, magnified by d / (d + doffs); X and Y as the pixels they project to, to half a
    # pixel (cx, cy moved by more show there). A Q in other units is off by 10x or more.
    z = np.abs(want_xyz[:, 2])
    rounding = 6e-5 * calib.baseline * max(1.0, float(np.max(probe[:, 2] / np.abs(probe[:, 2] + calib.doffs))))
    off_px = np.abs(got_xyz[:, :2] / got_xyz[:, 2:] - want_xyz[:, :2] / want_xyz[:, 2:]) * [calib.fx, calib.fy]
    if np.abs(got_xyz[:, 2] - want_xyz[:, 2]).max() > (5e-3 + rounding) * z.max() or off_px.max() > 0.5:
        raise CalibrationError(f"{where}: Q disagrees with P1/P2: at disparity {d:g} it gives the point "
                               f"{np.round(got_xyz[0], 3).tolist()}, P1/P2 give {np.round(want_xyz[0], 3).tolist()} (fx "
                               f"{calib.fx:g}, fy {calib.fy:g}, baseline {calib.baseline:g}, doffs {calib.doffs:g}); "
                               "fix or drop Q")


def check_image_size(size: tuple[int, int] | None, width: int, height: int, where: str, source: str = "") -> None:
    """Refuse images of another size than a calibration's ``size`` (W, H; None: unknown): focal
    length and principal point would be off by the ratio, and so would every depth."""
    if size is not None and (int(size[0]), int(size[1])) != (width, height):
        raise CalibrationError(f"{where}: the image is {width}x{height} but the calibration{' ' + source if source else ''} describes "
                               f"{size[0]}x{size[1]} images (width x height; resize the calibration or the images)")


def calibration_field(calib: Any, key: str, default: Any = None) -> Any:
    """A field of a calibration given as a :class:`StereoCalibration` or as its ``to_dict()``
    (what a dataset sample carries after collation)."""
    return calib.get(key, default) if isinstance(calib, dict) else getattr(calib, key, default)


def is_unrectified(calib: Any) -> bool:
    """True for a calibration of the raw rig (K1 D1 K2 D2 R T without P1/P2): its fx is the raw
    left camera's and its baseline |T|, which give no depth for a rectified pair's disparity."""
    matrices = calibration_field(calib, "matrices") or {}
    return {"R", "T"} <= set(matrices) and "P1" not in matrices


def depth_units(calib: Any) -> str:
    """The unit depth from ``calib`` comes in, where its format defines one ('' otherwise).

    Only KITTI's calibration (m) and Middlebury / ETH3D calib.txt (mm) state their unit; an
    OpenCV JSON / YAML or StereoMIS ini baseline is in whatever it was measured in.
    """
    source = str(calibration_field(calib, "source") or "")
    return str(calibration_field(calib, "units") or "") if source.lower().endswith(".txt") else ""


# ---------------------------------------------------------------------------------------------
# OpenCV JSON / YAML


def _matrix_from_json(node: Any, key: str, path: Path) -> np.ndarray:
    if isinstance(node, list):
        try:
            return np.asarray(node, dtype=np.float64)
        except (TypeError, ValueError, OverflowError, RecursionError) as e:  # a 400-digit number, deep nesting
            raise CalibrationError(f"{path}: matrix '{key}' is malformed ({type(e).__name__}: {str(e)[:100]})") from None
    if not isinstance(node, dict) or not {"rows", "cols", "data"} <= set(node):
        raise CalibrationError(f"{path}: '{key}' is not an OpenCV matrix "
                               "({'type_id', 'rows', 'cols', 'dt', 'data'})")
    try:
        rows, cols = _whole_number(node["rows"]), _whole_number(node["cols"])
        data = np.asarray(node["data"], dtype=np.float64)
    except (TypeError, ValueError, OverflowError, RecursionError) as e:
        raise CalibrationError(f"{path}: matrix '{key}' is malformed ({type(e).__name__}: {str(e)[:100]})") from None
    if rows < 1 or cols < 1 or data.ndim != 1 or data.size != rows * cols:
        shape = f"{data.size} values" if data.ndim == 1 else f"data nested as {'×'.join(map(str, data.shape))}"
        raise CalibrationError(f"{path}: matrix '{key}' declares {rows}×{cols} but has {shape} (expected a flat list "
                               f"of {rows * cols})")
    return data.reshape(rows, cols)


def _whole_number(value: Any) -> int:
    """A count as a file states it: an integer (not a bool, not 2.5, not 1e400)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not float(value).is_integer():
        raise ValueError(f"{value!r} is not a whole number")
    return int(value)


def matrices_to_opencv_json(matrices: dict[str, np.ndarray]) -> dict[str, Any]:
    return {k: {"type_id": "opencv-matrix", "rows": int(np.asarray(v).shape[0]),
                "cols": int(np.asarray(v).reshape(np.asarray(v).shape[0], -1).shape[1]), "dt": "d",
                "data": [float(x) for x in np.asarray(v, np.float64).ravel()]} for k, v in matrices.items()}


def save_opencv_json(path: str | Path, calib: StereoCalibration) -> None:
    """Write ``stereo_calib.json`` in the OpenCV-JSON layout: the known matrices (P1/P2 built from
    the pinhole numbers where a rectified calibration has none, e.g. Middlebury's) and the image
    size as plain ``width``/``height``, so that it loads back to the same calibration."""
    mats = {k: v for k, v in calib.matrices.items() if k in MATRIX_KEYS}
    raw = all(k in mats for k in ("K1", "D1", "K2", "D2", "R", "T"))
    if not raw and not ("P1" in mats and "P2" in mats):
        P1 = np.array([[calib.fx, 0, calib.cx, 0], [0, calib.fy, calib.cy, 0], [0, 0, 1, 0]], dtype=np.float64)
        P2 = P1.copy()
        P2[0, 2] += calib.doffs
        P2[0, 3] = -calib.fx * calib.baseline
        mats.update(P1=P1, P2=P2)
    data: dict[str, Any] = matrices_to_opencv_json(mats)
    if calib.width is not None and calib.height is not None:
        data.update(width=int(calib.width), height=int(calib.height))
    Path(path).write_text(json.dumps(data, indent=2))


def load_opencv_json(path: str | Path) -> StereoCalibration:
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8-sig"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as e:  # ValueError: JSON errors, huge ints
        raise CalibrationError(f"{p}: not valid JSON ({type(e).__name__}: {str(e)[:200]})") from None
    if not isinstance(data, dict):
        raise CalibrationError(f"{p}: expected a JSON object of OpenCV matrices")
    mats = {k: _matrix_from_json(data[k], k, p) for k in MATRIX_KEYS if k in data}
    return _with_image_size(_from_matrices(mats, p), data, p).validated()


def _with_image_size(calib: StereoCalibration, data: dict[str, Any], path: Path) -> StereoCalibration:
    """``width``/``height`` (what we write) or an ``image_size`` / ``imageSize`` [W, H] entry."""
    size: Any = None
    if "width" in data or "height" in data:
        size = [data.get("width"), data.get("height")]
    else:
        for key in ("image_size", "imageSize"):
            if key in data:
                node = data[key]
                size = _matrix_from_json(node, key, path).ravel().tolist() if isinstance(node, dict) else node
                break
    if size is None:
        return calib
    if not isinstance(size, (list, tuple)) or len(size) != 2:
        raise CalibrationError(f"{path}: the image size must be two numbers (width, height), got {size!r}")
    try:
        width, height = (_whole_number(v) for v in size)
    except (TypeError, ValueError, OverflowError):
        raise CalibrationError(f"{path}: the image size must be two whole numbers (width, height), got {size!r}") from None
    from ..data.io import MAX_SIDE

    if not (0 < width <= MAX_SIDE and 0 < height <= MAX_SIDE):
        raise CalibrationError(f"{path}: implausible image size {width}x{height}")
    calib.width, calib.height = width, height
    return calib


def load_opencv_yaml(path: str | Path) -> StereoCalibration:
    """OpenCV YAML (``!!opencv-matrix`` nodes) parsed in Python; ``.xml`` through ``cv2.FileStorage``.

    YAML is not handed to OpenCV because some corrupt files abort the process inside FileStorage.
    """
    p = Path(path)
    raw = p.read_bytes()
    if not raw.strip():
        raise CalibrationError(f"{p}: empty calibration file")
    if p.suffix.lower() == ".xml":
        try:
            mats, data = _read_filestorage(p)
        except (cv2.error, SystemError) as e:  # OpenCV raises both on malformed files
            cause = e.__cause__ or e.__context__ or e  # SystemError wraps the cv2.error that says why
            lines = str(cause).strip().splitlines()
            reason = lines[-1] if lines and "returned a result with an exception set" not in lines[-1] else (
                "truncated, or not OpenCV XML")
            raise CalibrationError(f"{p}: not readable by OpenCV FileStorage ({reason})") from None
    else:
        mats, data = _read_opencv_yaml(raw, p)
    return _with_image_size(_from_matrices(mats, p), data, p).validated()


class _OpenCVYamlLoader(yaml.SafeLoader):
    """SafeLoader that understands OpenCV's ``!!opencv-matrix`` tag and refuses aliases: OpenCV
    never writes them, and a few lines of nested aliases expand to gigabytes."""

    def compose_node(self, parent, index):  # type: ignore[no-untyped-def]
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            raise yaml.composer.ComposerError(None, None, f"an alias (*{event.anchor}), which OpenCV never writes",
                                              event.start_mark)
        return super().compose_node(parent, index)


def _construct_matrix(loader: yaml.SafeLoader, node: yaml.Node) -> dict[str, Any]:
    if not isinstance(node, yaml.MappingNode):
        raise yaml.constructor.ConstructorError(None, None, "!!opencv-matrix must be a mapping", node.start_mark)
    return loader.construct_mapping(node, deep=True)


_OpenCVYamlLoader.add_constructor("tag:yaml.org,2002:opencv-matrix", _construct_matrix)
_ALIASES = {"K1": ("K1", "M1"), "K2": ("K2", "M2")}  # SCARED releases name the intrinsics either way


def _read_opencv_yaml(raw: bytes, p: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    try:
        text = raw.decode("utf-8-sig")
        # OpenCV writes a "%YAML:1.0" / "%YAML 1.2" directive that PyYAML does not accept; the
        # line is blanked rather than removed so that error line numbers stay the file's
        lines = ["" if line.startswith("%YAML") else line for line in text.splitlines()]
        data = yaml.load("\n".join(lines), Loader=_OpenCVYamlLoader)  # a SafeLoader subclass
    except (UnicodeDecodeError, yaml.YAMLError, RecursionError, ValueError, OverflowError) as e:
        raise CalibrationError(f"{p}: not valid OpenCV YAML ({yaml_error_text(e)})") from None
    if not isinstance(data, dict):
        raise CalibrationError(f"{p}: expected a mapping of OpenCV matrices")
    mats = {}
    for key in MATRIX_KEYS:
        for name in _ALIASES.get(key, (key,)):
            if name in data:
                mats[key] = _matrix_from_json(data[name], name, p)
                break
    return mats, data


def _read_filestorage(p: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The matrices of an OpenCV XML file, and its image size entries as plain values."""
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    try:
        if not fs.isOpened():
            raise CalibrationError(f"{p}: not readable by OpenCV FileStorage")
        data: dict[str, Any] = {}
        for name in ("width", "height", "image_size", "imageSize"):
            node = fs.getNode(name)
            if node.isSeq():
                data[name] = [node.at(i).real() for i in range(node.size())]
            elif node.isInt() or node.isReal():
                data[name] = node.real()
            elif not node.empty():  # a matrix node (or something else that is no size)
                m = node.mat()
                data[name] = m.ravel().tolist() if m is not None else node.string()
        mats: dict[str, np.ndarray] = {}
        for key in MATRIX_KEYS:
            for name in _ALIASES.get(key, (key,)):
                node = fs.getNode(name)
                if not node.empty():
                    m = node.mat()
                    if m is None or not np.isfinite(m).all():
                        raise CalibrationError(f"{p}: '{name}' is not a finite matrix")
                    mats[key] = np.asarray(m, dtype=np.float64)
                    break
        return mats, data
    finally:
        fs.release()


_SHAPES = {"K1": (3, 3), "K2": (3, 3), "R": (3, 3), "R1": (3, 3), "R2": (3, 3), "P1": (3, 4), "P2": (3, 4),
           "Q": (4, 4)}
_DISTORTION_TERMS = (4, 5, 8, 12, 14)  # what OpenCV's camera models take


def _check_matrix_shapes(mats: dict[str, np.ndarray], path: Path) -> None:
    if "R" in mats and mats["R"].size == 3 and np.isfinite(mats["R"]).all():
        # R as a rotation vector, which OpenCV's stereoRectify takes too (cv2.Rodrigues)
        mats["R"] = cv2.Rodrigues(mats["R"].reshape(3, 1))[0]
    for key, shape in _SHAPES.items():
        if key in mats and mats[key].shape != shape:
            raise CalibrationError(f"{path}: {key} must be {shape[0]}×{shape[1]}, got "
                                   f"{'×'.join(map(str, mats[key].shape))}")
    if "T" in mats and mats["T"].size != 3:
        raise CalibrationError(f"{path}: T must have 3 values, got {mats['T'].size}")
    for key in ("D1", "D2"):
        if key in mats and mats[key].size not in _DISTORTION_TERMS:
            raise CalibrationError(f"{path}: {key} must have 4, 5, 8, 12 or 14 distortion terms, got {mats[key].size}")
    for key in ("R", "R1", "R2"):
        if key in mats:
            check_rotation(mats[key], f"{path}: {key}")


ROTATION_TOLERANCE = 1e-3  # a rotation written with 4 decimals is off by about 1e-4


def check_rotation(R: np.ndarray, where: str) -> None:
    """Raise unless ``R`` is a proper rotation (orthonormal, determinant +1, up to the rounding of
    a file written with a few decimals)."""
    R = np.asarray(R, dtype=np.float64)
    if (not np.isfinite(R).all() or np.abs(R.T @ R - np.eye(3)).max() > ROTATION_TOLERANCE
            or abs(np.linalg.det(R) - 1) > ROTATION_TOLERANCE):
        raise CalibrationError(f"{where} is not a rotation matrix (RᵀR must be I and det R = 1)")


def _from_matrices(mats: dict[str, np.ndarray], path: Path) -> StereoCalibration:
    _check_matrix_shapes(mats, path)
    if "T" in mats:
        mats["T"] = mats["T"].reshape(3, 1)
    if ("P1" in mats) != ("P2" in mats):
        # one projection alone would be read as an unrectified rig with a rectified fx: wrong depth
        present, absent = ("P1", "P2") if "P1" in mats else ("P2", "P1")
        raise CalibrationError(f"{path}: has {present} but no {absent}; a rectified calibration needs both")
    if "P1" in mats and "P2" in mats:
        return StereoCalibration.from_rectified(mats.pop("P1"), mats.pop("P2"), mats.pop("Q", None),
                                                source=str(path), **mats)
    missing = [k for k in ("K1", "D1", "K2", "D2", "R", "T") if k not in mats]
    if missing:
        raise CalibrationError(f"{path}: need either P1 and P2 or all of K1 D1 K2 D2 R T; missing {', '.join(missing)}")
    # unrectified: describe the left camera; the stereo geometry comes from rectification
    K1 = mats["K1"]
    return StereoCalibration(fx=float(K1[0, 0]), fy=float(K1[1, 1]), cx=float(K1[0, 2]), cy=float(K1[1, 2]),
                             baseline=float(np.linalg.norm(mats["T"])), source=str(path), matrices=mats).validated()


# ---------------------------------------------------------------------------------------------
# Middlebury / ETH3D calib.txt

_MATRIX_TEXT = re.compile(r"^\[(.*)\]$")


def load_middlebury_calib(path: str | Path) -> StereoCalibration:
    """``cam0=[f 0 cx; 0 f cy; 0 0 1]``, ``cam1=...``, ``doffs``, ``baseline`` (mm), ``width``, ``height``."""
    p = Path(path)
    try:
        lines = p.read_text(encoding="utf-8-sig").splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise CalibrationError(f"{p}: not a text calibration file ({e})") from None
    _warn_cut_last_line(p, lines, "=", ("cam0", "cam1", "doffs", "baseline", "width", "height"))
    values: dict[str, str] = {}
    for line in lines:
        if "=" in line:
            key, value = line.split("=", 1)
            if key.strip() in values:
                raise CalibrationError(f"{p}: '{key.strip()}' is given twice")
            values[key.strip()] = value.strip()
    missing = [k for k in ("cam0", "cam1", "baseline") if k not in values]
    if missing:
        raise CalibrationError(f"{p}: not a Middlebury/ETH3D calib.txt (missing {', '.join(missing)})")
    cam0, cam1 = _text_matrix(values["cam0"], "cam0", p), _text_matrix(values["cam1"], "cam1", p)
    # a rectified pair shares the focal lengths and the principal point's row
    for label, a, b in (("fx", cam0[0, 0], cam1[0, 0]), ("fy", cam0[1, 1], cam1[1, 1]), ("cy", cam0[1, 2], cam1[1, 2])):
        if abs(a - b) > 1e-6 * max(abs(a), 1.0):
            raise CalibrationError(f"{p}: cam0 and cam1 differ in {label} ({a:g} vs {b:g}); a calib.txt describes a "
                                   "rectified pair, whose cameras share it")
    try:
        baseline = float(values["baseline"])
        doffs = float(values.get("doffs", cam1[0, 2] - cam0[0, 2]))
        # a size written as 2880.0 is still a whole number; 2880.5 is not
        width = _whole_number(float(values["width"])) if "width" in values else None
        height = _whole_number(float(values["height"])) if "height" in values else None
        extra = {k: float(values[k]) for k in ("ndisp", "vmin", "vmax") if k in values}
    except ValueError as e:
        raise CalibrationError(f"{p}: malformed number ({e})") from None
    # doffs is the principal points' horizontal offset: a file where the two disagree gives two
    # different depths for one disparity (allowing for values rounded to the file's decimals)
    if np.isfinite(doffs) and abs(doffs - (cam1[0, 2] - cam0[0, 2])) > 0.5:
        raise CalibrationError(f"{p}: doffs = {doffs:g} but cam1's cx - cam0's cx = {cam1[0, 2] - cam0[0, 2]:g}; "
                               "in a rectified calib.txt they are the same offset")
    if extra.get("ndisp", 1.0) <= 0:
        raise CalibrationError(f"{p}: ndisp must be positive, got {extra['ndisp']:g}")
    mats = {"K1": cam0, "K2": cam1}
    for k, v in extra.items():
        mats[k] = np.array([[v]])
    return StereoCalibration(fx=float(cam0[0, 0]), fy=float(cam0[1, 1]), cx=float(cam0[0, 2]), cy=float(cam0[1, 2]),
                             baseline=baseline, doffs=doffs, width=width, height=height, units="mm",
                             source=str(p), matrices=mats).validated()


def _warn_cut_last_line(path: Path, lines: list[str], separator: str, needed: tuple[str, ...]) -> None:
    """A text calibration that ends without a newline in a value depth needs may have been cut
    short (a baseline of "19" for 193.001 would pass every other check), or written by
    ``"\n".join``: said as a warning."""
    if not lines or path.read_bytes().endswith((b"\n", b"\r")):
        return
    key = lines[-1].partition(separator)[0].strip()
    if key in needed:
        warnings.warn(f"{path}: ends without a newline in its '{key}' line ({lines[-1].strip()!r}): if the file was "
                      "cut short, that value is wrong (end the line with a newline to say it is complete)",
                      stacklevel=4)


def _text_matrix(text: str, key: str, path: Path) -> np.ndarray:
    m = _MATRIX_TEXT.match(text)
    try:
        rows = [[float(v) for v in row.split()] for row in m.group(1).split(";")] if m else None
    except ValueError:
        rows = None
    if rows is None or len(rows) != 3 or any(len(r) != 3 for r in rows):
        raise CalibrationError(f"{path}: {key} must look like [f 0 cx; 0 f cy; 0 0 1], got {text!r}")
    K = np.asarray(rows, dtype=np.float64)
    # a rectified camera matrix: no skew, and [0 0 1] below (anything else is another model)
    if K[0, 1] != 0 or K[1, 0] != 0 or list(K[2]) != [0.0, 0.0, 1.0]:
        raise CalibrationError(f"{path}: {key} must be a pinhole matrix [f 0 cx; 0 f cy; 0 0 1] (no skew, last row "
                               f"0 0 1), got {text!r}")
    return K


# ---------------------------------------------------------------------------------------------
# KITTI calibration files


def _looks_like_kitti(p: Path) -> bool:
    try:
        head = p.read_bytes()[:4096]
    except OSError:
        return False
    return b"cam0" not in head and (b"P_rect_02:" in head or b"\nP2:" in b"\n" + head)


def load_kitti_calib(path: str | Path, left: str = "P_rect_02", right: str = "P_rect_03") -> StereoCalibration:
    """Rectified projections from a KITTI calib file (2015 ``calib_cam_to_cam``: ``P_rect_02``,
    ``P_rect_03``; 2012 ``calib``: ``P2``, ``P3``, found automatically). Baseline in metres."""
    p = Path(path)
    try:
        lines = p.read_text(encoding="utf-8-sig").splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise CalibrationError(f"{p}: not a text calibration file ({e})") from None
    rows: dict[str, list[float]] = {}
    for line in lines:
        key, _, rest = line.partition(":")
        try:
            numbers = [float(v) for v in rest.split()]
        except ValueError:
            continue  # other entries (e.g. calib_time) are not matrices
        if not key.strip() or not numbers:
            continue  # a blank line, a key without values
        if key.strip() in rows:
            raise CalibrationError(f"{p}: '{key.strip()}' is given twice")
        rows[key.strip()] = numbers
    _warn_cut_last_line(p, lines, ":", (left, right, "P2", "P3"))
    if left not in rows and "P2" in rows:
        left, right = "P2", "P3"
    for key in (left, right):
        if len(rows.get(key, [])) != 12:
            raise CalibrationError(f"{p}: expected a 3×4 projection '{key}' (12 numbers)")
    return StereoCalibration.from_rectified(np.reshape(rows[left], (3, 4)), np.reshape(rows[right], (3, 4)),
                                            source=str(p), units="m")  # validated there


# ---------------------------------------------------------------------------------------------
# StereoMIS StereoCalibration.ini


def load_stereomis_ini(path: str | Path) -> StereoCalibration:
    """Sections ``[StereoLeft]`` / ``[StereoRight]`` with ``fc_x fc_y cc_x cc_y kc_0..kc_7``;
    ``[StereoRight]`` also has ``R_0..R_8``, ``T_0..T_2`` (and ``res_x res_y``). Returns the raw
    (unrectified) calibration; rectify with :func:`stereomamba.geometry.rectify.stereo_rectify`."""
    p = Path(path)
    # no interpolation: a '%' in a value is a character, not a reference to another key
    parser = configparser.ConfigParser(interpolation=None)
    try:
        parser.read_string(p.read_text(encoding="utf-8-sig"))
    except (OSError, UnicodeDecodeError, configparser.Error) as e:
        raise CalibrationError(f"{p}: not a readable .ini file ({e})") from None
    for section in ("StereoLeft", "StereoRight"):
        if section not in parser:
            raise CalibrationError(f"{p}: missing section [{section}]")

    def get(section: str, key: str) -> float:
        try:
            value = float(parser[section][key])
        except KeyError:
            raise CalibrationError(f"{p}: [{section}] has no '{key}'") from None
        except ValueError:
            raise CalibrationError(f"{p}: [{section}] {key} = {parser[section][key]!r} is not a number") from None
        if not np.isfinite(value):
            raise CalibrationError(f"{p}: [{section}] {key} = {value} is not finite")
        return value

    def camera(section: str) -> tuple[np.ndarray, np.ndarray]:
        K = np.array([[get(section, "fc_x"), 0, get(section, "cc_x")], [0, get(section, "fc_y"), get(section, "cc_y")],
                      [0, 0, 1]], dtype=np.float64)
        # OpenCV's stereoRectify takes the first five terms (k1 k2 p1 p2 k3); a missing one is an
        # error, not a zero: endoscope lenses distort strongly
        D = np.array([get(section, f"kc_{i}") for i in range(5)])
        return K, D.reshape(1, 5)

    K1, D1 = camera("StereoLeft")
    K2, D2 = camera("StereoRight")
    R = np.array([get("StereoRight", f"R_{i}") for i in range(9)]).reshape(3, 3)
    check_rotation(R, f"{p}: [StereoRight] R_0..R_8")
    T = np.array([get("StereoRight", f"T_{i}") for i in range(3)]).reshape(3, 1)
    sizes = {}
    for section in ("StereoLeft", "StereoRight"):
        if "res_x" in parser[section] and "res_y" in parser[section]:
            res = get(section, "res_x"), get(section, "res_y")
            if not all(v.is_integer() and v > 0 for v in res):
                raise CalibrationError(f"{p}: [{section}] res_x, res_y must be whole pixels, got {res[0]:g}, {res[1]:g}")
            sizes[section] = int(res[0]), int(res[1])
    if len(set(sizes.values())) > 1:
        # one rectification for two image sizes: the intrinsics of one camera would be off
        raise CalibrationError(f"{p}: [StereoLeft] and [StereoRight] give different resolutions "
                               f"({sizes['StereoLeft'][0]}x{sizes['StereoLeft'][1]} vs "
                               f"{sizes['StereoRight'][0]}x{sizes['StereoRight'][1]})")
    width, height = next(iter(sizes.values()), (None, None))
    return StereoCalibration(fx=float(K1[0, 0]), fy=float(K1[1, 1]), cx=float(K1[0, 2]), cy=float(K1[1, 2]),
                             baseline=float(np.linalg.norm(T)), width=width, height=height, source=str(p),
                             matrices={"K1": K1, "D1": D1, "K2": K2, "D2": D2, "R": R, "T": T}).validated()


# ---------------------------------------------------------------------------------------------

CALIB_NAMES = ("stereo_calib.json", "calib.txt", "StereoCalibration.ini", "endoscope_calibration.yaml")


def calibration_in_folder(folder: str | Path) -> StereoCalibration | None:
    """The first known calibration file in ``folder`` (by name), or None."""
    for name in CALIB_NAMES:
        p = Path(folder) / name
        if p.is_file():
            return StereoCalibration.load(p)
    return None
