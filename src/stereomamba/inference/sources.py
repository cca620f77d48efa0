"""Where stereo pairs come from: one pair of files, two folders, one stereo video or two videos.

Every source is an iterable of :class:`StereoFrame` (RGB float32 H x W x 3 in [0, 1]) with a
length for the progress bar; unreadable inputs raise with the file named.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..data.datasets import IMAGE_SUFFIXES
from ..data.video import (
    VIDEO_LAYOUTS,
    bgr_to_rgb01,
    open_video,
    split_stereo_frame,
    video_frames,
    video_header,
)

__all__ = ["VIDEO_LAYOUTS", "PairSource", "StereoFrame", "StereoVideoSource", "TwoVideoSource", "folder_pairs",
           "single_pair", "split_stereo_frame"]

@dataclass
class StereoFrame:
    name: str
    left: np.ndarray
    right: np.ndarray


class PairSource:
    """Explicit (left, right) file pairs, read lazily."""

    def __init__(self, pairs: list[tuple[Path, Path]], names: list[str]) -> None:
        self.pairs, self.names = pairs, names
        self.fps: float | None = None

    def __len__(self) -> int:
        return len(self.pairs)

    def __iter__(self) -> Iterator[StereoFrame]:
        from ..data.io import read_image

        for (lp, rp), name in zip(self.pairs, self.names):
            yield StereoFrame(name, read_image(lp), read_image(rp))


def single_pair(left: str | Path, right: str | Path) -> PairSource:
    left, right = Path(left), Path(right)
    for p in (left, right):
        if not p.is_file():
            raise FileNotFoundError(f"{p}: a folder, not an image (folders of pairs: --left-dir/--right-dir)"
                                    if p.is_dir() else f"{p}: no such image file")
    return PairSource([(left, right)], [left.stem])


def _images_in(folder: Path) -> dict[str, Path]:
    """{stem: image} of a folder (see :func:`stereomamba.data.datasets.images_in`)."""
    from ..data.datasets import images_in

    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: not a directory")
    return {p.stem: p for p in images_in(folder)}


def folder_pairs(left_dir: str | Path, right_dir: str | Path) -> PairSource:
    """Images matched by file stem; a stem present on one side only is an error (naming it)."""
    lefts, rights = _images_in(Path(left_dir)), _images_in(Path(right_dir))
    if not lefts:
        raise FileNotFoundError(f"{left_dir}: no images ({', '.join(IMAGE_SUFFIXES)})")
    only_left, only_right = sorted(set(lefts) - set(rights)), sorted(set(rights) - set(lefts))
    if only_left or only_right:
        raise ValueError(f"left and right folders do not match: only in {left_dir}: {only_left[:5]}, "
                         f"only in {right_dir}: {only_right[:5]}")
    stems = list(lefts)  # natural order: frame 2 before frame 10 (a --save-video is in order)
    return PairSource([(lefts[s], rights[s]) for s in stems], stems)


class StereoVideoSource:
    """One video whose frames hold both views."""

    def __init__(self, path: str | Path, layout: str) -> None:
        if layout not in VIDEO_LAYOUTS:
            raise ValueError(f"--layout must be one of {', '.join(VIDEO_LAYOUTS)}, got {layout!r}")
        self.path, self.layout = Path(path), layout
        self.frames, self.fps = video_header(self.path)

    def __len__(self) -> int:
        return self.frames

    def __iter__(self) -> Iterator[StereoFrame]:
        for index, frame in enumerate(video_frames(self.path)):
            left, right = split_stereo_frame(frame, self.layout, f"{self.path} frame {index}")
            yield StereoFrame(f"frame_{index:06d}", bgr_to_rgb01(left), bgr_to_rgb01(right))


class TwoVideoSource:
    """A left video and a right video, frame by frame; they must have the same length and frame
    rate (frame i of each must be taken at the same time). Headers that already disagree are
    refused before any frame is read, unless only the first ``max_frames`` are wanted and both
    have them."""

    def __init__(self, left: str | Path, right: str | Path, max_frames: int | None = None) -> None:
        self.left, self.right = Path(left), Path(right)
        (left_frames, self.fps), (right_frames, right_fps) = video_header(self.left), video_header(self.right)
        if self.fps and right_fps and abs(self.fps - right_fps) > 0.01 * max(self.fps, right_fps):
            raise ValueError(f"{self.left} runs at {self.fps:g} fps but {self.right} at {right_fps:g} fps: their frames "
                             "are not simultaneous (resample one of them first)")
        # 0: a container that does not say; then only the end of the frames tells. Some containers
        # estimate the count (from duration and rate): a frame or 1 % apart is left to that check
        counted = left_frames and right_frames
        apart = abs(left_frames - right_frames) > max(1, 0.01 * max(left_frames, right_frames))
        if counted and apart and (max_frames is None or max_frames > min(left_frames, right_frames)):
            raise ValueError(f"{self.left} has {left_frames} frames but {self.right} {right_frames}: the two videos must "
                             "have the same number of frames (or give --max-frames within the shorter one)")
        self.frames = min(left_frames, right_frames)

    def __len__(self) -> int:
        return self.frames

    def __iter__(self) -> Iterator[StereoFrame]:
        cl, cr = open_video(self.left), open_video(self.right)
        try:
            index = 0
            while True:
                ok_l, fl = cl.read()
                ok_r, fr = cr.read()
                if ok_l != ok_r:
                    shorter = self.left if not ok_l else self.right
                    raise ValueError(f"{shorter} ends at frame {index} but the other video goes on: "
                                     "the two videos must have the same number of frames")
                if not ok_l:
                    break
                yield StereoFrame(f"frame_{index:06d}", bgr_to_rgb01(fl), bgr_to_rgb01(fr))
                index += 1
        finally:
            cl.release()
            cr.release()
