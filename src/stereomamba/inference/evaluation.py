"""Run a predictor over a dataset under one named protocol; write CSV, JSON and Markdown.

Rows are per frame; the summary averages them per group (SCARED: per keyframe; otherwise the
folder part of the frame name) and overall (over frames; for ``scared-paper`` the unweighted
mean of the keyframe means; for ``scared-challenge`` the mean of the per-dataset means of keyframe
means). Frames a protocol skips are listed, with the reason, not averaged.
"""

from __future__ import annotations

import csv
import json
import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from ..geometry.calibration import StereoCalibration, calibration_field, depth_units, is_unrectified
from ..metrics import protocols as P
from ..metrics.depth import disparity_depth_mae
from ..metrics.disparity import INVALID_PREDICTION_POLICY, fill_invalid_predictions
from ..metrics.lpips_metric import LpipsDistance, load_lpips, lpips_unavailable_reason
from ..metrics.photometric import SSIM_WINDOW

DISPARITY_METRICS = ["epe", "bad1", "bad2", "bad3", "bad5", "d1"]
PHOTOMETRIC_METRICS = ["ssim", "psnr"]


@dataclass
class EvalOptions:
    protocol: str = "disparity"
    max_disp: float = 192.0  # ground-truth range that counts (0 < gt < max_disp)
    min_gt_fraction: float = 0.1  # scared-paper: frames with less GT are skipped
    quantize_even: bool = False  # photometric-paper: the authors' even-integer disparities
    limit: int | None = None

    def __post_init__(self) -> None:
        if self.protocol not in P.PROTOCOLS:
            raise ValueError(f"--protocol must be one of {', '.join(P.PROTOCOLS)}, got {self.protocol!r}")


def _calib_value(calib: Any, key: str) -> float | None:
    value = calibration_field(calib, key)
    return None if value is None else float(value)


def _depth_calibration(sample: dict[str, Any], protocol: str) -> tuple[float, float, float] | None:
    """(fx, baseline, doffs) for depth = fx * B / (d + doffs), None when the frame has no calibration.

    scared-paper follows the paper exactly: fx = P1[0,0] and B = |T_x| of the extrinsic ``T`` in
    stereo_calib.json (the rectified baseline |T| differs from it slightly), no doffs; a
    calibration without P1 or T is an error there rather than a silent substitute.
    """
    calib = sample.get("calib")
    if calib is None:
        return None
    fx, baseline = _calib_value(calib, "fx"), _calib_value(calib, "baseline")
    if fx is None or baseline is None:
        return None
    if protocol != "scared-paper":
        return fx, abs(baseline), _calib_value(calib, "doffs") or 0.0
    matrices = calibration_field(calib, "matrices") or {}
    missing = [k for k in ("P1", "T") if k not in matrices]
    if missing:
        source = f" ({calibration_field(calib, 'source')})" if calibration_field(calib, "source") else ""
        raise ValueError(f"frame {sample.get('name')!r}: the calibration{source} has no {' or '.join(missing)}; "
                         "scared-paper takes fx = P1[0,0] and B = |T_x| from stereo_calib.json (use --protocol "
                         "disparity for depth from the rectified baseline)")
    fx = float(np.asarray(matrices["P1"], dtype=np.float64).reshape(3, 4)[0, 0])
    baseline = float(np.asarray(matrices["T"], dtype=np.float64).ravel()[0])
    return fx, abs(baseline), 0.0


def _hwc(t: Any) -> np.ndarray:
    array = t.detach().cpu().numpy() if hasattr(t, "detach") else np.asarray(t)
    return np.ascontiguousarray(array.transpose(1, 2, 0), dtype=np.float32)


def _ground_truth(sample: dict[str, Any], protocol: str) -> tuple[np.ndarray, np.ndarray | None]:
    if "disparity" not in sample:
        raise ValueError(f"frame {sample.get('name')!r} has no ground-truth disparity, which protocol "
                         f"{protocol!r} needs (use --protocol photometric for data without GT)")
    gt = np.asarray(sample["disparity"], dtype=np.float64)
    valid = sample.get("valid")
    return gt, None if valid is None else np.asarray(valid, dtype=bool)


