"""Compare a model with SGBM only where SGBM answers (non-occluded procedural pixels).

    python benchmarks/sgbm_confident_pixels.py --model default --count 20 --seed 2026 [--clean]
    python benchmarks/sgbm_confident_pixels.py --weights runs/NAME/checkpoints/best   # a candidate

`stereomamba evaluate` counts SGBM's holes as errors (the protocol); this script asks the other
question, how accurate each method is on the pixels SGBM is confident about, and prints SGBM's
density. The README's default-weights section quotes its output.
"""

from __future__ import annotations

import argparse

import numpy as np


def main() -> int:
    from tqdm import tqdm

    from stereomamba.data.synthetic import SyntheticStereo
    from stereomamba.inference.predictor import Predictor, load_model_for_inference

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="default")
    parser.add_argument("--weights", help="a model directory (our format) instead of --model")
    parser.add_argument("--count", type=int, default=20)
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--size", default="256x512", help="HxW")
    parser.add_argument("--max-disp", type=float, default=80.0)
    parser.add_argument("--clean", action="store_true", help="pairs without the photometric stage")
    parser.add_argument("--sgbm-range", type=int, default=96,
                        help="SGBM's search range (default 96, the bundled model's; it cannot match the "
                             "left range columns, so a larger one only adds holes)")
    args = parser.parse_args()
    height, width = (int(v) for v in args.size.split("x"))
    pairs = SyntheticStereo(height, width, length=args.count, seed=args.seed, max_disp=args.max_disp,
                            photometric=not args.clean)
    ours = args.weights or args.model
    names = (ours, "sgbm")
    candidate = load_model_for_inference(None if args.weights else args.model, weights=args.weights)
    predictors = {ours: Predictor(candidate, device="cpu"),
                  "sgbm": Predictor(load_model_for_inference("sgbm", max_disp=args.sgbm_range), device="cpu")}
    bad3: dict[str, list[float]] = {n: [] for n in names}
    epe: dict[str, list[float]] = {n: [] for n in names}
    density = []
    for sample in tqdm(pairs, desc="pairs", unit="pair"):
        left, right = (sample[k].permute(1, 2, 0).numpy() for k in ("left", "right"))
        gt, occluded = sample["disparity"].numpy(), sample["occluded"].numpy()
        preds = {n: p(left, right) for n, p in predictors.items()}
        answered = np.isfinite(preds["sgbm"]) & (preds["sgbm"] > 0)
        mask = answered & ~occluded & (gt > 0)
        density.append(float(answered.mean()))
        for n, pred in preds.items():
            err = np.abs(pred[mask] - gt[mask])
            bad3[n].append(float((err > 3).mean() * 100))
            epe[n].append(float(err.mean()))
    kind = "clean" if args.clean else "photometric"
    print(f"{args.count} {kind} pairs {args.size}, seed {args.seed}: sgbm answers on {100 * np.mean(density):.1f} % "
          "of the pixels; on the non-occluded ones among them:")
    for n in names:
        print(f"  {n}: Bad3 {np.mean(bad3[n]):.2f} %, EPE {np.mean(epe[n]):.3f} px")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
