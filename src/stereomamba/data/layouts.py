"""Named on-disk dataset layouts, registered into :func:`stereomamba.data.build_dataset`.

Each layout documents the tree it expects; a root that does not match raises
:class:`~stereomamba.data.datasets.LayoutError` saying what was expected where.
"""

from __future__ import annotations

import numbers
import os
import re
import warnings
from collections.abc import Iterable
from importlib import resources
from pathlib import Path
from typing import Any

from . import register_layout
from .datasets import (
    IMAGE_SUFFIXES,
    LayoutError,
    PairEntry,
    find_with_stem,
    folder_layout,
    images_in,
    require_dir,
)

# ---------------------------------------------------------------------------------------------
# SceneFlow

SCENEFLOW_PAPER_COUNTS = {"train": 35454, "test": 4370}
SCENEFLOW_SUBSETS = ("FlyingThings3D", "Monkaa", "Driving")


def _sceneflow_bases(root: Path, subset: str, split: str, render_pass: str) -> list[tuple[Path, Path]]:
    """(frames folder, disparity folder) pairs that hold one subset's ``left/`` folders.

    Two layouts: one folder per subset (``FlyingThings3D/frames_cleanpass/TRAIN/...``), or the
    merged root that extracting the official archives into one folder gives (as GwcNet's and
    PSMNet's lists expect): ``frames_cleanpass/{TRAIN,TEST}/`` (FlyingThings3D),
    ``frames_cleanpass/*_focallength/`` (Driving) and the other folders there (Monkaa's scenes).
    """
    merged = root / f"frames_{render_pass}"
    if not (root / subset).is_dir() and merged.is_dir():
        require_dir(root / "disparity", "SceneFlow disparities (disparity/ beside frames_*/)")
        if subset == "FlyingThings3D":
            names = [split.upper()]
        else:
            driving = [d.name for d in sorted(merged.iterdir()) if d.is_dir() and d.name.endswith("_focallength")]
            names = driving if subset == "Driving" else [
                d.name for d in sorted(merged.iterdir())
                if d.is_dir() and d.name not in ("TRAIN", "TEST") and d.name not in driving]
        return [(require_dir(merged / n, f"SceneFlow {subset} frames"),
                 require_dir(root / "disparity" / n, f"SceneFlow {subset} disparities (disparity/{n}/ beside "
                             f"frames_{render_pass}/{n}/)")) for n in names]
    frames_dir = root / subset / f"frames_{render_pass}"
    disp_dir = root / subset / "disparity"
    if subset == "FlyingThings3D":
        frames_dir = frames_dir / split.upper()
        disp_dir = disp_dir / split.upper()
    require_dir(frames_dir, f"SceneFlow {subset} {render_pass} frames ({subset}/frames_{render_pass}/...)")
    require_dir(disp_dir, f"SceneFlow {subset} disparities ({subset}/disparity/...)")
    return [(frames_dir, disp_dir)]


def _sceneflow_frames(root: Path, subset: str, split: str, render_pass: str) -> list[tuple[Path, Path, Path]]:
    """(left, right, left disparity) triples of one SceneFlow subset, sorted."""
    triples, missing = [], []
    for frames_dir, disp_dir in _sceneflow_bases(root, subset, split, render_pass):
        _collect_sceneflow(frames_dir, disp_dir, triples, missing)
    if missing:  # an incomplete download: say so rather than train on a quietly smaller set
        warnings.warn(f"SceneFlow {subset}: {len(missing)} left frame(s) without a right image or disparity "
                      f"were left out, e.g. {missing[0]} is missing", stacklevel=3)
    return triples


def _collect_sceneflow(frames_dir: Path, disp_dir: Path, triples: list, missing: list) -> None:
    for left_dir in sorted(p for p in frames_dir.rglob("left") if p.is_dir()):
        rel = left_dir.relative_to(frames_dir)
        for left in images_in(left_dir):
            right = left_dir.parent / "right" / left.name
            disp = disp_dir / rel / f"{left.stem}.pfm"
            if right.is_file() and disp.is_file():
                triples.append((left, right, disp))
            else:
                missing.append(right if not right.is_file() else disp)


def sceneflow_rows_by_subset(root: Path, split: str, render_pass: str = "cleanpass"
                             ) -> dict[str, list[tuple[str, str, str]]]:
    """The paper's split from the folders, per subset: train = FlyingThings3D TRAIN + Monkaa +
    Driving, test = FlyingThings3D TEST. Paths are relative to ``root``."""
    if split not in SCENEFLOW_PAPER_COUNTS:
        raise ValueError(f"SceneFlow split must be 'train' or 'test', got {split!r}")
    subsets = SCENEFLOW_SUBSETS if split == "train" else ("FlyingThings3D",)
    return {subset: [tuple(p.relative_to(root).as_posix() for p in triple)  # type: ignore[misc]
                     for triple in _sceneflow_frames(root, subset, split, render_pass)] for subset in subsets}