class FrameEvaluator:
    """Per-frame metrics for one protocol (LPIPS loaded once when it can run offline)."""

    def __init__(self, opts: EvalOptions) -> None:
        self.opts = opts
        self.depth_unit: str | None = None  # of the calibrations depth MAE was computed with ('' unstated)
        self.unrectified_frames = 0  # frames whose calibration describes the raw rig: no depth MAE
        self.lpips_fn: LpipsDistance | None = None
        self.lpips_status = "not part of this protocol"
        if opts.protocol.startswith("photometric"):
            net = "vgg" if opts.protocol == "photometric-paper" else "alex"
            reason = lpips_unavailable_reason(net)
            if reason is None:
                self.lpips_fn, self.lpips_status = load_lpips(net), f"computed (LPIPS-{net})"
            else:
                self.lpips_status = f"skipped: {reason}"

    @property
    def metric_names(self) -> list[str]:
        if self.opts.protocol.startswith("photometric"):
            return PHOTOMETRIC_METRICS + (["lpips"] if self.lpips_fn is not None else [])
        if self.opts.protocol == "scared-challenge":
            return ["depth_mae"]
        return DISPARITY_METRICS + ["depth_mae"]

    def __call__(self, sample: dict[str, Any], pred: np.ndarray) -> dict[str, float] | str:
        """Metrics, or the reason the frame is skipped."""
        protocol = self.opts.protocol
        if protocol == "photometric":
            scored = P.photometric_frame(_hwc(sample["left"]), _hwc(sample["right"]), pred, self.lpips_fn)
            return scored if scored is not None else (
                "no pixel to score: every source of right(x - d) lies outside the image, or no valid "
                f"pixel lies {(SSIM_WINDOW - 1) // 2} px or more from the border (SSIM's window)")
        if protocol == "photometric-paper":
            return P.photometric_paper_frame(_hwc(sample["left"]), _hwc(sample["right"]), pred,
                                             quantize=self.opts.quantize_even, lpips_fn=self.lpips_fn)
        if protocol == "scared-challenge":
            return self._scared_challenge(sample, pred)
        gt, valid = _ground_truth(sample, protocol)
        calib = _depth_calibration(sample, protocol)
        if protocol == "scared-paper":
            if calib is None:
                raise ValueError(f"frame {sample.get('name')!r} has no calibration (fx, baseline): the "
                                 "scared-paper protocol needs each keyframe's stereo_calib.json")
            self._depth_unit("mm")  # SCARED's calibrations and point maps are in mm
            out = P.scared_paper_frame(pred, gt, calib[0], calib[1], self.opts.max_disp, self.opts.min_gt_fraction)
            return out if out is not None else f"under {self.opts.min_gt_fraction:.0%} of pixels have GT"
        out = P.disparity_frame(pred, gt, mask=valid, max_disp=self.opts.max_disp)
        if out is None:
            return f"no ground-truth pixel with 0 < gt < {self.opts.max_disp:g}"
        if calib is not None and is_unrectified(sample["calib"]):
            # the raw left camera's fx and |T| are not the rectified pair's: no depth rather than a wrong one
            self.unrectified_frames += 1
        elif calib is not None:
            filled = fill_invalid_predictions(np.asarray(pred, dtype=np.float64))
            self._depth_unit(depth_units(sample["calib"]))
            out["depth_mae"] = disparity_depth_mae(filled, gt, *calib, mask=valid)
        return out

    def _depth_unit(self, unit: str) -> None:
        """Note a frame's depth unit; one that differs from the earlier frames' is an error at that
        frame (their depth MAE could not be averaged)."""
        if self.depth_unit is not None and unit != self.depth_unit:
            raise ValueError(f"its calibration gives depth in {unit or 'an unstated unit'}, the frames before it in "
                             f"{self.depth_unit or 'an unstated unit'}: their depth MAE cannot be averaged; "
                             "evaluate the datasets separately")
        self.depth_unit = unit

    def _scared_challenge(self, sample: dict[str, Any], pred: np.ndarray) -> dict[str, float] | str:
        name = sample.get("name")
        if "depth_original" not in sample:
            raise ValueError(f"frame {name!r} has no ground-truth depth in the raw left camera, which "
                             "scared-challenge needs: prepare the data with `stereomamba data scared-prepare "
                             "RAW OUT --original-depth` (data/depth_original/*.tiff)")
        calib = sample.get("calib")
        if calib is None:
            raise ValueError(f"frame {name!r} has no calibration: scared-challenge needs each keyframe's "
                             "stereo_calib.json (K1, D1, R1, P1, P2)")
        if isinstance(calib, dict):
            calib = StereoCalibration.from_dict(calib)
        self._depth_unit("mm")  # SCARED's calibrations and point maps are in mm
        out = P.scared_challenge_frame(pred, np.asarray(sample["depth_original"], dtype=np.float64), calib,
                                       self.opts.min_gt_fraction)
        return out if out is not None else f"under {self.opts.min_gt_fraction:.0%} of pixels have GT"


