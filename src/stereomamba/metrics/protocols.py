"""Named evaluation protocols: per-frame metrics and their aggregation (data-and-protocols.md §4).

Every number this package prints comes from one of :data:`PROTOCOLS`, and its summary records
which one. Per-frame functions return a flat ``{metric: value}`` dict (or ``None`` for a frame
the protocol skips); :func:`summarize` averages them per group and overall.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING

import numpy as np

from .depth import depth_mae, disparity_depth_mae
from .disparity import as_float_map, disparity_metrics, fill_invalid_predictions
from .lpips_metric import LpipsDistance
from .photometric import (
    psnr,
    psnr_paper,
    quantize_even,
    reconstruct_left,
    ssim,
    ssim_global_paper,
    synthesize_right_paper,
    to_signed,
)

if TYPE_CHECKING:
    from ..geometry.calibration import StereoCalibration

PROTOCOLS = ("disparity", "scared-paper", "scared-challenge", "photometric", "photometric-paper")


def disparity_frame(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None,
                    max_disp: float = 192.0) -> dict[str, float] | None:
    """EPE / Bad-1,2,3,5 / D1 on ``0 < gt < max_disp`` (and ``mask``), or None when no pixel is
    there to score (all invalid, negative or beyond the range): a frame to skip, not a NaN row."""
    out = disparity_metrics(pred, gt, max_disp=max_disp, mask=mask)
    return out if out["valid_pixels"] > 0 else None


def scared_paper_frame(pred: np.ndarray, gt: np.ndarray, fx: float, baseline: float,
                       max_disp: float = 192.0, min_gt_fraction: float = 0.1) -> dict[str, float] | None:
    """One SCARED frame under the paper protocol, or None when under ``min_gt_fraction`` has GT.

    Depth = fx * B / d for prediction and GT; depth MAE over every pixel with gt > 0 (no upper
    bound); disparity metrics over 0 < gt < max_disp.
    """
    gt_map = as_float_map(gt, "ground truth")
    pred_map = fill_invalid_predictions(as_float_map(pred, "prediction"))
    with np.errstate(invalid="ignore"):
        has_gt = np.isfinite(gt_map) & (gt_map > 0)
    fraction = float(has_gt.mean())
    if fraction < min_gt_fraction:
        return None
    out = disparity_metrics(pred_map, gt_map, max_disp=max_disp)
    out["depth_mae"] = disparity_depth_mae(pred_map, gt_map, fx, baseline)
    out["gt_fraction"] = fraction
    return out


def scared_challenge_frame(pred: np.ndarray, depth_gt: np.ndarray, calib: StereoCalibration,
                           min_gt_fraction: float = 0.1) -> dict[str, float] | None:
    """One SCARED frame under the challenge protocol, or None when under ``min_gt_fraction`` of
    the raw image has GT.

    ``pred`` is the rectified left disparity; ``depth_gt`` the GT depth in the raw (unrectified)
    left camera (0 unknown). The prediction is mapped back to the raw camera
    (:func:`~stereomamba.geometry.depth_in_raw_left_frame`) and the depth MAE taken over every
    pixel with GT, including those whose ray leaves the rectified view (they read its nearest
    border pixel; ``outside_fraction`` says how many there were).
    """
    from ..geometry.rectify import depth_in_raw_left_frame

    gt = as_float_map(depth_gt, "ground-truth depth")
    with np.errstate(invalid="ignore"):
        has_gt = np.isfinite(gt) & (gt > 0)
    fraction = float(has_gt.mean())
    if fraction < min_gt_fraction:
        return None
    pred_map = fill_invalid_predictions(as_float_map(pred, "prediction"))
    depth, inside = depth_in_raw_left_frame(pred_map, calib, (gt.shape[1], gt.shape[0]))
    return {"depth_mae": depth_mae(depth, np.where(has_gt, gt, 0.0), has_gt), "gt_fraction": fraction,
            "outside_fraction": float((has_gt & ~inside).sum() / has_gt.sum())}


def photometric_frame(left: np.ndarray, right: np.ndarray, pred: np.ndarray,
                      lpips_fn: LpipsDistance | None = None) -> dict[str, float] | None:
    """Standard: left_hat = right(x - d), masked SSIM (windowed) and PSNR on [0, 1] images.

    Pixels whose source leaves the image are excluded from every mean (LPIPS: the mean of its
    per-pixel map over the valid pixels); before the windowed SSIM and LPIPS they are also copied
    from the target, so that they do not leak into the windows of their valid neighbours.
    None when no pixel is left to score (every source outside the image, or none beyond SSIM's
    border): the frame is then skipped by name, never averaged as a silent NaN.
    """
    disp = fill_invalid_predictions(as_float_map(pred, "prediction"))
    left_hat, inside = reconstruct_left(right, disp)
    left = np.asarray(left, dtype=np.float64)
    filled = np.where(inside[..., None], left_hat, left)
    out = {"ssim": ssim(filled, left, mask=inside), "psnr": psnr(left_hat, left, mask=inside),
           "valid_fraction": float(inside.mean())}
    if math.isnan(out["ssim"]) or math.isnan(out["psnr"]):
        return None
    if lpips_fn is not None:
        out["lpips"] = lpips_fn(to_signed(filled), to_signed(left), mask=inside)
    return out


def photometric_paper_frame(left: np.ndarray, right: np.ndarray, pred: np.ndarray, quantize: bool = False,
                            lpips_fn: LpipsDistance | None = None) -> dict[str, float]:
    """The authors' protocol: right_hat = left(x + d), no mask, [-1, 1] images, global SSIM."""
    disp = fill_invalid_predictions(as_float_map(pred, "prediction"))
    if quantize:
        disp = quantize_even(disp)
    right_hat = to_signed(synthesize_right_paper(left, disp))
    target = to_signed(right)
    out = {"ssim": ssim_global_paper(right_hat, target), "psnr": psnr_paper(right_hat, target)}
    if lpips_fn is not None:
        out["lpips"] = lpips_fn(right_hat[..., ::-1], target[..., ::-1])  # their LPIPS-VGG was fed BGR
    return out