def sceneflow_list(root: Path, split: str, render_pass: str = "cleanpass") -> list[tuple[str, str, str]]:
    """:func:`sceneflow_rows_by_subset`, in one list."""
    return [row for rows in sceneflow_rows_by_subset(root, split, render_pass).values() for row in rows]


def list_name(split: str, render_pass: str = "cleanpass") -> str:
    return f"sceneflow_{render_pass}_{split}.txt"


def write_sceneflow_lists(root: Path, out_dir: Path, render_pass: str = "cleanpass",
                          allow_incomplete: bool = False) -> dict[str, dict[str, int]]:
    """Write ``sceneflow_<pass>_{train,test}.txt`` (``left right disparity`` per line, relative);
    returns {split: {subset: pairs}}. Both splits are gathered before either file is written, so
    a tree that fails for one leaves no half-made set of lists. A split with another count than
    the paper's (an incomplete download) is refused unless ``allow_incomplete``: a stored list
    would make every later run use that smaller set."""
    gathered = {split: sceneflow_rows_by_subset(root, split, render_pass) for split in ("train", "test")}
    for split, by_subset in gathered.items():
        if not any(by_subset.values()):
            raise LayoutError(f"no SceneFlow {split} pairs under {root} (expected FlyingThings3D/frames_{render_pass}/...)")
    counts = {split: sum(len(rows) for rows in by_subset.values()) for split, by_subset in gathered.items()}
    off = {split: n for split, n in counts.items() if n != SCENEFLOW_PAPER_COUNTS[split]}
    if off and not allow_incomplete:
        found = ", ".join(f"{split} {n} (the paper's split has {SCENEFLOW_PAPER_COUNTS[split]})" for split, n in off.items())
        raise LayoutError(f"{root}: found {found} pairs: an incomplete copy? No list written; pass --force "
                          "(allow_incomplete=True) to store lists of this copy anyway")
    out_dir.mkdir(parents=True, exist_ok=True)
    for split, by_subset in gathered.items():
        rows = [row for subset_rows in by_subset.values() for row in subset_rows]
        (out_dir / list_name(split, render_pass)).write_text("".join(" ".join(r) + "\n" for r in rows))
    return {split: {subset: len(rows) for subset, rows in by_subset.items()} for split, by_subset in gathered.items()}


def read_list(path: Path) -> list[tuple[str, str, str]]:
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 3:
            raise ValueError(f"{path}:{number}: expected 'left right disparity', got {line!r}")
        rows.append((parts[0], parts[1], parts[2]))
    return rows


def packaged_list(name: str) -> Path | None:
    candidate = resources.files("stereomamba.data") / "splits" / name
    return Path(str(candidate)) if candidate.is_file() else None


def _without_subset(path: str) -> str:
    head, _, rest = path.partition("/")
    return rest if head in SCENEFLOW_SUBSETS else path


def sceneflow_layout(root: Path, split: str | None = None, render_pass: str = "cleanpass",
                     list_file: str | Path | None = None, **_: Any) -> list[PairEntry]:
    """SceneFlow from a stored list (``list_file``, else the packaged one) or by scanning the folders."""
    split = split or "train"
    source = Path(list_file) if list_file else packaged_list(list_name(split, render_pass))
    if source is not None:
        rows = read_list(source)
        if not list_file and split in SCENEFLOW_PAPER_COUNTS and len(rows) != SCENEFLOW_PAPER_COUNTS[split]:
            warnings.warn(f"the packaged SceneFlow list {source} has {len(rows)} pairs, the paper's {split} split "
                          f"{SCENEFLOW_PAPER_COUNTS[split]}: written from an incomplete copy? Delete it (the folders "
                          "are then scanned) or write it again from a full copy", stacklevel=3)
        if rows and not (root / rows[0][0]).is_file() and (root / _without_subset(rows[0][0])).is_file():
            # a merged root: the same files without the FlyingThings3D/, Monkaa/, Driving/ prefix
            rows = [tuple(_without_subset(p) for p in row) for row in rows]  # type: ignore[misc]
        if rows and not (root / rows[0][0]).is_file():
            raise LayoutError(f"{source} lists {rows[0][0]}, which is not under {root}: "
                              "is --root the folder that holds FlyingThings3D/, Monkaa/ and Driving/?")
    else:
        rows = sceneflow_list(root, split, render_pass)
    return [PairEntry(Path(left).with_suffix("").as_posix(), root / left, root / right, root / disp, "pfm")
            for left, right, disp in rows]


