"""Turn raw SCARED and StereoMIS recordings into rectified pairs (and, for SCARED, disparity).

SCARED (``scared_prepare``): per keyframe folder ``dataset_N/keyframe_M/`` with
``endoscope_calibration.yaml`` (OpenCV YAML, K1 D1 K2 D2 R T, mm), ``Left_Image.png``,
``Right_Image.png``, ``left_depth_map.tiff`` (H×W×3 points in mm, unknown = NaN or 0) and
optionally ``data/rgb.mp4`` (left stacked over right) + ``data/scene_points.tar.gz`` (one point
map per frame). Writes the processed layout read by ``build_dataset("scared")``:
``{test_data/dataset_N | training_data/datasetN}/keyframe_M/data/{left_rectified,
right_rectified,disparity}/%06d.png``, ``keyframe_M/stereo_calib.json`` and
``keyframe_M/coverage.csv`` (fraction of pixels with ground truth per frame) and, with
``original_depth``, ``data/depth_original/%06d.tiff`` (GT depth in the raw left camera, for the
``scared-challenge`` protocol).

Disparity from the point maps. ``method="gather"`` (default): each rectified left pixel looks up,
through the rectification map, the raw pixel on its own ray, interpolates the point map there
(bilinearly, and only between four known, depth-consistent neighbours) and projects that point
with P1 and P2: ``d = x_left - x_right``. ``method="splat"`` is the community toolkit's: rotate
every point by R1, project with P1 and P2, write ``x_left - x_right`` at the rounded left pixel,
keeping the nearest point when several land on one pixel (exact only up to the rounding).

StereoMIS (``stereomis_prepare``): per sequence folder a stacked video (left on top; or
``layout="side-by-side"``) and ``StereoCalibration.ini``; writes every k-th frame rectified to
``<sequence>/{left,right}/%06d.png`` (named by source frame index) and ``<sequence>/stereo_calib.json``.

Both converters refuse an output folder (keyframe or sequence) left by an earlier run unless
``force``, remove a folder whose conversion failed part-way, and warn about every input that
gave fewer frames than it should: video frames without a point map, point maps past the end
of the video, a video shorter than its header says.
"""

from __future__ import annotations

import io as pyio
import re
import shutil
import tarfile
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

import numpy as np
from tqdm import tqdm

from ..geometry.calibration import StereoCalibration, load_opencv_yaml, load_stereomis_ini, save_opencv_json
from ..geometry.rectify import Rectification, stereo_rectify
from . import io
from .video import VIDEO_LAYOUTS, bgr_to_rgb01, split_stereo_frame, video_frames, video_length

SCARED_TEST_DATASETS = (8, 9)
DISPARITY_SCALE = 128.0
T = TypeVar("T")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov")


# ---------------------------------------------------------------------------------------------
# point maps -> rectified disparity


def _known(points: np.ndarray) -> np.ndarray:
    return np.isfinite(points).all(-1) & (np.abs(points).sum(-1) > 0) & (points[..., 2] > 0)


def _project_disparity(points_rect: np.ndarray, P1: np.ndarray, P2: np.ndarray) -> tuple[np.ndarray, ...]:
    """x_left, y_left and x_left - x_right of points in the rectified left frame (… × 3)."""
    z = points_rect[..., 2]
    xl = (P1[0, 0] * points_rect[..., 0] + P1[0, 2] * z + P1[0, 3]) / z
    yl = (P1[1, 1] * points_rect[..., 1] + P1[1, 2] * z + P1[1, 3]) / z
    xr = (P2[0, 0] * points_rect[..., 0] + P2[0, 2] * z + P2[0, 3]) / z
    return xl, yl, xl - xr


