"""The bundled model beside SGBM on the one real pair with ground truth that every machine has.

scikit-image (a dev dependency) ships Middlebury 2014's *Motorcycle* at 741x500 with its
ground-truth disparity (7-60 px, inf where unknown): ``skimage.data.stereo_motorcycle()``. This
script writes it as a Middlebury 2014 scene folder (``im0.png im1.png disp0GT.pfm``, nothing copied
into the project) and runs ``stereomamba evaluate --dataset middlebury`` on it, so the real-image
figures come through the same reader, protocol and reports as any other dataset:

    python benchmarks/real_pair_skimage.py            # default, sgbm, sgbm-filled, all searching 0-96 px
    python benchmarks/real_pair_skimage.py --weights runs/NAME/checkpoints/step_001000 --out eval/moto

Every model searches the same range (``--max-disp``, default 96: the bundled model's, and enough
for this pair's 60 px). SGBM's own default of 192 would leave the 192 left columns of a 741-pixel
image unmatched, which is not a fair comparison.

It also prints how accurate SGBM is on the pixels where it answers, and how dense it is, since the
protocol counts its holes as errors. One pair is a probe, not a benchmark: ../shared/data's pairs
(README) are the real table.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np


def write_motorcycle_scene(root: Path) -> Path:
    """scikit-image's Motorcycle pair as ``root/motorcycle/{im0.png, im1.png, disp0GT.pfm}``."""
    from skimage import data

    from stereomamba.data.io import write_image, write_pfm

    left, right, disparity = data.stereo_motorcycle()
    scene = root / "motorcycle"
    scene.mkdir(parents=True, exist_ok=True)
    write_image(scene / "im0.png", left)
    write_image(scene / "im1.png", right)
    write_pfm(scene / "disp0GT.pfm", disparity.astype(np.float32))  # inf where unknown, as Middlebury
    return scene


def sgbm_answered_pixels(scene: Path, max_disp: int) -> tuple[float, float, float]:
    """SGBM's density and its EPE / Bad3 on only the pixels it answers."""
    from stereomamba.data import build_dataset
    from stereomamba.inference.predictor import Predictor, load_model_for_inference

    sample = build_dataset("middlebury", scene.parent)[0]
    left, right = (sample[k].permute(1, 2, 0).numpy() for k in ("left", "right"))
    pred = Predictor(load_model_for_inference("sgbm", max_disp=max_disp), device="cpu")(left, right)
    valid = sample["valid"].numpy()
    answered = valid & np.isfinite(pred) & (pred > 0)
    err = np.abs(pred[answered] - sample["disparity"].numpy()[answered])
    return float(answered.sum() / valid.sum() * 100), float(err.mean()), float((err > 3).mean() * 100)


def main() -> int:
    from stereomamba.cli.main import main as cli

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", action="append", default=None,
                        help="model names (default: default, sgbm, sgbm-filled)")
    parser.add_argument("--max-disp", type=int, default=96, help="disparity range of every model (default 96)")
    parser.add_argument("--weights", action="append", default=[], help="model directories (our format) to add")
    parser.add_argument("--out", default=None, help="evaluation folder (default: a temporary one)")
    parser.add_argument("--force", action="store_true", help="replace an earlier evaluation in --out (evaluate's)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        scene = write_motorcycle_scene(Path(tmp) / "middlebury")
        out = Path(args.out) if args.out else Path(tmp) / "eval"
        argv = ["evaluate", "--dataset", "middlebury", "--root", str(scene.parent), "--out", str(out),
                "--max-disp", str(args.max_disp)]
        for name in args.model or ["default", "sgbm", "sgbm-filled"]:
            argv += ["--model", name]
        for weights in args.weights:
            argv += ["--weights", weights]
        if args.force:
            argv.append("--force")
        code = cli(argv)
        if code:  # the evaluation said why; a probe printed below it would read as its result
            return code
        density, epe, bad3 = sgbm_answered_pixels(scene, args.max_disp)
        print(f"sgbm answers on {density:.1f} % of the ground-truth pixels; there: EPE {epe:.2f} px, "
              f"Bad3 {bad3:.1f} %")
    return code


if __name__ == "__main__":
    raise SystemExit(main())
