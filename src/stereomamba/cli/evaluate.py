"""``stereomamba evaluate``: a model on a dataset under a named protocol -> CSV, JSON, Markdown."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from .predict import add_model_arguments, build_predictor, check_onnx_flags


def configure(parser: argparse.ArgumentParser) -> None:
    add_model_arguments(parser, multiple=True)
    parser.add_argument("--dataset", required=True,
                        help="dataset layout name (auto, folder, middlebury, kitti, scared, synthetic, ...: "
                             "see stereomamba.data.dataset_names; auto recognises the layout)")
    parser.add_argument("--root", default=None, help="dataset root folder (not needed for synthetic)")
    parser.add_argument("--dataset-option", action="append", default=[], metavar="KEY=VALUE",
                        help="layout option, e.g. disparity_scale=256 or (synthetic) length=8 (repeatable)")
    parser.add_argument("--split", default=None, help="split of the dataset (layout specific)")
    from stereomamba.metrics.protocols import PROTOCOLS

    parser.add_argument("--protocol", default="disparity", choices=list(PROTOCOLS),
                        help="which evaluation protocol (docs/inference.md); default disparity")
    parser.add_argument("--out", required=True, help="output folder for per_image.csv, summary.json, summary.md")
    parser.add_argument("--force", action="store_true",
                        help="replace the reports of an earlier evaluate run in --out (only those files)")
    parser.add_argument("--gt-max-disp", type=float, default=192.0,
                        help="ground truth counts where 0 < gt < this (default 192)")
    parser.add_argument("--min-gt-fraction", type=float, default=0.1,
                        help="scared-paper, scared-challenge: skip frames with less GT than this fraction "
                             "(default 0.1)")
    parser.add_argument("--quantize-even", action="store_true",
                        help="photometric-paper: floor disparities to even integers like the authors")
    parser.add_argument("--limit", type=int, default=None, help="evaluate only the first N frames")


def run(args: argparse.Namespace) -> int:
    from stereomamba.config import parse_override
    from stereomamba.data import build_dataset
    from stereomamba.inference.evaluation import EvalOptions, comparison_markdown, evaluate, write_reports

    paths = [*args.weights, *args.onnx]
    named = dict(zip(paths, path_labels(paths, taken=set(args.model))))
    targets = [(name, name, None, None) for name in args.model] + [(named[w], None, w, None) for w in args.weights]
    targets += [(named[f], None, None, f) for f in args.onnx]
    if not targets:
        raise ValueError("give at least one --model NAME, --weights DIR or --onnx FILE")
    labels = [t[0] for t in targets]
    if len(set(labels)) != len(labels):
        raise ValueError(f"models to compare must have distinct names, got {labels}")
    opts = EvalOptions(args.protocol, args.gt_max_disp, args.min_gt_fraction, args.quantize_even, args.limit)
    if args.limit is not None and args.limit < 1:
        raise ValueError(f"--limit must be >= 1, got {args.limit}")
    if not args.gt_max_disp > 0:
        raise ValueError(f"--gt-max-disp must be > 0 (ground truth counts where 0 < gt < it), got {args.gt_max_disp}")
    if not 0 <= args.min_gt_fraction <= 1:
        raise ValueError(f"--min-gt-fraction must lie in [0, 1], got {args.min_gt_fraction}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():  # found now, not after every frame has been evaluated
        raise ValueError(f"--out {out} is a file; it must be a folder (for per_image.csv, summary.json, summary.md)")
    if args.quantize_even and args.protocol != "photometric-paper":
        raise ValueError("--quantize-even belongs to the photometric-paper protocol only")
    if args.onnx:  # before the first model's whole evaluation, not after it
        check_onnx_flags(args)
    _check_targets(targets)
    earlier = _earlier_reports(out, args.force, labels)
    options = dict(parse_override(item) for item in args.dataset_option)
    dataset = build_dataset(args.dataset, args.root, split=args.split, **options)
    summaries = {}
    for label, model_name, weights, onnx in targets:
        predictor = build_predictor(args, model_name, weights, onnx)
        if earlier:  # only now that the dataset and the first model have loaded
            _remove(earlier, out)
            earlier = []
        rows, summary = evaluate(predictor, dataset, opts)
        summary.update({"dataset": args.dataset, "dataset_description": getattr(dataset, "description", None),
                        "root": None if args.root is None else str(args.root),
                        "split": args.split, "model": model_name, "weights": weights, "onnx": onnx,
                        "device": predictor.device_name, "dtype": predictor.dtype_name, "scale": predictor.scale,
                        # the range the model searched (network pixels; options.max_disp is the GT cap)
                        "model_max_disp": predictor.config.max_disp,
                        "title": f"{label} on {args.dataset} ({args.protocol})"})
        # one model: reports straight in --out; several: one sub-folder each plus a comparison
        paths = write_reports(out if len(targets) == 1 else out / label, rows, summary)
        print(paths["markdown"].read_text(), end="")
        print(f"wrote {paths['csv']}, {paths['json']}, {paths['markdown']}")
        summaries[label] = summary
        del predictor
        if not summary["completed"]:  # interrupted by hand: the partial reports are written, stop here
            return 130
    if len(targets) > 1:
        table = comparison_markdown(summaries)
        (out / "comparison.md").write_text(table)
        print(table, end="")
        print(f"wrote {out / 'comparison.md'}")
    return 0


REPORT_FILES = ("per_image.csv", "summary.json", "summary.md")


def path_labels(paths: list[str], taken: set[str] = frozenset()) -> list[str]:  # type: ignore[assignment]
    """Short names for model folders / graphs that tell them apart: the last part of each path,
    with parent folders added (joined by '-') until no two are alike nor one of ``taken`` (the
    registered names also compared), and a run's ``checkpoints`` folder left out, so
    ``runs/a/checkpoints/best`` and ``runs/b/checkpoints/best`` become ``a-best`` and ``b-best``
    (sub-folder names of a comparison, and its table's rows)."""
    # absolute, but links not followed: a linked weights folder keeps the name it was given
    full = [Path(os.path.abspath(p)) for p in paths]
    parts = [[q for q in f.parts[1:] if q != "checkpoints"] or [str(p)] for f, p in zip(full, paths)]
    # a run's checkpoint says little without its run: best -> ft-best
    depth = [2 if f.parent.name == "checkpoints" and len(q) > 1 else 1 for f, q in zip(full, parts)]
    while True:
        labels = ["-".join(q[-d:]) for q, d in zip(parts, depth)]
        clashes = {label for label in labels if labels.count(label) > 1 or label in taken}
        grow = [i for i, label in enumerate(labels) if label in clashes and depth[i] < len(parts[i])]
        if not grow:
            return labels
        for i in grow:
            depth[i] += 1


def _remove(reports: list[Path], out: Path) -> None:
    for path in reports:
        path.unlink(missing_ok=True)
    for folder in {p.parent for p in reports} - {out}:
        if folder.is_dir() and not any(folder.iterdir()):
            folder.rmdir()


def _compared_models(comparison: Path) -> set[str]:
    """The model labels of a comparison.md that evaluate wrote (its table's first column)."""
    if not comparison.is_file():
        return set()
    try:
        lines = comparison.read_text().splitlines()
    except (UnicodeDecodeError, OSError):
        return set()
    if not any(line.startswith("| model | frames |") for line in lines):
        return set()  # not evaluate's table
    rows = [line for line in lines if line.startswith("| ") and not line.startswith(("| model |", "|---"))]
    return {row.split("|")[1].strip() for row in rows}


def _is_evaluation_summary(path: Path) -> bool:
    """Whether ``path`` is a summary.json that evaluate wrote (not another tool's of that name)."""
    if not path.is_file():
        return False
    try:
        data = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError, OSError):
        return False
    return isinstance(data, dict) and {"protocol", "metrics", "overall"} <= set(data)