def disparity_by_gather(points: np.ndarray, rect: Rectification, max_depth_ratio: float = 1.02,
                        max_step_px: float = 0.2, noise_factor: float = 5.0) -> np.ndarray:
    """Rectified left disparity (0 unknown) from a raw left point map, one ray per pixel.

    Each rectified pixel's ray meets the raw image between four raw pixels, whose points are
    blended bilinearly: only where they lie on one surface. Their depths must agree within
    ``max_depth_ratio``, and no edge of their quad may be a step (:func:`_quads_without_steps`):
    a step of s px blended would give values up to s/2 off, so a pixel there is a hole instead.
    """
    m = rect.calib.matrices
    h, w = points.shape[:2]
    known = _known(points)
    pts = np.where(known[..., None], points, 0).astype(np.float64)
    one_surface = _quads_without_steps(pts, known, m, max_step_px, noise_factor)
    mx, my = rect.left_maps
    inside = (mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1)
    x0 = np.clip(np.floor(mx).astype(np.int64), 0, w - 2)
    y0 = np.clip(np.floor(my).astype(np.int64), 0, h - 2)
    fx, fy = (mx - x0)[..., None], (my - y0)[..., None]
    corners = [(y0, x0), (y0, x0 + 1), (y0 + 1, x0), (y0 + 1, x0 + 1)]
    ok = inside & one_surface[y0, x0]
    zs = []
    for yy, xx in corners:
        ok &= known[yy, xx]
        zs.append(pts[yy, xx, 2])
    z_stack = np.stack(zs)
    # never blend across a depth edge: the four neighbours must lie on one surface
    with np.errstate(divide="ignore", invalid="ignore"):
        ok &= z_stack.max(0) <= max_depth_ratio * z_stack.min(0)
    interp = ((1 - fy) * ((1 - fx) * pts[y0, x0] + fx * pts[y0, x0 + 1])
              + fy * ((1 - fx) * pts[y0 + 1, x0] + fx * pts[y0 + 1, x0 + 1]))
    rotated = interp @ m["R1"].T
    with np.errstate(divide="ignore", invalid="ignore"):
        _, _, disp = _project_disparity(rotated, m["P1"], m["P2"])
    ok &= np.isfinite(disp) & (disp > 0) & (rotated[..., 2] > 0)
    return np.where(ok, disp, 0).astype(np.float32)


def _quads_without_steps(pts: np.ndarray, known: np.ndarray, m: dict[str, np.ndarray], floor_px: float,
                         noise_factor: float) -> np.ndarray:
    """(H-1)×(W-1): whether the quad of raw pixels (y..y+1, x..x+1) has no step on its four edges.

    An edge is a step when its disparity difference disagrees, by more than the limit, with the
    differences of both edges beside it along the same row (column): a slope or a curve changes
    them gradually, a step in one edge only, so the quads beside a step keep their GT. The limit
    is ``floor_px``, or ``noise_factor`` times the frame's robust spread of those disagreements
    where the point map is noisier (structured-light GT): noise is not mistaken for steps.
    """
    rotated = pts @ m["R1"].T
    with np.errstate(divide="ignore", invalid="ignore"):
        _, _, d = _project_disparity(rotated, m["P1"], m["P2"])
    d = np.where(known & np.isfinite(d), d, np.nan)
    horizontal, vertical = np.diff(d, axis=1), np.diff(d, axis=0).T  # edges along rows / columns
    deviations = [np.diff(e, axis=1) for e in (horizontal, vertical)]
    pooled = np.abs(np.concatenate([dev[np.isfinite(dev)] for dev in deviations]))
    limit = max(floor_px, noise_factor * 1.4826 * float(np.median(pooled))) if pooled.size else floor_px
    steps_h, steps_v = (_steps(e, dev, limit) for e, dev in zip((horizontal, vertical), deviations))
    steps_v = steps_v.T  # back to (H-1)×W
    return ~(steps_h[:-1] | steps_h[1:] | steps_v[:, :-1] | steps_v[:, 1:])


def _steps(edges: np.ndarray, deviations: np.ndarray, limit: float) -> np.ndarray:
    """Edges (R×(C-1) differences along rows, with their R×(C-2) successive deviations) that
    disagree with each neighbour edge that exists; an edge with no known neighbour is no step."""
    with np.errstate(invalid="ignore"):
        off = np.abs(deviations) > limit
    known = np.isfinite(deviations)
    pad = np.zeros((edges.shape[0], 1), dtype=bool)
    off_before, known_before = np.concatenate([pad, off], 1), np.concatenate([pad, known], 1)
    off_after, known_after = np.concatenate([off, pad], 1), np.concatenate([known, pad], 1)
    return (off_before | ~known_before) & (off_after | ~known_after) & (known_before | known_after)