# ---------------------------------------------------------------------------------------------
# SCARED (processed layout)

SCARED_TEST_FRAMES = {(8, 0): 945, (8, 1): 637, (8, 2): 693, (8, 3): 877, (8, 4): 1,
                      (9, 0): 903, (9, 1): 590, (9, 2): 953, (9, 3): 309, (9, 4): 1}
SCARED_TRAIN_DATASETS = (1, 2, 3, 6, 7)


def _keyframe_dirs(base: Path, dataset_pattern: str) -> list[tuple[int, int, Path]]:
    found = []
    for ds_dir in sorted(base.iterdir()) if base.is_dir() else []:
        m = re.fullmatch(dataset_pattern, ds_dir.name)
        if not (m and ds_dir.is_dir()):
            continue
        for kf_dir in sorted(ds_dir.iterdir()):
            k = re.fullmatch(r"keyframe_?(\d+)", kf_dir.name)
            if k and kf_dir.is_dir():
                found.append((int(m.group(1)), int(k.group(1)), kf_dir))
    return found


def scared_keyframe_entries(kf_dir: Path, dataset: int, keyframe: int, first_only: bool = False) -> list[PairEntry]:
    data = kf_dir / "data"
    left_dir = require_dir(data / "left_rectified", f"SCARED rectified left frames of dataset {dataset} keyframe {keyframe}")
    right_dir = require_dir(data / "right_rectified", "SCARED rectified right frames")
    disp_dir = data / "disparity"
    calib_file = kf_dir / "stereo_calib.json"
    calib = None
    if calib_file.is_file():
        from ..geometry.calibration import load_opencv_json

        calib = load_opencv_json(calib_file).to_dict()
    lefts = images_in(left_dir)
    if first_only:  # the paper's training frame: 000000 by name, else the keyframe's first frame
        lefts = [p for p in lefts if p.stem == "000000"] or lefts[:1]
    entries = []
    for left in lefts:
        right = right_dir / left.name
        disp = disp_dir / f"{left.stem}.png"
        depth = data / "depth_original" / f"{left.stem}.tiff"
        entries.append(PairEntry(f"dataset_{dataset}/keyframe_{keyframe}/{left.stem}", left, right,
                                 disp if disp.is_file() else None, "scared", calib=calib,
                                 depth_original=depth if depth.is_file() else None,
                                 extra={"dataset": dataset, "keyframe": keyframe, "frame": int(left.stem)
                                        if left.stem.isdigit() else left.stem}))
    return entries


def scared_layout(root: Path, split: str | None = None, datasets: Iterable[int] | None = None,
                  all_frames: bool = False, **_: Any) -> list[PairEntry]:
    """Processed SCARED: ``test_data/dataset_{8,9}/keyframe_{0..4}/data/{left_rectified,
    right_rectified,disparity}/%06d.png`` (+ ``keyframe_k/stereo_calib.json``, and the optional
    ``data/depth_original/%06d.tiff`` of ``scared-prepare --original-depth``), and
    ``training_data/dataset{1,2,3,6,7}/keyframe_{1..5}/...``.

    ``split="train"``: frame 000000 of every keyframe of datasets 1, 2, 3, 6, 7 (the paper's 25
    pairs; ``all_frames=True`` takes every frame). ``split="test"`` (default): every frame of
    datasets 8 and 9, each sample carrying ``dataset`` and ``keyframe``.
    """
    named = Path(os.path.abspath(root)).name  # abspath: also for '.' and '..', without following links
    # without a split, the split a root named after one is (training_data/), else the test set
    split = split or ("train" if named == "training_data" else "test")
    if split not in ("train", "test"):
        raise ValueError(f"SCARED split must be 'train' or 'test', got {split!r}")
    folder = "training_data" if split == "train" else "test_data"
    # the root may be the split's own folder (data/scared/test_data) as well as the one above it
    base = root if named == folder and not (root / folder).is_dir() else root / folder
    require_dir(base, f"the SCARED {'training_data' if split == 'train' else 'test_data'} folder "
                "(processed layout: test_data/dataset_8/keyframe_0/data/left_rectified/000000.png ...)")
    wanted = _dataset_numbers(datasets) if datasets is not None else (
        set(SCARED_TRAIN_DATASETS) if split == "train" else {8, 9})
    found = _keyframe_dirs(base, r"dataset_?(\d+)")
    absent = sorted(wanted - {k[0] for k in found}) if datasets is not None else []
    if absent:
        raise LayoutError(f"no dataset {', '.join(map(str, absent))} under {base} (dataset*/keyframe*/); found: "
                          f"{', '.join(map(str, sorted({k[0] for k in found}))) or 'none'}")
    keyframes = [k for k in found if k[0] in wanted]
    if not keyframes:
        raise LayoutError(f"no dataset*/keyframe* folders for datasets {sorted(wanted)} under {base}")
    entries = []
    for dataset, keyframe, kf_dir in keyframes:
        entries += scared_keyframe_entries(kf_dir, dataset, keyframe, first_only=split == "train" and not all_frames)
    if split == "test" and datasets is None:
        _check_scared_test_counts(entries, base)
    return entries