def evaluate(predictor: Callable[[np.ndarray, np.ndarray], np.ndarray], dataset: Sequence[dict[str, Any]],
             opts: EvalOptions, progress: bool = True) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """(per-frame rows, summary) of ``predictor`` over ``dataset`` under ``opts.protocol``."""
    frame_eval = FrameEvaluator(opts)
    count = len(dataset) if opts.limit is None else min(len(dataset), opts.limit)
    rows: list[dict[str, Any]] = []
    interrupted = False
    try:
        for index in tqdm(range(count), desc=f"evaluate ({opts.protocol})", unit="frame", disable=not progress):
            rows.append(_evaluate_frame(predictor, frame_eval, dataset[index], index))
    except KeyboardInterrupt:
        # a long evaluation (SCARED's 5,909 frames) stopped by hand still reports what it measured
        if not rows:
            raise
        interrupted = True
        warnings.warn(f"interrupted after {len(rows)} of {count} frames: the reports cover those only",
                      stacklevel=2)
    kept = [r for r in rows if "skipped" not in r]
    if not kept:
        raise RuntimeError(f"no frame could be evaluated under {opts.protocol!r} "
                           f"({len(rows)} skipped, e.g. {rows[0]['skipped'] if rows else 'empty dataset'})")
    metrics = [m for m in frame_eval.metric_names if any(m in r for r in kept)]
    # a group (SCARED keyframe) whose every frame was skipped is absent from the group means:
    # say so, since scared-paper's overall is meant to be the mean of all its keyframes
    empty_groups = sorted({r["group"] for r in rows} - {r["group"] for r in kept})
    if empty_groups:
        warnings.warn(f"{len(empty_groups)} group(s) had every frame skipped and are left out of the means: "
                      f"{', '.join(empty_groups)}", stacklevel=2)
    if frame_eval.unrectified_frames:
        warnings.warn(f"{frame_eval.unrectified_frames} frame(s) have the calibration of an unrectified rig (K1 D1 "
                      "K2 D2 R T, no P1/P2): no depth MAE for them, since the raw camera's fx and |T| do not turn a "
                      "rectified disparity into depth (give the rectified stereo_calib.json)", stacklevel=2)
    overall = {"scared-paper": "groups", "scared-challenge": "datasets"}.get(opts.protocol, "images")
    summary = P.summarize(kept, metrics, overall=overall)
    _warn_left_out(summary, overall)
    summary.update({
        "protocol": opts.protocol, "options": asdict(opts), "metrics": metrics,
        "depth_unit": frame_eval.depth_unit, "frames_with_unrectified_calibration": frame_eval.unrectified_frames,
        "frames_evaluated": len(kept), "frames_skipped": len(rows) - len(kept),
        "skipped": [{"name": r["name"], "reason": r["skipped"]} for r in rows if "skipped" in r],
        "groups_without_evaluated_frames": empty_groups,
        "lpips": frame_eval.lpips_status, "invalid_predictions": INVALID_PREDICTION_POLICY,
        "seconds_per_frame": float(np.mean([r["seconds"] for r in rows])),
        "completed": not interrupted, "frames_in_dataset": count,
    })
    return rows, summary


def _warn_left_out(summary: dict[str, Any], overall: str) -> None:
    """Say which means average fewer entries than the summary's counts suggest: frames within
    groups, groups within datasets, and the overall's own entries."""
    levels = [("frame(s) in the group means", [g.get("left_out", {}) for g in summary["groups"].values()])]
    if overall == "datasets":
        levels.append(("keyframe(s) in the dataset means", [d.get("left_out", {}) for d in summary["datasets"].values()]))
    if overall != "images":
        levels.append(({"groups": "group(s)", "datasets": "dataset(s)"}[overall] + " in the overall means",
                       [summary["overall"].get("left_out", {})]))
    parts = []
    for what, counts in levels:
        total: dict[str, int] = {}
        for left_out in counts:
            for m, n in left_out.items():
                total[m] = total.get(m, 0) + n
        if total:
            parts.append(f"{what} ({', '.join(f'{m}: {n}' for m, n in total.items())})")
    if parts:
        warnings.warn(f"means leave out entries without a finite value: {'; '.join(parts)}. NaN where no pixel could "
                      "be scored (e.g. every GT pixel outside 0 < gt < max_disp), inf for PSNR of identical images; "
                      "counted under each level's left_out in summary.json", stacklevel=3)


