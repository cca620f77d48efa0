"""Stereo video frames: opening a video, reading it frame by frame, cutting a frame into two views.

Used by ``predict --video`` (:mod:`stereomamba.inference.sources`) and by the SCARED/StereoMIS
converters (:mod:`stereomamba.data.prepare`), so both cut frames the same way.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

VIDEO_LAYOUTS = ("stacked", "side-by-side")


def open_video(path: Path) -> cv2.VideoCapture:
    """An opened capture; a missing or unreadable file is an error naming it."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such video file")
    from .datasets import IMAGE_SUFFIXES

    if path.suffix.lower() in IMAGE_SUFFIXES:  # OpenCV would read it as a one-frame "video"
        raise ValueError(f"{path}: an image, not a video (a pair of images is given as LEFT RIGHT)")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise ValueError(f"{path}: OpenCV cannot open this video")
    return cap


def video_frames(path: Path) -> Iterator[np.ndarray]:
    """BGR uint8 frames in order, until the decoder stops."""
    cap = open_video(path)
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            yield frame
    finally:
        cap.release()


def video_header(path: Path) -> tuple[int, float | None]:
    """(frame count, frames per second) as the container's header claims them: a truncated file
    may hold fewer frames; some streams report 0 frames, or no rate (None)."""
    cap = open_video(path)
    try:
        return max(int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), 0), float(cap.get(cv2.CAP_PROP_FPS)) or None
    finally:
        cap.release()


def video_length(path: Path) -> int:
    """The frame count the container's header claims (a truncated file may hold fewer)."""
    return video_header(path)[0]


def bgr_to_rgb01(frame: np.ndarray) -> np.ndarray:
    """An OpenCV BGR uint8 frame as RGB float32 in [0, 1]."""
    return np.ascontiguousarray(frame[..., ::-1], dtype=np.float32) / 255.0


def split_stereo_frame(frame: np.ndarray, layout: str, where: str) -> tuple[np.ndarray, np.ndarray]:
    """Cut one frame holding both views: left on top (``stacked``) or on the left (``side-by-side``)."""
    h, w = frame.shape[:2]
    if layout == "stacked":
        if h % 2:
            raise ValueError(f"{where}: frame height {h} is odd, so it cannot hold two stacked views "
                             "(is it --layout side-by-side?)")
        return frame[: h // 2], frame[h // 2:]
    if layout == "side-by-side":
        if w % 2:
            raise ValueError(f"{where}: frame width {w} is odd, so it cannot hold two side-by-side views "
                             "(is it --layout stacked?)")
        return frame[:, : w // 2], frame[:, w // 2:]
    raise ValueError(f"--layout must be one of {', '.join(VIDEO_LAYOUTS)}, got {layout!r}")
