"""``stereomamba data``: dataset tools.

Sub-actions: ``scared-prepare RAW OUT``, ``stereomis-prepare RAW OUT``, ``sceneflow-lists ROOT``,
``synthetic OUT --count N`` and ``inspect --dataset NAME --root DIR`` (load a named layout and
print what it found).
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from ..data.video import VIDEO_LAYOUTS


class _DefaultsShown(argparse.ArgumentDefaultsHelpFormatter):
    """Defaults in the help, except the empty ones ("(default: None)" says nothing)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        if action.default in (None, [], False, argparse.SUPPRESS) or action.required:
            return action.help or ""
        return super()._get_help_string(action) or ""

def configure(parser: argparse.ArgumentParser) -> None:
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)

    def action(name: str, help_text: str, example: str) -> argparse.ArgumentParser:
        return actions.add_parser(name, help=help_text, description=help_text, epilog=f"example: {example}",
                                  formatter_class=_DefaultsShown)

    p = action("scared-prepare", "rectify raw SCARED keyframes and project their GT to disparity",
               "stereomamba data scared-prepare /data/scared_raw /data/scared --original-depth")
    p.add_argument("raw", type=Path, help="root of dataset_N/keyframe_M/ folders (or one of them)")
    p.add_argument("out", type=Path, help="output root (test_data/, training_data/ are created)")
    p.add_argument("--alpha", type=float, default=0.0, help="stereoRectify free scaling (0: valid pixels only)")
    p.add_argument("--method", choices=("gather", "splat"), default="gather",
                   help="gather: exact per-ray lookup (default); splat: the community toolkit's rounding")
    p.add_argument("--keyframe-only", action="store_true", help="ignore data/rgb.mp4: only the keyframe images")
    p.add_argument("--max-frames", type=int, default=None, help="at most this many frames per keyframe")
    p.add_argument("--original-depth", action="store_true",
                   help="also write GT depth in the raw left camera (data/depth_original/*.tiff), which "
                        "the scared-challenge protocol needs (about 2-5 MB per frame)")
    p.add_argument("--force", action="store_true",
                   help="replace keyframe folders an earlier run left in OUT (each once its new conversion is complete)")

    p = action("stereomis-prepare", "split, rectify and subsample StereoMIS videos",
               "stereomamba data stereomis-prepare /data/StereoMIS /data/stereomis --every 10")
    p.add_argument("raw", type=Path, help="folder of sequences, each with a stacked video and StereoCalibration.ini")
    p.add_argument("out", type=Path, help="output root: <sequence>/{left,right}/%%06d.png + stereo_calib.json")
    p.add_argument("--every", type=int, default=10, help="keep every k-th frame (paper: 10)")
    p.add_argument("--alpha", type=float, default=0.0, help="stereoRectify free scaling (0: valid pixels only)")
    p.add_argument("--max-frames", type=int, default=None, help="at most this many kept frames per sequence")
    p.add_argument("--layout", choices=VIDEO_LAYOUTS, default="stacked",
                   help="how each video frame holds the two views (StereoMIS: left on top of right)")
    p.add_argument("--force", action="store_true",
                   help="replace sequence folders an earlier run left in OUT (each once its new conversion is complete)")

    p = action("sceneflow-lists", "write the paper's SceneFlow split lists from the folders",
               "stereomamba data sceneflow-lists /data/sceneflow --out lists/")
    p.add_argument("root", type=Path, help="folder holding FlyingThings3D/, Monkaa/, Driving/")
    p.add_argument("--out", type=Path, default=None, help="where to write (default: the package's data/splits/, in a source checkout only; an installed package needs --out)")
    p.add_argument("--pass", dest="render_pass", choices=("cleanpass", "finalpass"), default="cleanpass",
                   help="which rendering's frames the lists name (the paper: cleanpass)")
    p.add_argument("--force", action="store_true",
                   help="write the lists even where a split's count differs from the paper's (an incomplete copy)")

    p = action("synthetic", "write procedural pairs in the folder layout (PNG + PFM)",
               "stereomamba data synthetic pairs/ --count 100 --size 256x512 --max-disp 96")
    p.add_argument("out", type=Path, help="output folder: left/, right/, disparity/*.pfm, occlusion/")
    p.add_argument("--count", type=int, default=16, help="how many pairs")
    p.add_argument("--size", default="256x512", help="HxW")
    p.add_argument("--seed", type=int, default=0, help="pair i depends only on (seed, i)")
    p.add_argument("--max-disp", type=float, default=96.0, help="largest disparity in px")
    p.add_argument("--min-disp", type=float, default=1.0, help="smallest disparity in px")
    p.add_argument("--distribution", default="mixed", help="mixed, uniform, inverse-depth or near")
    p.add_argument("--clean", action="store_true", help="no photometric trouble (views agree exactly)")
    p.add_argument("--force", action="store_true", help="write into a non-empty OUT (its pairs are replaced)")

    p = action("inspect", "load a dataset by layout name and summarise it",
               "stereomamba data inspect --dataset auto --root my_pairs/ --samples 3")
    p.add_argument("--dataset", required=True, help="layout name (auto, folder, kitti, scared, ...)")
    p.add_argument("--root", default=None, help="dataset root folder (not needed for synthetic)")
    p.add_argument("--split", default=None, help="split of the dataset (layout specific)")
    p.add_argument("--samples", type=int, default=1, help="how many samples to read and describe")
    p.add_argument("--dataset-option", action="append", default=[], metavar="KEY=VALUE",
                   help="layout option, e.g. disparity_scale=256 (repeatable)")