def disparity_by_splat(points: np.ndarray, rect: Rectification) -> np.ndarray:
    """The toolkit's forward projection: nearest point wins at each rounded left pixel."""
    m = rect.calib.matrices
    w, h = rect.size
    pts = points[_known(points)].astype(np.float64) @ m["R1"].T
    pts = pts[pts[:, 2] > 0]
    xl, yl, disp = _project_disparity(pts, m["P1"], m["P2"])
    u, v = np.rint(xl).astype(np.int64), np.rint(yl).astype(np.int64)
    keep = (u >= 0) & (u < w) & (v >= 0) & (v < h) & (disp > 0)
    u, v, disp, z = u[keep], v[keep], disp[keep], pts[keep, 2]
    pixel = v * w + u
    order = np.lexsort((z, pixel))  # by pixel, nearest first within each
    pixels, first = np.unique(pixel[order], return_index=True)
    out = np.zeros((h, w), dtype=np.float32)
    out.flat[pixels] = disp[order][first]  # the nearest point at each pixel
    return out


# ---------------------------------------------------------------------------------------------
# SCARED


@dataclass
class KeyframeSource:
    dataset: int
    keyframe: int
    folder: Path


def _refuse_duplicates(named: list[tuple[str, Path]]) -> None:
    """Two sources that would be written to one output folder (a keyframe or sequence found twice
    under RAW): one would silently replace the other."""
    seen: dict[str, Path] = {}
    for name, folder in named:
        if name in seen:
            raise ValueError(f"{name} is found twice under RAW ({seen[name]} and {folder}): both would be "
                             "written to one output folder; convert them separately")
        seen[name] = folder


def find_scared_keyframes(raw: Path) -> list[KeyframeSource]:
    """Keyframe folders under ``raw`` (a root of datasets, one dataset, or one keyframe)."""
    if not raw.is_dir():
        raise FileNotFoundError(f"{raw}: no such folder")
    candidates = [raw] if (raw / "endoscope_calibration.yaml").is_file() else sorted(
        p.parent for p in raw.rglob("endoscope_calibration.yaml"))
    found = []
    for folder in candidates:
        k = re.search(r"keyframe_?(\d+)", folder.name)
        d = re.search(r"dataset_?(\d+)", folder.parent.name)
        if not (k and d):
            raise ValueError(f"{folder}: SCARED keyframes must sit in dataset_N/keyframe_M/ folders")
        found.append(KeyframeSource(int(d.group(1)), int(k.group(1)), folder))
    _refuse_duplicates([(f"dataset {s.dataset} keyframe {s.keyframe}", s.folder) for s in found])
    if not found:
        raise FileNotFoundError(f"no SCARED keyframes under {raw}: expected dataset_N/keyframe_M/"
                                "endoscope_calibration.yaml (with Left_Image.png, Right_Image.png, left_depth_map.tiff)")
    return found