# ---------------------------------------------------------------------------------------------
# grouping and aggregation

_KEYFRAME = re.compile(r"dataset_?(\d+)[/\\]keyframe_?(\d+)")


def group_of(name: str) -> str:
    """The group a frame is averaged in: ``dataset_N/keyframe_M`` when the name contains one
    (SCARED), else the folder part of the name ('' for a flat list)."""
    found = _KEYFRAME.search(name)
    if found:
        return f"dataset_{found.group(1)}/keyframe_{found.group(2)}"
    return name.replace("\\", "/").rpartition("/")[0]


def _mean(values: Iterable[float]) -> tuple[float, int]:
    """(mean of the finite values, how many were left out): NaN where a frame or group had no
    pixel to score, inf where PSNR compared identical images."""
    values = list(values)
    finite = [v for v in values if v is not None and math.isfinite(v)]
    if finite:
        return float(np.mean(finite)), len(values) - len(finite)
    # nothing finite: inf when every entry was a perfect PSNR, else nothing to average
    perfect = bool(values) and all(v == math.inf for v in values)
    return (math.inf if perfect else math.nan), 0 if perfect else len(values)


def _means(entries: Sequence[dict[str, object]], metrics: Sequence[str]) -> dict[str, object]:
    """Each metric's mean over ``entries`` (frames or group means) that have it, and under
    ``left_out`` how many entries a metric's mean leaves out as non-finite (only where any)."""
    out: dict[str, object] = {}
    left_out: dict[str, int] = {}
    for m in metrics:
        out[m], left_out[m] = _mean(float(e[m]) for e in entries if m in e)  # type: ignore[arg-type]
    left_out = {m: n for m, n in left_out.items() if n}
    return out | ({"left_out": left_out} if left_out else {})


def summarize(rows: Sequence[dict[str, object]], metrics: Sequence[str],
              overall: str = "images") -> dict[str, object]:
    """Per-group and overall means of ``metrics`` over ``rows`` (each with 'group').

    ``overall="images"`` averages every frame equally; ``overall="groups"`` is the unweighted mean
    of the group means (the SCARED paper protocol); ``overall="datasets"`` adds a ``datasets``
    level, each the unweighted mean of its keyframe means, and averages those (the SCARED
    challenge). Non-finite entries (NaN: no pixel to score; inf: PSNR of identical images) are
    left out of a mean, and counted per metric under that level's ``left_out``.
    """
    if overall not in ("images", "groups", "datasets"):
        raise ValueError(f"overall must be 'images', 'groups' or 'datasets', got {overall!r}")
    groups: dict[str, list[dict[str, object]]] = {}
    for row in rows:
        groups.setdefault(str(row.get("group", "")), []).append(row)
    per_group = {g: {"frames": len(members), **_means(members, metrics)} for g, members in sorted(groups.items())}
    out: dict[str, object] = {}
    if overall == "images":
        total = _means(rows, metrics)
    elif overall == "groups":
        total = _means(list(per_group.values()), metrics)
    else:
        per_dataset = _dataset_means(per_group, metrics)
        total = _means(list(per_dataset.values()), metrics)
        out["datasets"] = per_dataset
    return {"overall": {"frames": len(rows), "groups": len(per_group), **total},
            "overall_mean_over": overall, "groups": per_group, **out}


def dataset_of(group: str) -> str:
    """``dataset_N`` of a ``dataset_N/keyframe_M`` group (the group itself otherwise)."""
    return group.partition("/keyframe")[0]


def _dataset_means(per_group: dict[str, dict[str, float]], metrics: Sequence[str]) -> dict[str, dict[str, float]]:
    """Per dataset: the unweighted mean of its keyframe (group) means."""
    datasets: dict[str, list[dict[str, float]]] = {}
    for group, values in per_group.items():
        datasets.setdefault(dataset_of(group), []).append(values)
    return {name: {"keyframes": len(members), "frames": int(sum(v["frames"] for v in members)),
                   **_means(members, metrics)}
            for name, members in sorted(datasets.items())}