def parse_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--size must look like HxW (e.g. 256x512), got {text!r}") from None
    if h < 8 or w < 8:
        raise ValueError(f"--size must be at least 8x8, got {text!r}")
    return h, w


def run(args: argparse.Namespace) -> int:
    return {"scared-prepare": _scared, "stereomis-prepare": _stereomis, "sceneflow-lists": _sceneflow,
            "synthetic": _synthetic, "inspect": _inspect}[args.action](args)


def _scared(args: argparse.Namespace) -> int:
    from ..data.prepare import scared_prepare

    summary = scared_prepare(args.raw, args.out, alpha=args.alpha, method=args.method,
                             use_video=not args.keyframe_only, max_frames=args.max_frames,
                             original_depth=args.original_depth, force=args.force)
    for name, info in summary.items():
        gaps = f", {int(info['frames_without_points'])} video frames without a point map" \
            if info["frames_without_points"] else ""
        print(f"{name}: {int(info['frames'])} frames, mean GT coverage {100 * info['mean_coverage']:.1f} %{gaps}")
    return 0


def _stereomis(args: argparse.Namespace) -> int:
    from ..data.prepare import stereomis_prepare

    for name, count in stereomis_prepare(args.raw, args.out, every=args.every, alpha=args.alpha,
                                         max_frames=args.max_frames, layout=args.layout,
                                         force=args.force).items():
        print(f"{name}: {count} pairs")
    return 0


def _packaged_splits_for_a_checkout() -> Path:
    """The package's own splits folder, as the default only in a source checkout (to commit the
    lists): in an installed package they would sit untracked in site-packages, outlive
    reinstalls and be picked up silently by every later SceneFlow dataset."""
    splits = Path(__file__).resolve().parents[1] / "data" / "splits"
    installed = any(part in ("site-packages", "dist-packages") for part in splits.parts)
    if installed or not os.access(splits, os.W_OK):
        raise ValueError(f"give --out DIR: the default, the package's {splits}, is for a source checkout; "
                         "then pass the list with --dataset-option list_file=DIR/sceneflow_cleanpass_train.txt")
    return splits


def _sceneflow(args: argparse.Namespace) -> int:
    from ..data.layouts import SCENEFLOW_PAPER_COUNTS, write_sceneflow_lists

    if args.force and args.out is None:
        raise ValueError("--force needs --out DIR: lists of an incomplete copy written into the package would be "
                         "used by every later SceneFlow run")
    out = args.out or _packaged_splits_for_a_checkout()
    counts = write_sceneflow_lists(args.root, out, args.render_pass, allow_incomplete=args.force)
    for split, by_subset in counts.items():
        n = sum(by_subset.values())
        note = "" if n == SCENEFLOW_PAPER_COUNTS[split] else f" (the paper has {SCENEFLOW_PAPER_COUNTS[split]})"
        parts = " + ".join(f"{subset} {count}" for subset, count in by_subset.items())
        print(f"{split}: {n} pairs{note} = {parts} -> {out / f'sceneflow_{args.render_pass}_{split}.txt'}")
    return 0


