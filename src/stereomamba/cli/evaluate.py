"""``stereomamba evaluate``: a model on a dataset under a named protocol -> CSV, JSON, Markdown."""

from __future__ import annotations

import argparse
from pathlib import Path

from .predict import add_model_arguments, build_predictor


def configure(parser: argparse.ArgumentParser) -> None:
    add_model_arguments(parser)
    parser.add_argument("--dataset", required=True,
                        help="dataset layout name (folder, synthetic, scared, ...: see stereomamba.data.dataset_names)")
    parser.add_argument("--root", default=None, help="dataset root folder (not needed for synthetic)")
    parser.add_argument("--dataset-option", action="append", default=[], metavar="KEY=VALUE",
                        help="layout option, e.g. disparity_scale=256 or (synthetic) length=8 (repeatable)")
    parser.add_argument("--split", default=None, help="split of the dataset (layout specific)")
    parser.add_argument("--protocol", default="disparity",
                        choices=["disparity", "scared-paper", "photometric", "photometric-paper"],
                        help="which evaluation protocol (docs/inference.md); default disparity")
    parser.add_argument("--out", required=True, help="output folder for per_image.csv, summary.json, summary.md")
    parser.add_argument("--gt-max-disp", type=float, default=192.0,
                        help="ground truth counts where 0 < gt < this (default 192)")
    parser.add_argument("--min-gt-fraction", type=float, default=0.1,
                        help="scared-paper: skip frames with less GT than this fraction (default 0.1)")
    parser.add_argument("--quantize-even", action="store_true",
                        help="photometric-paper: floor disparities to even integers like the authors")
    parser.add_argument("--limit", type=int, default=None, help="evaluate only the first N frames")


def run(args: argparse.Namespace) -> int:
    from stereomamba.config import parse_override
    from stereomamba.data import build_dataset
    from stereomamba.inference.evaluation import EvalOptions, evaluate, write_reports

    opts = EvalOptions(args.protocol, args.gt_max_disp, args.min_gt_fraction, args.quantize_even, args.limit)
    if args.limit is not None and args.limit < 1:
        raise ValueError(f"--limit must be >= 1, got {args.limit}")
    options = dict(parse_override(item) for item in args.dataset_option)
    dataset = build_dataset(args.dataset, args.root, split=args.split, **options)
    predictor = build_predictor(args)
    rows, summary = evaluate(predictor, dataset, opts)
    summary.update({"dataset": args.dataset, "root": str(args.root), "split": args.split,
                    "model": args.model, "weights": args.weights, "device": str(predictor.device),
                    "dtype": predictor.dtype_name, "scale": predictor.scale,
                    "title": f"{args.model or args.weights} on {args.dataset} ({args.protocol})"})
    paths = write_reports(Path(args.out), rows, summary)
    print(paths["markdown"].read_text(), end="")
    print(f"wrote {paths['csv']}, {paths['json']}, {paths['markdown']}")
    return 0