class PointMapArchive:
    """A SCARED ``scene_points.tar.gz``: one TIFF point map per video frame, numbered by frame.

    Members are indexed by the last number in their name; macOS ``._*`` resource forks and
    non-TIFF members are ignored; two maps claiming one frame are an error naming both.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            self._tar = tarfile.open(path, "r:*")
            members = [m for m in self._tar.getmembers() if m.isfile()]
        except (tarfile.TarError, OSError, EOFError) as e:
            raise io.DataFormatError(f"{path}: cannot read the point-map archive ({e})") from None
        self.members: dict[int, tarfile.TarInfo] = {}
        for member in members:
            name = Path(member.name).name
            numbers = re.findall(r"\d+", Path(name).stem)
            if name.startswith("._") or not name.lower().endswith((".tif", ".tiff")) or not numbers:
                continue
            index = int(numbers[-1])
            if index in self.members:
                raise io.DataFormatError(f"{path}: {self.members[index].name} and {member.name} both claim "
                                         f"frame {index}")
            self.members[index] = member
        if not self.members:
            raise io.DataFormatError(f"{path}: holds no numbered .tiff point maps")

    @property
    def indices(self) -> list[int]:
        return sorted(self.members)

    def read(self, index: int) -> np.ndarray:
        import tifffile

        member = self.members[index]
        where = f"{self.path}[{member.name}]"
        try:
            handle = self._tar.extractfile(member)
            if handle is None:
                raise io.DataFormatError(f"{where}: not a regular file")
            # read the member whole: tifffile seeks backwards, and each backward seek in a .tar.gz
            # decompresses the archive again from its first byte (quadratic over a keyframe)
            return np.asarray(tifffile.imread(pyio.BytesIO(handle.read())))
        except (tarfile.TarError, OSError, EOFError, ValueError) as e:
            raise io.DataFormatError(f"{where}: cannot read this point map ({e})") from None

    def close(self) -> None:
        self._tar.close()


def _check_points(points: np.ndarray, shape: tuple[int, int], source: str) -> np.ndarray:
    if points.ndim == 3 and points.shape[0] == 2 * shape[0] and points.shape[1] == shape[1]:
        # per-frame point maps may stack the left view's points over the right's, like the video
        points = points[: shape[0]]
    if points.ndim != 3 or points.shape[2] < 3 or points.shape[:2] != shape:
        raise io.DataFormatError(f"{source}: expected an H×W×3 point map of size {shape}, got {points.shape}")
    return points[..., :3].astype(np.float64)


def keyframe_output_dir(out: Path, dataset: int, keyframe: int) -> Path:
    if dataset in SCARED_TEST_DATASETS:
        return out / "test_data" / f"dataset_{dataset}" / f"keyframe_{keyframe}"
    return out / "training_data" / f"dataset{dataset}" / f"keyframe_{keyframe}"


@dataclass
class FrameGaps:
    """What a keyframe's video and point-map archive did not provide (reported, never silent)."""

    without_points: list[int] = field(default_factory=list)  # video frames with no point map
    maps_after_video: list[int] = field(default_factory=list)  # point maps past the video's last frame
    header_frames: int = 0  # the frame count the video's header claims
    frames_read: int = 0  # the frames the decoder delivered

    def messages(self, video: Path, archive: Path) -> list[str]:
        out = []
        if self.without_points:
            out.append(f"{archive}: no point map for {len(self.without_points)} video frame(s) "
                       f"({_first(self.without_points)}); they are not converted")
        if self.maps_after_video:
            out.append(f"{video}: ends after {self.frames_read} frame(s), but {archive} has "
                       f"{len(self.maps_after_video)} point map(s) beyond ({_first(self.maps_after_video)})")
        if self.header_frames > self.frames_read:
            out.append(f"{video}: its header claims {self.header_frames} frames but only {self.frames_read} "
                       "could be decoded (a truncated file?)")
        return out


def _first(indices: list[int], count: int = 5) -> str:
    shown = ", ".join(str(i) for i in indices[:count])
    return shown + (", ..." if len(indices) > count else "")


def claim_output(dest: Path, force: bool, what: str) -> None:
    """Check that ``dest`` may take a fresh conversion: an earlier run's files would mix with this
    run's (stale frames beside a new stereo_calib.json), so a non-empty ``dest`` is refused
    unless ``force`` (it is then replaced once the new conversion is complete)."""
    if dest.is_dir() and any(dest.iterdir()):
        if not force:
            raise FileExistsError(f"{dest}: already holds {what} from an earlier run; pass --force to "
                                  "replace it (once the new conversion is complete), or choose another OUT")
    elif dest.exists() and not dest.is_dir():
        raise FileExistsError(f"{dest}: exists and is not a folder")


def _check_max_frames(max_frames: int | None) -> None:
    if max_frames is not None and max_frames < 1:
        raise ValueError(f"--max-frames must be >= 1, got {max_frames}")


PNG_DISPARITY_LIMIT = 65535 / DISPARITY_SCALE  # the largest disparity a ×128 uint16 PNG holds


def prepare_scared_keyframe(src: KeyframeSource, out: Path, alpha: float = 0.0, method: str = "gather",
                            use_video: bool = True, max_frames: int | None = None,
                            original_depth: bool = False, force: bool = False) -> dict[str, float]:
    """Process one keyframe; returns {frames, mean_coverage, frames_without_points, ...}.

    ``original_depth`` also writes each frame's ground-truth depth in the raw left camera frame
    (the point map's z in mm, 0 unknown; float32 TIFF, lossless) to ``data/depth_original/``:
    the ground truth of the ``scared-challenge`` protocol. A keyframe that fails part-way is
    removed again, so no half-converted keyframe is left for a dataset to read.
    """
    if method not in ("gather", "splat"):
        raise ValueError(f"unknown disparity method {method!r}; expected 'gather' or 'splat'")
    dest = keyframe_output_dir(out, src.dataset, src.keyframe)
    return _into_fresh_folder(dest, force, f"dataset {src.dataset} keyframe {src.keyframe}",
                              lambda work: _convert_keyframe(src, work, alpha, method, use_video, max_frames,
                                                             original_depth))