def _names(value: Any, what: str) -> list[str]:
    """An option naming one or several things: ``P1``, ``P1,P2_0`` or a list (YAML ``[P1, P2_0]``)."""
    if isinstance(value, bool):
        raise ValueError(f"{what} must be a name, a comma-separated list or a list, got {value!r}")
    if isinstance(value, (str, numbers.Integral)):
        items = [v.strip() for v in str(value).split(",")]
    elif isinstance(value, Iterable):  # a list, range, set, numpy array, dict keys, ...
        items = [str(v).strip() for v in value]
    else:
        raise ValueError(f"{what} must be a name, a comma-separated list or a list, got {value!r}")
    if not items or any(not v for v in items):
        raise ValueError(f"{what}: an empty name in {value!r}")
    return items


def _dataset_numbers(datasets: Any) -> set[int]:
    """SCARED's ``datasets`` option: ``8``, ``8,9`` or ``[8, 9]`` (``dataset_8`` also accepted)."""
    numbers = set()
    for item in _names(datasets, "SCARED's datasets option"):
        digits = item.lower().removeprefix("dataset").lstrip("_")
        if not digits.isdigit():
            raise ValueError(f"SCARED's datasets option: {item!r} is not a dataset number (e.g. datasets=[8, 9])")
        numbers.add(int(digits))
    return numbers


def _check_scared_test_counts(entries: list[PairEntry], base: Path) -> None:
    counts: dict[tuple[int, int], int] = {}
    for e in entries:
        key = (e.extra["dataset"], e.extra["keyframe"])
        counts[key] = counts.get(key, 0) + 1
    if counts != SCARED_TEST_FRAMES:
        diff = {k: (counts.get(k, 0), v) for k, v in SCARED_TEST_FRAMES.items() if counts.get(k, 0) != v}
        warnings.warn(f"{base}: SCARED test frame counts differ from the paper's 5,909-frame set "
                      f"((dataset, keyframe): (found, expected)) {diff}", stacklevel=3)


# ---------------------------------------------------------------------------------------------
# KITTI


# a hold-out for validation, as PSMNet and GwcNet use: the training folder's frames from this
# index on (2015: 000160-000199, 40 pairs; 2012: 000160-000193, 34 pairs)
KITTI_VAL_FROM = 160
KITTI_SPLITS = ("training", "testing", "train", "val")


def _kitti(root: Path, split: str | None, names: tuple[str, str, str, str], occ: bool, year: str,
           calib_keys: tuple[str, str] = ("P_rect_02", "P_rect_03")) -> list[PairEntry]:
    split_given = split is not None
    split = split or "training"
    folder = {"train": "training", "val": "training", "training": "training", "test": "testing",
              "testing": "testing"}.get(split)
    if folder is None:
        raise ValueError(f"KITTI split must be one of {', '.join(KITTI_SPLITS)} (train/val: frames below / from "
                         f"{KITTI_VAL_FROM:06d} of training), got {split!r}")
    left_name, right_name, occ_name, noc_name = names
    base = root / folder
    if (root / left_name).is_dir() and not (root / folder).is_dir():
        # a root that holds the split's folders itself (e.g. a copy of training/) is accepted as the
        # asked-for split, unless its name says it is the other one
        own = root.resolve().name if root.resolve().name in ("training", "testing") else None
        if own is not None and own != folder:
            if split_given:
                raise LayoutError(f"--root {root} is KITTI {year}'s {own}/ folder, but split {split!r} reads "
                                  f"{folder}/: give the folder that holds {folder}/ (here {root.parent}), or "
                                  f"split {own!r}")
            folder = own
        base = root
    left_dir = require_dir(base / left_name, f"KITTI {year} left images ({folder}/{left_name}/000000_10.png)")
    right_dir = require_dir(base / right_name, f"KITTI {year} right images ({folder}/{right_name}/)")
    disp_dir = base / (occ_name if occ else noc_name)
    if folder == "training":
        require_dir(disp_dir, f"KITTI {year} disparities ({folder}/{disp_dir.name}/)")
    entries = []
    for left in images_in(left_dir):
        if not left.stem.endswith("_10"):
            continue  # the _11 frames are the flow partners, without disparity
        if split in ("train", "val") and (int(left.stem[:6]) >= KITTI_VAL_FROM) != (split == "val"):
            continue
        disp = disp_dir / left.name
        entries.append(PairEntry(left.stem, left, right_dir / left.name, disp if disp.is_file() else None, "kitti",
                                 calib=_kitti_calib(base, left.stem[:6], calib_keys)))
    return entries