def _remove_earlier_pairs(out: Path) -> None:
    """--force: the pairs of an earlier ``data synthetic`` run (also one interrupted before it wrote
    ``synthetic.json``), so no stale pair outlives the new run; a folder that is not one of ours
    keeps its files, and symlinked sub-folders are refused rather than written through."""
    layout = (("left", ".png"), ("right", ".png"), ("disparity", ".pfm"), ("occlusion", ".png"))
    record = out / "synthetic.json"
    # ours: the record, or (a run interrupted before writing it) all four of its sub-folders
    if not (record.is_file() or all((out / sub).is_dir() for sub, _ in layout)):
        return
    linked = [sub for sub, _ in layout if (out / sub).is_symlink()]
    if linked:
        raise ValueError(f"{out}: {', '.join(linked)} is a symbolic link; --force does not write through links")
    for sub, suffix in layout:
        for path in (out / sub).glob(f"[0-9][0-9][0-9][0-9][0-9][0-9]{suffix}"):
            path.unlink()
    record.unlink(missing_ok=True)


def _synthetic(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from ..data import io
    from ..data.synthetic import check_parameters, make_pair

    if args.count < 1:
        raise ValueError(f"--count must be >= 1, got {args.count}")
    import numpy as np

    h, w = parse_size(args.size)
    check_parameters("synthetic", h, w, args.min_disp, args.max_disp, args.distribution, seed=args.seed)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out} is a file; OUT must be a folder")
    if out.is_dir() and any(out.iterdir()):
        if not args.force:
            raise FileExistsError(f"{out} is not empty: its files would be mixed with the new pairs (choose an "
                                  "empty folder, or --force to replace the pairs of an earlier run)")
        _remove_earlier_pairs(out)
    for i in tqdm(range(args.count), desc="synthetic pairs", unit="pair"):
        pair = make_pair(h, w, np.random.default_rng([args.seed, i]), args.max_disp, args.min_disp,
                         args.distribution, photometric=not args.clean)
        stem = f"{i:06d}"
        io.write_image(args.out / "left" / f"{stem}.png", pair.left)
        io.write_image(args.out / "right" / f"{stem}.png", pair.right)
        io.write_pfm(args.out / "disparity" / f"{stem}.pfm", pair.disparity)
        io.write_image(args.out / "occlusion" / f"{stem}.png", pair.occluded.astype(np.float32))
    meta = {"generator": "stereomamba.data.synthetic", "count": args.count, "size": [h, w], "seed": args.seed,
            "max_disp": args.max_disp, "min_disp": args.min_disp, "distribution": args.distribution,
            "photometric": not args.clean}
    (args.out / "synthetic.json").write_text(json.dumps(meta, indent=2))
    print(f"wrote {args.count} pairs to {args.out} (left/, right/, disparity/*.pfm, occlusion/)")
    return 0


def _inspect(args: argparse.Namespace) -> int:
    from ..config import parse_override
    from ..data import build_dataset

    options = dict(parse_override(item) for item in args.dataset_option)
    ds = build_dataset(args.dataset, args.root, split=args.split, **options)
    # the description names the layout 'auto' recognised and where it read it
    print(f"{getattr(ds, 'description', '') or args.dataset}: {len(ds)} pairs")
    for i in range(min(args.samples, len(ds))):
        s = ds[i]
        line = f"  {s['name']}: {tuple(s['left'].shape[1:])}"
        if "disparity" in s:
            d = s["disparity"][s["valid"]]
            line += (f", GT on {100 * float(s['valid'].float().mean()):.1f} % of pixels"
                     + (f", disparity {float(d.min()):.2f}..{float(d.max()):.2f}" if d.numel() else ""))
        if "calib" in s:
            line += f", fx {s['calib']['fx']:.2f}, baseline {s['calib']['baseline']:.3f}"
        print(line)
    return 0