def _into_fresh_folder(dest: Path, force: bool, what: str, convert: Callable[[Path], T]) -> T:
    """Run ``convert`` into a hidden staging folder beside ``dest`` and give it ``dest``'s name
    only once it has finished. A failure part-way (Ctrl-C included) removes the staging folder; a
    run killed outright (SIGTERM from a scheduler, SIGKILL) leaves it hidden, where no dataset
    reads it, and the next run replaces it: nothing half-converted is ever read as a keyframe."""
    claim_output(dest, force, what)
    staging, previous = (dest.parent / f".{dest.name}.{suffix}" for suffix in ("partial", "old"))
    for leftover in (staging, previous):
        if leftover.exists():
            shutil.rmtree(leftover)  # of an earlier run killed part-way
    try:
        result = convert(staging)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise  # an earlier run's output (--force) stays as it was
    if dest.is_dir():
        dest.rename(previous)  # --force: the earlier output goes only now that this one is whole
    staging.rename(dest)
    shutil.rmtree(previous, ignore_errors=True)
    return result


def _warn_leftover_staging(out: Path) -> None:
    """Staging folders of runs killed outright (up to gigabytes each): hidden from datasets, but
    they take space until the same keyframe or sequence is converted again."""
    leftovers = sorted(out.rglob(".*.partial")) if out.is_dir() else []
    if leftovers:
        warnings.warn(f"{len(leftovers)} unfinished conversion(s) of an earlier, killed run under {out} (hidden, "
                      f"never read as data; delete them or convert those again): "
                      f"{', '.join(map(str, leftovers[:5]))}", stacklevel=3)


def _convert_keyframe(src: KeyframeSource, dest: Path, alpha: float, method: str, use_video: bool,
                      max_frames: int | None, original_depth: bool) -> dict[str, float]:
    folder = src.folder
    raw_calib = load_opencv_yaml(folder / "endoscope_calibration.yaml")
    left_img = io.read_image(folder / "Left_Image.png")
    h, w = left_img.shape[:2]
    rect = stereo_rectify(raw_calib, size=(w, h), alpha=alpha)
    data = dest / "data"
    dest.mkdir(parents=True, exist_ok=True)
    save_opencv_json(dest / "stereo_calib.json", rect.calib)
    convert = disparity_by_gather if method == "gather" else disparity_by_splat

    video, archive_path = folder / "data" / "rgb.mp4", folder / "data" / "scene_points.tar.gz"
    gaps, archive = FrameGaps(), None
    if use_video and video.is_file() != archive_path.is_file():
        present, absent = (video, archive_path) if video.is_file() else (archive_path, video)
        warnings.warn(f"{present} is there but {absent} is not: only the keyframe's own frame is converted "
                      "(pass --keyframe-only to say that is meant)", stacklevel=3)
    if use_video and video.is_file() and archive_path.is_file():
        archive = PointMapArchive(archive_path)
        gaps.header_frames = video_length(video)
        frames = _video_frames_with_points(video, archive, (h, w), gaps)
        total = len(archive.members)
    else:
        right_img = io.read_image(folder / "Right_Image.png")
        points = _check_points(io.read_tiff(folder / "left_depth_map.tiff"), (h, w), str(folder / "left_depth_map.tiff"))
        frames = iter([(0, left_img, right_img, points)])
        total = 1
    rows: list[tuple[int, float]] = []
    beyond_png = 0
    bar = tqdm(frames, total=min(total, max_frames or total), desc=f"dataset {src.dataset} keyframe {src.keyframe}",
               unit="frame", leave=False)
    try:
        for index, left, right, points in bar:
            name = f"{index:06d}.png"
            io.write_image(data / "left_rectified" / name, rect.rectify_left(left))
            io.write_image(data / "right_rectified" / name, rect.rectify_right(right))
            disp = convert(points, rect)
            # points a few mm from the lens (SCARED: z < f·B/512 ≈ 8 mm) are outliers beyond any
            # protocol's 0 < gt < 192; the PNG cannot hold them, so they are written unknown and counted
            too_far = disp > PNG_DISPARITY_LIMIT
            beyond_png += int(too_far.sum())
            disp[too_far] = 0.0
            io.write_disparity_png(data / "disparity" / name, disp, DISPARITY_SCALE)
            if original_depth:
                io.write_tiff(data / "depth_original" / f"{index:06d}.tiff",
                              np.where(_known(points), points[..., 2], 0.0).astype(np.float32))
            rows.append((index, float((disp > 0).mean())))
            if max_frames is not None and len(rows) >= max_frames:
                break
    finally:
        bar.close()
        if archive is not None:
            archive.close()
    complete = max_frames is None or len(rows) < max_frames
    for message in gaps.messages(video, archive_path) if complete else []:
        warnings.warn(message, stacklevel=3)
    if beyond_png:
        warnings.warn(f"{folder}: {beyond_png} GT pixel(s) had disparity > {PNG_DISPARITY_LIMIT:.2f} px (beyond "
                      "the ×128 PNG's range, points a few mm from the lens): written as unknown", stacklevel=3)
    (dest / "coverage.csv").write_text("frame,coverage\n" + "".join(f"{i:06d},{c:.6f}\n" for i, c in rows))
    return {"frames": float(len(rows)), "mean_coverage": float(np.mean([c for _, c in rows])) if rows else 0.0,
            "frames_without_points": float(len(gaps.without_points) if complete else 0),
            "pixels_beyond_png_range": float(beyond_png)}