def _kitti_calib(base: Path, frame: str, keys: tuple[str, str]) -> dict[str, Any] | None:
    """The pair's rectified calibration (``calib_cam_to_cam/`` 2015, ``calib/`` 2012), where present."""
    from ..geometry.calibration import load_kitti_calib

    for folder in ("calib_cam_to_cam", "calib"):
        path = base / folder / f"{frame}.txt"
        if path.is_file():
            return load_kitti_calib(path, *keys).to_dict()
    return None


def kitti2015_layout(root: Path, split: str | None = None, occ: bool = True, **_: Any) -> list[PairEntry]:
    """``training/{image_2,image_3,disp_occ_0,disp_noc_0}/NNNNNN_10.png`` (``occ=False``: disp_noc_0);
    a root holding ``image_2/`` itself is taken as the split folder."""
    return _kitti(root, split, ("image_2", "image_3", "disp_occ_0", "disp_noc_0"), occ, "2015")


def kitti2012_layout(root: Path, split: str | None = None, occ: bool = True, gray: bool | None = None,
                     **_: Any) -> list[PairEntry]:
    """``training/{colored_0,colored_1,disp_occ,disp_noc}/NNNNNN_10.png`` (calibration P2, P3), or the
    grayscale benchmark pair ``image_0, image_1`` (P0, P1) with ``gray=True``, which is also the
    default where a tree has no ``colored_0``."""
    if gray is None:
        split_dir = {"test": "testing", "testing": "testing"}.get(split or "training", "training")
        gray = not any((root / f / "colored_0").is_dir() for f in (split_dir, "")) and any(
            (root / f / "image_0").is_dir() for f in (split_dir, ""))
    if gray:
        return _kitti(root, split, ("image_0", "image_1", "disp_occ", "disp_noc"), occ, "2012", ("P0", "P1"))
    return _kitti(root, split, ("colored_0", "colored_1", "disp_occ", "disp_noc"), occ, "2012", ("P2", "P3"))


# ---------------------------------------------------------------------------------------------
# Middlebury (all conventions) and ETH3D


def _image(folder: Path, stem: str) -> Path | None:
    return find_with_stem(folder, stem, IMAGE_SUFFIXES)


def _middlebury_third_or_half(width: int) -> float:
    """2005/06 disparities are stored at full-size scale / factor: full ~1300 px, half ~650, third ~440."""
    return 1.0 if width >= 1000 else (2.0 if width >= 550 else 3.0)


# the views of each Middlebury convention: 2014 / 2021 / ETH3D, 2005 / 2006, 2003 (quarter size, x4)
MIDDLEBURY_VIEWS = {"2014": ("im0", "im1"), "2005": ("view1", "view5"), "2003": ("im2", "im6")}


def middlebury_convention(scene: Path) -> str | None:
    """Which of :data:`MIDDLEBURY_VIEWS` the folder holds both views of (None when none).

    The 2001/2003 multi-view downloads hold ``im0 .. im8`` with ``disp2``/``disp6``: they name
    2014's views too, so the 2003 pair wins where ``disp2`` exists and no 2014 ``disp0*.pfm`` does.
    """
    present = [year for year, (a, b) in MIDDLEBURY_VIEWS.items() if _image(scene, a) and _image(scene, b)]
    if "2014" in present and "2003" in present and _image(scene, "disp2") \
            and not find_with_stem(scene, "disp0GT", (".pfm",)) and not find_with_stem(scene, "disp0", (".pfm",)):
        return "2003"
    return present[0] if present else None


