"""``stereomamba demo``: the bundled model on a seeded procedural pair, scored against exact ground truth."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="demo_output", help="output folder (default ./demo_output)")
    parser.add_argument("--seed", type=int, default=2024, help="seed of the procedural pair (default 2024)")
    parser.add_argument("--size", default="256x512", help="pair size HxW (default 256x512)")
    parser.add_argument("--model", default="default", help="model name (default: the bundled weights)")
    parser.add_argument("--device", default="auto", help="auto, cpu or cuda")


def _error_map(pred, gt, valid, vmax: float = 8.0):  # type: ignore[no-untyped-def]
    """BGR error map |pred - gt| on a fixed 0..vmax px range; invalid pixels black."""
    import numpy as np

    from stereomamba.inference.outputs import colorize_disparity

    err = np.abs(pred - gt)
    # colorize_disparity treats <= 0 as invalid; shift so that a zero error keeps its colour
    shown = np.where(valid, np.minimum(err, vmax) + 1e-6, 0.0)
    return colorize_disparity(shown, vmax=vmax, colormap="inferno")


def run(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from stereomamba.data.synthetic import make_pair
    from stereomamba.inference.benchmark import parse_size
    from stereomamba.inference.outputs import (
        DepthCalibration,
        OutputOptions,
        colorize_disparity,
        write_frame_outputs,
        write_png,
    )
    from stereomamba.inference.predictor import Predictor, load_model_for_inference
    from stereomamba.metrics.disparity import disparity_metrics

    height, width = parse_size(args.size)
    if args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():  # found now, not after the prediction
        raise ValueError(f"--out {out} is a file; it must be a folder for the demo's outputs")
    t_start = time.perf_counter()
    model = load_model_for_inference(args.model)
    max_disp = float(model.config.max_disp)
    # keep the pair's disparities inside what the model covers, and matchable in a narrow pair
    pair = make_pair(height, width, seed=args.seed, max_disp=min(0.75 * max_disp, 0.5 * width))
    predictor = Predictor(model, device=args.device)
    # one untimed call at full size (the first builds kernels and grows the allocator's pools),
    # then the median of three timed ones: a single cold call reads several times slower
    predictor(pair.left, pair.right)
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        disp = predictor(pair.left, pair.right)
        times.append(time.perf_counter() - t0)
    t_pred = float(np.median(times))

    everywhere = disparity_metrics(disp, pair.disparity, max_disp=max_disp)
    visible = disparity_metrics(disp, pair.disparity, max_disp=max_disp, mask=~pair.occluded)
    # a nominal rig so the point cloud has metric units: fx = image width px, baseline 5 mm (endoscope-like)
    calib = DepthCalibration(fx=float(width), baseline=5.0)
    opts = OutputOptions(out_dir=out, vmax=max_disp, calib=calib, ply=True)
    written = write_frame_outputs(opts, "demo", disp, pair.left)
    images = {"left": pair.left, "right": pair.right}
    for name, img in images.items():
        path = out / f"demo_{name}.png"
        write_png(path, cv2.cvtColor((np.clip(img, 0, 1) * 255).round().astype(np.uint8), cv2.COLOR_RGB2BGR))
        written[name] = path
    written["gt_color"] = out / "demo_gt_color.png"
    write_png(written["gt_color"], colorize_disparity(pair.disparity, vmax=max_disp))
    written["error"] = out / "demo_error.png"
    valid = pair.disparity > 0
    write_png(written["error"], _error_map(disp, pair.disparity, valid))
    summary = {
        "model": args.model, "architecture": model.config.architecture, "size": [height, width], "seed": args.seed,
        "device": str(predictor.device), "predict_seconds": round(t_pred, 3), "predict_timing": "median of 3 after 1 warm-up",
        "all_pixels": {k: round(v, 4) for k, v in everywhere.items()},
        "non_occluded": {k: round(v, 4) for k, v in visible.items()},
        "files": {k: str(v) for k, v in written.items()},
    }
    (out / "demo_metrics.json").write_text(json.dumps(summary, indent=2) + "\n")
    params = sum(p.numel() for p in model.parameters())
    print(f"model {args.model} ({model.config.architecture}, {params:,} parameters) on a {height}x{width} procedural "
          f"pair (seed {args.seed})")
    print(f"EPE {everywhere['epe']:.3f} px, Bad3 {everywhere['bad3']:.2f} % (all pixels); "
          f"EPE {visible['epe']:.3f} px, Bad3 {visible['bad3']:.2f} % (non-occluded)")
    print(f"prediction {t_pred * 1000:.0f} ms on {predictor.device} (median of 3 after a warm-up); "
          f"total {time.perf_counter() - t_start:.1f} s")
    print(f"wrote {len(written) + 1} files to {out}/ (disparity PFM + 16-bit PNG, colour map 0-{max_disp:g} px, "
          "error map 0-8 px, point cloud PLY, demo_metrics.json)")
    return 0
