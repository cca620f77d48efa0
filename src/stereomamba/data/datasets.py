"""Datasets of stereo pairs on disk, in the common sample-dict format.

A layout function turns ``(root, split, **options)`` into a list of :class:`PairEntry` (paths
plus how to decode them); :class:`StereoDataset` reads them lazily. Every layout checks the
folder it is given and, when it does not match, says what it expected where.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from . import io

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".pgm", ".tif", ".tiff", ".webp")
FLOAT_DISPARITY_SUFFIXES = (".pfm", ".npy", ".tif", ".tiff")


class LayoutError(FileNotFoundError):
    """A dataset root that does not have the layout its name promises."""


@dataclass
class PairEntry:
    """Where one stereo pair lives and how its ground truth is encoded."""

    name: str
    left: Path
    right: Path
    disparity: Path | None = None
    disparity_kind: str | float = "auto"
    disparity_factor: float = 1.0
    # optional mask image: pixels whose value is in ``mask_keep`` are valid (e.g. Middlebury nocc 255)
    mask: Path | None = None
    mask_keep: tuple[int, ...] = (255,)
    calib: dict[str, Any] | None = None
    # float depth map in the raw (unrectified) left camera, 0 unknown (SCARED challenge GT)
    depth_original: Path | None = None
    # ((W, H), (x, y, w, h)): images (and GT) of size W×H are cropped to that window, e.g. RIS2017's
    # 1920×1080 video frames to the 1280×1024 camera image at (320, 28); other sizes are kept
    crop: tuple[tuple[int, int], tuple[int, int, int, int]] | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def check_entries(entries: list[PairEntry], where: str) -> None:
    """Refuse a layout's pairs when files they name are missing, and warn when only some frames
    have ground truth: found when the dataset is built, not an epoch or an evaluation later (a
    stale list, an incomplete download, a wrong ``gt_root``)."""
    missing = [str(path) for e in entries for path in (e.left, e.right, e.disparity, e.mask)
               if path is not None and not path.is_file()]
    if missing:
        raise LayoutError(f"{where}: {len(missing)} file(s) its pairs name do not exist, e.g. "
                          f"{', '.join(missing[:3])}")
    without = [e.name for e in entries if e.disparity is None]
    if without and len(without) < len(entries):
        # a warning, not an error: the photometric protocols and prediction need no ground truth
        warnings.warn(f"{where}: {len(without)} of {len(entries)} frames have no ground-truth disparity "
                      f"(e.g. {', '.join(without[:5])}) while the others have: an incomplete copy? Training "
                      "and the disparity protocols will stop at the first of them", stacklevel=3)


def _to_chw(img: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))


def load_entry(entry: PairEntry) -> dict[str, Any]:
    """Read one pair into the sample-dict format, checking that all parts agree in size."""
    left = io.read_image(entry.left)
    right = io.read_image(entry.right)
    if left.shape != right.shape:
        raise io.DataFormatError(f"{entry.right}: size {right.shape[:2]} differs from the left image "
                                 f"{entry.left} ({left.shape[:2]})")
    window = _crop_window(entry, left.shape[:2])
    left, right = _cropped(left, window), _cropped(right, window)
    h, w = left.shape[:2]
    _check_calibration_size(entry, w, h)
    sample: dict[str, Any] = {"left": _to_chw(left), "right": _to_chw(right), "name": entry.name}
    if entry.disparity is not None:
        disp = _cropped(io.read_disparity(entry.disparity, entry.disparity_kind, entry.disparity_factor), window)
        if disp.shape != (h, w):
            raise io.DataFormatError(f"{entry.disparity}: disparity size {disp.shape} differs from the "
                                     f"image {entry.left} ({h}, {w})")
        valid = disp > 0
        if entry.mask is not None:
            mask = _cropped(io.read_image(entry.mask)[..., 0], window)
            if mask.shape != (h, w):
                raise io.DataFormatError(f"{entry.mask}: mask size {mask.shape} differs from the image ({h}, {w})")
            keep = np.isin(np.rint(mask * 255).astype(np.int32), entry.mask_keep)
            valid &= keep
        disp = np.where(valid, disp, 0).astype(np.float32)
        sample["disparity"] = torch.from_numpy(disp)
        sample["valid"] = torch.from_numpy(valid)
    if entry.depth_original is not None:
        depth = io.read_tiff(entry.depth_original)
        if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
            raise io.DataFormatError(f"{entry.depth_original}: expected an H×W float depth map, got "
                                     f"{depth.dtype} of shape {depth.shape}")
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
        sample["depth_original"] = torch.from_numpy(depth)
    if entry.calib is not None:
        sample["calib"] = entry.calib
    sample.update(entry.extra)
    return sample


def _check_calibration_size(entry: PairEntry, width: int, height: int) -> None:
    from ..geometry.calibration import check_image_size

    calib = entry.calib or {}
    size = (calib["width"], calib["height"]) if "width" in calib and "height" in calib else None
    check_image_size(size, width, height, str(entry.left), calib.get("source") or "")


def _crop_window(entry: PairEntry, shape: tuple[int, ...]) -> tuple[int, int, int, int] | None:
    if entry.crop is None:
        return None
    (src_w, src_h), window = entry.crop
    return window if (shape[1], shape[0]) == (src_w, src_h) else None


def _cropped(img: np.ndarray, window: tuple[int, int, int, int] | None) -> np.ndarray:
    if window is None:
        return img
    x, y, w, h = window
    return np.ascontiguousarray(img[y:y + h, x:x + w])


class StereoDataset(Dataset):
    """A list of :class:`PairEntry` read lazily; ``transform`` maps each sample dict."""

    def __init__(self, entries: Sequence[PairEntry], transform: Callable[[dict], dict] | None = None,
                 description: str = "") -> None:
        if not entries:
            raise LayoutError(f"{description or 'dataset'}: no stereo pairs found")
        self.entries = list(entries)
        self.transform = transform
        self.description = description

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, index: int) -> dict[str, Any]:
        sample = load_entry(self.entries[index])
        return self.transform(sample) if self.transform is not None else sample

    @property
    def has_ground_truth(self) -> bool:
        return all(e.disparity is not None for e in self.entries)


# ---------------------------------------------------------------------------------------------
# helpers shared by the layouts


def require_dir(path: Path, what: str) -> Path:
    if not path.is_dir():
        raise LayoutError(f"expected {what} at {path}, but that folder does not exist")
    return path


def natural_key(name: str) -> list[Any]:
    """Sort key that orders numbered names as a person would: 2 before 10."""
    return [(0, int(part), "") if part.isdigit() else (1, 0, part) for part in re.split(r"(\d+)", name) if part]


def images_in(folder: Path) -> list[Path]:
    """The images of ``folder`` in natural order, hidden files (``.DS_Store``, macOS ``._x.png``)
    left out. Two images of one stem (``a.png``, ``a.jpg``) are an error: pairs and ground truth
    are matched by stem, and one of them would be read in place of the other."""
    found = [p for p in folder.iterdir()
             if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".") and p.is_file()]
    by_stem: dict[str, Path] = {}
    for path in found:
        if path.stem in by_stem:
            first, second = sorted((by_stem[path.stem].name, path.name))
            raise LayoutError(f"{folder}: {first} and {second} share the name {path.stem!r}; pairs are matched "
                              "by name without extension, so keep one of them")
        by_stem[path.stem] = path
    return sorted(found, key=lambda p: natural_key(p.name))


def find_with_stem(folder: Path, stem: str, suffixes: Sequence[str]) -> Path | None:
    """``folder/stem<suffix>`` for the first suffix that exists, in any letter case (``.PFM``)."""
    for suffix in suffixes:
        for variant in dict.fromkeys((suffix, suffix.lower(), suffix.upper())):
            candidate = folder / f"{stem}{variant}"
            if candidate.is_file():
                return candidate
    return None


# ---------------------------------------------------------------------------------------------
# plain folder layout


def folder_layout(root: Path, split: str | None = None, disparity_scale: float | None = None,
                  nonocc: bool = False, **_: Any) -> list[PairEntry]:
    """``root[/split]/left/*``, ``right/*`` with the same names, optional ``disparity/<stem>.*``.

    Disparity files may be PFM, NPY or float TIFF; integer PNGs need ``disparity_scale``
    (e.g. 256 for KITTI-style, 128 for SCARED-style files). ``nonocc=True`` scores only the
    pixels that ``occlusion/<stem>.png`` marks 0 (non-zero = occluded, as ``stereomamba data
    synthetic`` writes it).
    """
    base = root / split if split else root
    left_dir = require_dir(base / "left", "the left images (folder layout: left/, right/, [disparity/])")
    right_dir = require_dir(base / "right", "the right images (folder layout: left/, right/, [disparity/])")
    disp_dir = base / "disparity"
    calib = _folder_calib(base)
    entries = []
    without_gt: list[str] = []
    for left in images_in(left_dir):
        right = find_with_stem(right_dir, left.stem, (left.suffix, *IMAGE_SUFFIXES))
        if right is None:
            raise LayoutError(f"{left}: no right image named {left.stem}.* in {right_dir}")
        disp = find_with_stem(disp_dir, left.stem, (*FLOAT_DISPARITY_SUFFIXES, ".png")) if disp_dir.is_dir() else None
        if disp_dir.is_dir() and disp is None:
            without_gt.append(left.name)
        kind: str | float = "auto"
        if disp is not None and disp.suffix.lower() == ".png":
            if disparity_scale is None:
                raise ValueError(f"{disp}: integer PNG disparities need their scale; pass disparity_scale "
                                 "(256 for KITTI-style, 128 for SCARED-style files)")
            kind = float(disparity_scale)
        mask = None
        if nonocc:
            mask = find_with_stem(base / "occlusion", left.stem, (".png",)) if (base / "occlusion").is_dir() else None
            if mask is None:
                raise LayoutError(f"{left}: nonocc=True needs its occlusion mask {base / 'occlusion' / left.stem}.png "
                                  "(non-zero = occluded); drop nonocc to score every pixel with ground truth")
        entries.append(PairEntry(left.stem, left, right, disp, kind, mask=mask, mask_keep=(0,), calib=calib))
    if not entries:
        raise LayoutError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {left_dir}")
    if without_gt:
        # found at build time, not after an evaluation or a training epoch has run into it
        raise LayoutError(f"{disp_dir}: no disparity <name>.{{pfm,npy,tif,png}} for {len(without_gt)} of "
                          f"{len(entries)} left image(s), e.g. {', '.join(without_gt[:5])}; give every frame its "
                          "ground truth, or move the disparity/ folder away to use the pairs without it")
    return entries


def _folder_calib(base: Path) -> dict[str, Any] | None:
    from ..geometry.calibration import calibration_in_folder

    calib = calibration_in_folder(base)
    return None if calib is None else calib.to_dict()