def _refuse_half_pair(scene: Path) -> None:
    """A scene folder (it holds ``calib.txt`` or a ``disp*`` file) with one view of a convention but
    not the other is broken: dropping it would quietly average a benchmark over fewer scenes. Any
    other folder with a lone view (a results folder, a stray image) is only warned about."""
    for year, (a, b) in MIDDLEBURY_VIEWS.items():
        found, other = _image(scene, a), _image(scene, b)
        if (found is None) != (other is None):
            present, missing = (found, b) if found is not None else (other, a)
            message = (f"{scene}: has {present.name} but no {missing}.png (or another image type), the "  # type: ignore[union-attr]
                       f"other view of a Middlebury {year} scene")
            if (scene / "calib.txt").is_file() or any(scene.glob("disp*")):
                raise LayoutError(f"{message}: a missing or misnamed file?")
            warnings.warn(f"{message}; not read as a scene", stacklevel=4)
            return


def middlebury_scene(scene: Path, nonocc: bool = False, factor: float | None = None) -> PairEntry | None:
    """One scene folder in whichever Middlebury convention it follows (None when none fits)."""
    from ..geometry.calibration import load_middlebury_calib

    convention = middlebury_convention(scene)
    if convention is None:
        _refuse_half_pair(scene)
        return None
    left, right = (_image(scene, stem) for stem in MIDDLEBURY_VIEWS[convention])
    if convention == "2014":
        disp = find_with_stem(scene, "disp0GT", (".pfm",)) or find_with_stem(scene, "disp0", (".pfm",))
        mask = _image(scene, "mask0nocc") if nonocc else None
        if nonocc and mask is None:
            raise LayoutError(f"{scene}: nonocc=True needs the scene's mask0nocc.png (non-occluded pixels), "
                              "which is not there; drop nonocc to score every pixel with ground truth")
        calib = load_middlebury_calib(scene / "calib.txt").to_dict() if (scene / "calib.txt").is_file() else None
        return PairEntry(scene.name, left, right, disp, "pfm", mask=mask, calib=calib)  # type: ignore[arg-type]
    if nonocc:
        raise LayoutError(f"{scene}: nonocc=True needs a mask0nocc.png, which Middlebury's {convention} scenes "
                          "do not have; drop nonocc to score every pixel with ground truth")
    if convention == "2005":
        if factor is None:
            from .io import read_image

            factor = _middlebury_third_or_half(read_image(left).shape[1])  # type: ignore[arg-type]
        return PairEntry(scene.name, left, right, _image(scene, "disp1"), "middlebury-2005",  # type: ignore[arg-type]
                         disparity_factor=factor)
    # stored x4 (quarter size); ``factor`` divides further, e.g. 2 for 2001's Venus/Sawtooth (x8)
    return PairEntry(scene.name, left, right, _image(scene, "disp2"), "middlebury-2003",  # type: ignore[arg-type]
                     disparity_factor=factor or 1.0)


def middlebury_layout(root: Path, split: str | None = None, nonocc: bool = False, factor: float | None = None,
                      **_: Any) -> list[PairEntry]:
    """Scene folders (or ``root`` itself) with 2014/2021 ``im0 im1 disp0GT.pfm [mask0nocc calib.txt]``,
    2005/06 ``view1 view5 disp1`` (/1, /2, /3 by image width or ``factor``) or 2003 ``im2 im6 disp2``
    (/4, and further by ``factor`` when given: 2 for 2001's x8 scenes); a 2003 multi-view folder
    (``im0 .. im8``, ``disp2``) is read as 2003's ``im2``/``im6`` pair.
    ``split`` optionally names a sub-folder (e.g. ``trainingQ``)."""
    base = root / split if split else root
    require_dir(base, "the Middlebury scenes")
    own = middlebury_scene(base, nonocc, factor)
    if own is not None:
        return [own]
    entries = [e for scene in _subdirs(base) if not scene.name.startswith("__MACOSX")
               if (e := middlebury_scene(scene, nonocc, factor)) is not None]
    if not entries:
        holders = [d.name for d in _subdirs(base) if any(middlebury_convention(q) for q in _subdirs(d))]
        hint = (f"; its sub-folders {', '.join(holders)} hold scenes: pick one with --split "
                f"{holders[0]} (or data.train_split / val_split)") if holders else ""
        raise LayoutError(f"no Middlebury / ETH3D scenes under {base}: expected folders holding im0.png + im1.png "
                          f"(2014/2021, ETH3D), view1.png + view5.png (2005/06) or im2 + im6 (2003){hint}")
    return entries


def gt_folder_beside(scenes: Path) -> Path | None:
    """ETH3D's download layout: ``two_view_training_gt/`` beside ``two_view_training/`` (any
    ``<folder>_gt``), found also when ``scenes`` is ``.``."""
    scenes = scenes.resolve()
    candidate = scenes.parent / f"{scenes.name}_gt"
    return candidate if candidate.is_dir() else None