def strict_json_value(value: Any) -> Any:
    """``value`` with NaN as null and ±inf as "inf" / "-inf": strict JSON parsers refuse NaN and
    Infinity, and a perfect PSNR is not "nothing to average"."""
    if isinstance(value, float):
        return value if math.isfinite(value) else (None if math.isnan(value) else ("inf" if value > 0 else "-inf"))
    if isinstance(value, dict):
        return {k: strict_json_value(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json_value(v) for v in value]
    return value


def _evaluate_frame(predictor: Callable[[np.ndarray, np.ndarray], np.ndarray], frame_eval: FrameEvaluator,
                    sample: dict[str, Any], index: int) -> dict[str, Any]:
    """One per-image row (metrics, or the reason the frame is skipped); a bad frame's error names it."""
    name = str(sample.get("name", index))
    start = time.perf_counter()
    try:
        pred = predictor(_hwc(sample["left"]), _hwc(sample["right"]))
        seconds = time.perf_counter() - start
        result = frame_eval(sample, pred)
    except ValueError as e:
        if repr(name) in str(e):  # the message names the frame already
            raise
        raise ValueError(f"frame {name!r}: {e}") from e
    row: dict[str, Any] = {"name": name, "group": str(sample.get("group") or P.group_of(name)), "seconds": seconds}
    if isinstance(result, str):
        row["skipped"] = result
    else:
        row.update(result)
    return row


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.4f}"
    return str(value)


def write_reports(out_dir: Path, rows: list[dict[str, Any]], summary: dict[str, Any]) -> dict[str, Path]:
    """``per_image.csv``, ``summary.json`` and ``summary.md`` under ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    metrics = list(summary["metrics"])
    columns = ["name", "group", *metrics, *[k for k in ("valid_pixels", "gt_fraction", "outside_fraction",
                                                        "valid_fraction")
                                            if any(k in r for r in rows)], "seconds", "skipped", "protocol"]
    paths = {"csv": out_dir / "per_image.csv", "json": out_dir / "summary.json", "markdown": out_dir / "summary.md"}
    # summary.json first: it is what marks the folder as an evaluation's (evaluate --force), also
    # after a run stopped between the files
    # NaN / inf (a metric no frame could score) become null: strict JSON parsers refuse them
    paths["json"].write_text(json.dumps(strict_json_value(summary), indent=2, allow_nan=False) + "\n")
    with paths["csv"].open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        for r in rows:
            # every row names its protocol: photometric and photometric-paper share column names
            # whose numbers are not comparable
            writer.writerow({k: r.get(k, "") for k in columns} | {"protocol": summary["protocol"]})
    paths["markdown"].write_text(markdown_summary(summary))
    return paths


_MEAN_OVER = {"groups": "unweighted mean of group means", "images": "mean over frames",
              "datasets": "mean of the dataset means, each the unweighted mean of its keyframe means"}


def _header(metric: str, summary: dict[str, Any]) -> str:
    unit = summary.get("depth_unit") if metric == "depth_mae" else None
    return f"{metric} ({unit})" if unit else metric


def markdown_summary(summary: dict[str, Any]) -> str:
    metrics = list(summary["metrics"])
    title = summary.get("title") or f"protocol {summary['protocol']}"
    over = _MEAN_OVER[summary["overall_mean_over"]]
    incomplete = "" if summary.get("completed", True) else (
        f"**Incomplete: interrupted after {summary['frames_evaluated'] + summary['frames_skipped']} of "
        f"{summary['frames_in_dataset']} frames.** ")
    lines = [f"### {title}", "",
             f"{incomplete}Overall = {over}; {summary['frames_evaluated']} frame(s) evaluated, "
             f"{summary['frames_skipped']} skipped. LPIPS: {summary['lpips']}. "
             f"Invalid predictions: {summary['invalid_predictions']}.", "",
             "| group | frames | " + " | ".join(_header(m, summary) for m in metrics) + " |",
             "|---|---:|" + "---:|" * len(metrics)]
    rows = [("**overall**", summary["overall"])]
    rows += [(f"*{name}*", values) for name, values in summary.get("datasets", {}).items()]
    if len(summary["groups"]) > 1 or "" not in summary["groups"]:
        rows += list(summary["groups"].items())
    for name, values in rows:
        lines.append(f"| {name or '(root)'} | {values['frames']} | " + " | ".join(_fmt(values[m]) for m in metrics) + " |")
    return "\n".join(lines) + "\n"


def comparison_markdown(summaries: dict[str, dict[str, Any]]) -> str:
    """Overall metrics of several models on one dataset and protocol, one row per model."""
    first = next(iter(summaries.values()))
    metrics = list(dict.fromkeys(m for s in summaries.values() for m in s["metrics"]))
    lines = [f"### {first['protocol']} on {first.get('dataset', '?')}: models side by side", "",
             f"Overall values ({_MEAN_OVER[first['overall_mean_over']]}); "
             f"invalid predictions: {first['invalid_predictions']}.", "",
             "| model | frames | " + " | ".join(_header(m, first) for m in metrics) + " |",
             "|---|---:|" + "---:|" * len(metrics)]
    for label, s in summaries.items():
        values = s["overall"]
        lines.append(f"| {label} | {s['frames_evaluated']} | "
                     + " | ".join(_fmt(values.get(m, float("nan"))) for m in metrics) + " |")
    return "\n".join(lines) + "\n"