def _video_frames_with_points(video: Path, archive: PointMapArchive, shape: tuple[int, int], gaps: FrameGaps
                              ) -> Iterator[tuple[int, np.ndarray, np.ndarray, np.ndarray]]:
    """(index, left, right, points) for every video frame with a point map; ``gaps`` records the rest."""
    wanted = set(archive.members)
    for index, frame in enumerate(video_frames(video)):
        gaps.frames_read = index + 1
        if index not in wanted:
            gaps.without_points.append(index)
            continue
        top, bottom = split_stereo_frame(frame, "stacked", f"{video} frame {index}")
        if top.shape[:2] != shape:
            raise io.DataFormatError(f"{video}: each view is {top.shape[:2]}, but Left_Image.png is {shape}")
        points = _check_points(archive.read(index), shape, f"{archive.path}[{archive.members[index].name}]")
        yield index, bgr_to_rgb01(top), bgr_to_rgb01(bottom), points
    gaps.maps_after_video = [i for i in archive.indices if i >= gaps.frames_read]


def scared_prepare(raw: Path, out: Path, alpha: float = 0.0, method: str = "gather", use_video: bool = True,
                   max_frames: int | None = None, original_depth: bool = False,
                   force: bool = False) -> dict[str, dict[str, float]]:
    """Convert every keyframe under ``raw`` into ``out`` (see the module docstring).

    Every keyframe's output folder is checked before any work starts: one left by an earlier
    run is refused unless ``force`` (which replaces it).
    """
    _check_max_frames(max_frames)
    keyframes = find_scared_keyframes(raw)
    if not force:
        for src in keyframes:
            claim_output(keyframe_output_dir(out, src.dataset, src.keyframe), False,
                         f"dataset {src.dataset} keyframe {src.keyframe}")
    summary = {}
    for src in tqdm(keyframes, desc="SCARED keyframes", unit="keyframe"):
        summary[f"dataset_{src.dataset}/keyframe_{src.keyframe}"] = prepare_scared_keyframe(
            src, out, alpha, method, use_video, max_frames, original_depth, force)
    _warn_leftover_staging(out)
    return summary


# ---------------------------------------------------------------------------------------------
# StereoMIS


def find_stereomis_sequences(raw: Path) -> list[tuple[Path, Path]]:
    """(video, ini) per sequence folder under ``raw`` (or ``raw`` itself)."""
    if not raw.is_dir():
        raise FileNotFoundError(f"{raw}: no such folder")
    folders = [raw] if (raw / "StereoCalibration.ini").is_file() else sorted(
        p.parent for p in raw.rglob("StereoCalibration.ini"))
    found = []
    for folder in folders:
        videos = sorted(p for p in folder.iterdir() if p.suffix.lower() in VIDEO_SUFFIXES)
        if len(videos) != 1:
            raise FileNotFoundError(f"{folder}: expected exactly one stacked stereo video "
                                    f"({', '.join(VIDEO_SUFFIXES)}) next to StereoCalibration.ini, found {len(videos)}")
        found.append((videos[0], folder / "StereoCalibration.ini"))
    _refuse_duplicates([(f"sequence {ini.parent.name}", ini.parent) for _, ini in found])
    if not found:
        raise FileNotFoundError(f"no StereoMIS sequences under {raw}: expected <sequence>/StereoCalibration.ini "
                                "with the sequence's stacked video beside it")
    return found