def eth3d_layout(root: Path, split: str | None = None, gt_root: str | Path | None = None, nonocc: bool = False,
                 **_: Any) -> list[PairEntry]:
    """ETH3D two-view: ``<scene>/im0.png im1.png calib.txt``; ground truth ``disp0GT.pfm`` and
    ``mask0nocc.png`` in the scene folder or in ``gt_root/<scene>/`` (two_view_training_gt); without
    ``gt_root``, a ``<root>_gt/`` folder beside the scenes' folder (ETH3D's own download layout,
    ``two_view_training/`` + ``two_view_training_gt/``) is used when it exists."""
    if gt_root is None:
        gt_root = gt_folder_beside(root / split if split else root)
    if gt_root is None:
        return middlebury_layout(root, split, nonocc)
    require_dir(Path(gt_root), "the ETH3D ground truth (gt_root: two_view_training_gt/<scene>/disp0GT.pfm)")
    entries = middlebury_layout(root, split)
    for e in entries:
        gt = Path(gt_root) / e.name
        if e.disparity is None:
            e.disparity = find_with_stem(gt, "disp0GT", (".pfm",))
        if nonocc:
            e.mask = _image(e.left.parent, "mask0nocc") or _image(gt, "mask0nocc")
            if e.mask is None:
                raise LayoutError(f"{e.name}: nonocc=True needs mask0nocc.png in {e.left.parent} or {gt}")
    if all(e.disparity is None for e in entries):
        raise LayoutError(f"the ground-truth folder {gt_root} holds no <scene>/disp0GT.pfm for any of the "
                          f"{len(entries)} scene(s) (e.g. {gt_root}/{entries[0].name}/disp0GT.pfm): the wrong folder?")
    return entries


# ---------------------------------------------------------------------------------------------
# RIS2017 and StereoMIS (no ground truth)


# the challenge's instruction: the 1280×1024 camera image is the window at pixel (320, 28) of
# each 1920×1080 video frame (the rest is the video's black border)
RIS2017_CROP = ((1920, 1080), (320, 28, 1280, 1024))


def ris2017_layout(root: Path, split: str | None = None, crop: bool = True, **_: Any) -> list[PairEntry]:
    """``instrument_dataset_K/{left_frames,right_frames}/frameNNN.png`` (rectified, no GT).

    Frames of the release's 1920×1080 size are cropped to the 1280×1024 camera image at (320, 28),
    as the challenge instructs (``crop=False`` keeps them whole); frames of other sizes (already
    cropped) are read as they are.
    """
    base = root / split if split else root
    sets = sorted(p for p in base.glob("instrument_dataset_*") if p.is_dir()) if base.is_dir() else []
    if not sets:
        raise LayoutError(f"expected instrument_dataset_K/ folders (with left_frames/, right_frames/) under {base}")
    entries = []
    for ds in sets:
        left_dir = require_dir(ds / "left_frames", f"RIS2017 left frames of {ds.name}")
        right_dir = require_dir(ds / "right_frames", f"RIS2017 right frames of {ds.name}")
        for left in images_in(left_dir):
            right = right_dir / left.name
            if not right.is_file():
                raise LayoutError(f"{left}: no right frame {right}")
            entries.append(PairEntry(f"{ds.name}/{left.stem}", left, right, crop=RIS2017_CROP if crop else None))
    return entries


def stereomis_layout(root: Path, split: str | None = None, sequences: Iterable[str] | None = None,
                     **options: Any) -> list[PairEntry]:
    """Prepared StereoMIS (``stereomamba data stereomis-prepare``): ``<sequence>/{left,right}/%06d.png``
    with ``<sequence>/stereo_calib.json``."""
    base = root / split if split else root
    require_dir(base, "the prepared StereoMIS sequences")
    wanted = set(_names(sequences, "StereoMIS's sequences option")) if sequences is not None else None
    # hidden folders are not sequences (a conversion's staging folder, .ipynb_checkpoints)
    prepared = [p for p in _subdirs(base) if (p / "left").is_dir()]
    seqs = [p for p in prepared if wanted is None or p.name in wanted]
    absent = sorted(wanted - {p.name for p in seqs}) if wanted is not None else []
    if absent:
        raise LayoutError(f"no prepared StereoMIS sequence {', '.join(absent)} under {base} (<name>/left/, "
                          f"<name>/right/); found: {', '.join(p.name for p in prepared) or 'none'}")
    if not seqs:
        raise LayoutError(f"expected prepared StereoMIS sequences <name>/left/, <name>/right/ under {base} "
                          "(run 'stereomamba data stereomis-prepare RAW OUT' first)")
    entries = []
    for seq in seqs:
        for e in folder_layout(seq, **options):
            e.name = f"{seq.name}/{e.name}"
            e.extra = {"sequence": seq.name}
            entries.append(e)
    return entries