def _earlier_reports(out: Path, force: bool, labels: list[str]) -> list[Path]:
    """The report files of an earlier evaluate run in ``out`` that this one would sit beside or
    overwrite: its reports at the top, or, for a comparison (comparison.md), its per-model
    sub-folders, and any sub-folder this run's models will write to. They would read as one
    evaluation, so they are refused unless ``force``, then returned for removal. Other files,
    other evaluations in sub-folders and symlinked folders are never touched."""
    if not out.is_dir():
        return []
    folders = [out] if _is_evaluation_summary(out / "summary.json") else []
    comparison = out / "comparison.md"
    compared = _compared_models(comparison)
    writes_into = set(labels) if len(labels) > 1 else set()
    for d in sorted(out.iterdir()):
        if d.is_dir() and not d.is_symlink() and _is_evaluation_summary(d / "summary.json") and (
                d.name in compared or d.name in writes_into):
            folders.append(d)
    found = [f / name for f in folders for name in REPORT_FILES if (f / name).exists()]
    if compared:  # evaluate's own table (another comparison.md is refused below, not replaced)
        found.append(comparison)
    # what this run writes must be free or an earlier evaluation's: never another tool's file, nor a
    # folder reached through a link (even with --force)
    targets = [out] if len(labels) == 1 else [out / label for label in labels]
    linked = [d for d in targets if d != out and d.is_symlink()]
    if linked:
        raise ValueError(f"{linked[0]} is a link: this run would write its reports through it; choose another --out")
    blocked = [d for d in targets if d.exists() and not d.is_dir()]
    if blocked:
        raise ValueError(f"{blocked[0]} is a file where this run writes a folder of reports; choose another --out")
    writes = [d / name for d in targets for name in REPORT_FILES] + ([comparison] if len(labels) > 1 else [])
    foreign = [p for p in writes if (p.exists() or p.is_symlink()) and p not in found]
    if foreign:
        raise FileExistsError(f"{foreign[0]} exists and is not a report of an earlier evaluation: this run would "
                              "overwrite it; choose another --out")
    if not found:
        return []
    if not force:
        raise FileExistsError(f"--out {out} holds the reports of an earlier evaluation ({found[0].relative_to(out)}"
                              f"{' and more' if len(found) > 1 else ''}): choose another folder, or --force to "
                              "replace them")
    in_the_way = [p for p in found if not p.is_file()]
    if in_the_way:
        raise ValueError(f"{in_the_way[0]} is not a file: remove it or choose another folder")
    return found


def _check_targets(targets: list[tuple[str, str | None, str | None, str | None]]) -> None:
    """Every model name, weights folder and graph is there before the first one's (long)
    evaluation, not found missing after it."""
    from stereomamba.checkpoint import read_config
    from stereomamba.engine.state import existing_model_dir
    from stereomamba.registry import get_entry

    for _, model_name, weights, onnx in targets:
        if model_name is not None:
            get_entry(model_name)
        if weights is not None:
            read_config(existing_model_dir(weights))  # also a run's checkpoints/best or latest
        if onnx is not None and not Path(onnx).is_file():
            raise FileNotFoundError(f"--onnx {onnx}: no such file")