def stereomis_prepare(raw: Path, out: Path, every: int = 10, alpha: float = 0.0,
                      max_frames: int | None = None, layout: str = "stacked", force: bool = False) -> dict[str, int]:
    """Every ``every``-th frame of each sequence, split (``layout``) and rectified; {sequence: pairs}."""
    if every < 1:
        raise ValueError(f"--every must be >= 1, got {every}")
    if layout not in VIDEO_LAYOUTS:
        raise ValueError(f"--layout must be one of {', '.join(VIDEO_LAYOUTS)}, got {layout!r}")
    _check_max_frames(max_frames)
    sequences = find_stereomis_sequences(raw)
    if not force:
        for _, ini in sequences:
            claim_output(out / ini.parent.name, False, f"sequence {ini.parent.name}")
    summary = {}
    for video, ini in sequences:
        dest = out / ini.parent.name
        summary[ini.parent.name] = _into_fresh_folder(
            dest, force, f"sequence {ini.parent.name}",
            # called at once, inside this iteration: the loop variables are the current ones
            lambda work: _convert_sequence(video, ini, work, every, alpha, max_frames, layout))  # noqa: B023
    _warn_leftover_staging(out)
    return summary


def _convert_sequence(video: Path, ini: Path, dest: Path, every: int, alpha: float, max_frames: int | None,
                      layout: str) -> int:
    raw_calib = load_stereomis_ini(ini)
    rect: Rectification | None = None
    written, read = 0, 0
    total = video_length(video)
    with tqdm(total=total, desc=ini.parent.name, unit="frame", leave=False) as bar:
        for index, frame in enumerate(video_frames(video)):
            read = index + 1
            bar.update(1)
            if index % every:
                continue
            left, right = split_stereo_frame(frame, layout, f"{video} frame {index}")
            if rect is None:
                rect = _stereomis_rectification(raw_calib, left.shape[:2], ini, dest, alpha, layout)
            io.write_image(dest / "left" / f"{index:06d}.png", rect.rectify_left(bgr_to_rgb01(left)))
            io.write_image(dest / "right" / f"{index:06d}.png", rect.rectify_right(bgr_to_rgb01(right)))
            written += 1
            if max_frames is not None and written >= max_frames:
                return written
    if total > read:
        warnings.warn(f"{video}: its header claims {total} frames but only {read} could be decoded "
                      "(a truncated file?)", stacklevel=3)
    if not written:
        raise io.DataFormatError(f"{video}: no frame could be decoded")
    return written


def _stereomis_rectification(raw_calib: StereoCalibration, shape: tuple[int, ...], ini: Path, dest: Path,
                             alpha: float, layout: str) -> Rectification:
    h, w = shape[:2]
    if raw_calib.width is not None and (raw_calib.width, raw_calib.height) != (w, h):
        raise ValueError(f"{ini}: calibration is for {raw_calib.width}×{raw_calib.height} but each video view is "
                         f"{w}×{h} (--layout {layout}; is the video cut the other way?)")
    # without res_x/res_y, the principal points tell a wrong cut apart: a real camera's lies in
    # the middle half of its image, a view cut the wrong way halves one side and doubles the other
    for name in ("K1", "K2"):
        cx, cy = raw_calib.matrices[name][0, 2], raw_calib.matrices[name][1, 2]
        if not (w / 4 < cx < 3 * w / 4 and h / 4 < cy < 3 * h / 4):
            raise ValueError(f"{ini}: {name}'s principal point ({cx:g}, {cy:g}) is far from the centre of the "
                             f"{w}×{h} view that --layout {layout} cuts from the video: the layout or the "
                             "calibration is wrong")
    rect = stereo_rectify(raw_calib, size=(w, h), alpha=alpha)
    dest.mkdir(parents=True, exist_ok=True)
    save_opencv_json(dest / "stereo_calib.json", rect.calib)
    return rect