# ---------------------------------------------------------------------------------------------
# auto: the layout recognised from the root's content


SPLIT_NAMES = ("train", "training", "val", "validation", "test", "testing")


def _has_dirs(base: Path, *names: str) -> bool:
    return all((base / n).is_dir() for n in names)


def _subdirs(base: Path) -> list[Path]:
    return sorted(p for p in base.iterdir() if p.is_dir() and not p.name.startswith("."))


def detect_layout(root: Path, split: str | None = None) -> str:
    """The name of the layout that ``root`` (``root/split`` for the layouts that take the split as
    a sub-folder) follows, recognised from marker folders and file names, without reading images.

    Checked in this order: the plain folder layout (``left/ right/`` in the root itself), SceneFlow (``*/frames_cleanpass|frames_finalpass``), KITTI 2015
    (``[training|testing/]image_2``), KITTI 2012 (``[training|testing/]colored_0``), SCARED
    (``test_data|training_data``), RIS2017 (``instrument_dataset_*``), the plain folder layout
    (``left/ right/``), prepared StereoMIS (``<sequence>/left/, right/``) and
    Middlebury / ETH3D (a scene, or scene folders, with ``im0 im1``, ``view1 view5`` or ``im2 im6``).
    """
    root = Path(root)
    if not root.is_dir():
        raise LayoutError(f"dataset root {root} is not a folder")
    if _has_dirs(root / split if split else root, "left", "right"):
        # explicit left/ right/ folders win over marker folders that may sit beside them
        return "folder"
    if any(_has_dirs(root / sub, "frames_cleanpass") or _has_dirs(root / sub, "frames_finalpass")
           for sub in SCENEFLOW_SUBSETS) or (_has_dirs(root, "disparity") and (
               _has_dirs(root, "frames_cleanpass") or _has_dirs(root, "frames_finalpass"))):
        return "sceneflow"
    if any(_has_dirs(root / f, "image_2", "image_3") for f in ("training", "testing", "")):
        return "kitti2015"
    if any(_has_dirs(root / f, "colored_0", "colored_1") or (_has_dirs(root / f, "image_0", "image_1")
           and _has_dirs(root / f, "disp_occ")) for f in ("training", "testing", "")):
        return "kitti2012"
    if _has_dirs(root, "test_data") or _has_dirs(root, "training_data"):
        return "scared"
    if Path(os.path.abspath(root)).name in ("test_data", "training_data") and _keyframe_dirs(root, r"dataset_?(\d+)"):
        return "scared"  # one split's own folder
    base = root / split if split else root
    if not base.is_dir():
        raise LayoutError(f"dataset root {root}: no sub-folder {split!r} for the split")
    if any(base.glob("instrument_dataset_*")):
        return "ris2017"
    if _has_dirs(base, "left", "right"):
        return "folder"
    subdirs = _subdirs(base)
    split_like = [d.name for d in subdirs if d.name.lower() in SPLIT_NAMES and _has_dirs(d, "left", "right")]
    if split_like and not split:
        # train/ and val/ are splits of one folder dataset, not sequences to merge
        raise LayoutError(f"{base} holds split folders {', '.join(split_like)} (each with left/, right/): pass "
                          f"--split {split_like[0]} (or data.train_split / val_split) to read one of them")
    if any(_has_dirs(d, "left", "right") for d in subdirs):
        return "stereomis"
    if middlebury_convention(base) or any(middlebury_convention(d) for d in subdirs):
        return "middlebury"
    raise LayoutError(
        f"could not recognise the layout of {base}: expected one of SceneFlow (FlyingThings3D/frames_cleanpass/), "
        "KITTI ([training/]image_2/ or [training/]colored_0/), SCARED (test_data/, training_data/), RIS2017 "
        "(instrument_dataset_K/), a plain folder (left/, right/, [disparity/]), prepared StereoMIS "
        "(<sequence>/left/, right/) or Middlebury/ETH3D scenes (im0.png + im1.png, "
        "view1 + view5, im2 + im6); name the layout with --dataset to get its own message")


register_layout("sceneflow", sceneflow_layout)
register_layout("scared", scared_layout)
register_layout("kitti2012", kitti2012_layout)
register_layout("kitti2015", kitti2015_layout)
register_layout("kitti", kitti2015_layout)
register_layout("middlebury", middlebury_layout)
register_layout("eth3d", eth3d_layout)
register_layout("ris2017", ris2017_layout)
stereomis_layout.forwards_options_to = folder_layout  # type: ignore[attr-defined]
register_layout("stereomis", stereomis_layout)
