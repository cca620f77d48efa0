"""``stereomamba predict``: disparity (and depth, point clouds, a colour video) for pairs, folders or video."""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import time
import warnings
from pathlib import Path


def add_model_arguments(parser: argparse.ArgumentParser, multiple: bool = False) -> None:
    """--model/--weights and the run settings shared by predict, evaluate (``multiple``: repeatable)."""
    if multiple:
        parser.add_argument("--model", action="append", default=[],
                            help="registered model name (repeatable: models are compared side by side)")
        parser.add_argument("--weights", action="append", default=[],
                            help="model directory in our format (repeatable)")
        parser.add_argument("--onnx", action="append", default=[],
                            help="a file written by `stereomamba export`, run on onnxruntime (repeatable)")
    else:
        which = parser.add_mutually_exclusive_group(required=True)
        which.add_argument("--model", help="registered model name (see `stereomamba models`), e.g. sgbm")
        which.add_argument("--weights", help="model directory in our format (weights.safetensors + config.json)")
        which.add_argument("--onnx", help="a file written by `stereomamba export`, run on onnxruntime "
                           "(inputs are resized to its fixed size and the disparity mapped back)")
    parser.add_argument("--model-set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a model config field, e.g. sgbm_block_size=7 (repeatable)")
    parser.add_argument("--device", default="auto", help="cpu, cuda, cuda:1 or auto (default)")
    parser.add_argument("--dtype", default="float32", help="float32, bf16 or fp16 (autocast)")
    parser.add_argument("--max-disp", type=int, default=None,
                        help="disparity range of the cost volume at network resolution (memory)")
    parser.add_argument("--scale", type=float, default=1.0,
                        help="run the network on images resized by this factor (memory); disparity is mapped back")


def build_predictor(args: argparse.Namespace, model_name: str | None = None,
                    weights: str | None = None, onnx: str | None = None):  # type: ignore[no-untyped-def]
    """The Predictor for ``model_name``/``weights``/``onnx`` (default: ``args.model``/``args.weights``/
    ``args.onnx``)."""
    from stereomamba.config import parse_override
    from stereomamba.inference.predictor import Predictor, load_model_for_inference

    if onnx is None and model_name is None and weights is None and isinstance(getattr(args, "onnx", None), str):
        onnx = args.onnx
    if onnx is not None:
        return _onnx_predictor(args, onnx)
    if model_name is None and weights is None:
        model_name, weights = args.model, args.weights
    overrides = dict(parse_override(item) for item in args.model_set)
    model = load_model_for_inference(model_name, weights, max_disp=args.max_disp, overrides=overrides)
    return Predictor(model, device=args.device, dtype=args.dtype, scale=args.scale)


def check_onnx_flags(args: argparse.Namespace) -> None:
    """An exported graph fixes size, disparity range and precision: the flags that would change
    them are refused rather than ignored (evaluate checks before its first model runs)."""
    fixed = {"--max-disp": args.max_disp is not None, "--model-set": bool(args.model_set),
             "--dtype": args.dtype not in ("float32", "fp32")}
    refused = [flag for flag, given in fixed.items() if given]
    if refused:
        raise ValueError(f"{', '.join(refused)} cannot change an exported graph (its size, disparity range and "
                         "precision were fixed at export): export again with the settings you want")


def _onnx_predictor(args: argparse.Namespace, path: str):  # type: ignore[no-untyped-def]
    """The Predictor of an exported graph; --device picks onnxruntime's provider."""
    from stereomamba.export import OnnxStereoModel, providers_for
    from stereomamba.inference.predictor import Predictor

    check_onnx_flags(args)
    model = OnnxStereoModel(path, providers=providers_for(args.device))
    # the graph takes and returns CPU arrays whichever provider runs it
    return Predictor(model, device="cpu", dtype="float32", scale=args.scale)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("left", nargs="?", help="left image (with RIGHT)")
    parser.add_argument("right", nargs="?", help="right image")
    parser.add_argument("--left-dir", help="folder of left images (matched to --right-dir by file name)")
    parser.add_argument("--right-dir", help="folder of right images")
    parser.add_argument("--video", help="one stereo video holding both views per frame (see --layout)")
    parser.add_argument("--layout", choices=["stacked", "side-by-side"], default=None,
                        help="--video layout: left on top (stacked, default) or left half (side-by-side)")
    parser.add_argument("--left-video", help="left-view video (with --right-video)")
    parser.add_argument("--right-video", help="right-view video")
    parser.add_argument("--max-frames", type=int, default=None, help="stop after this many pairs/frames")
    add_model_arguments(parser)
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--force", action="store_true",
                        help="replace the files of an earlier predict run in --out (its predict.json lists them)")
    parser.add_argument("--save-numpy", action="store_true", help="write float .npy instead of .pfm")
    parser.add_argument("--vmax", type=float, default=None,
                        help="top of the fixed colour range in px (default: the disparity range searched)")
    parser.add_argument("--colormap", default="turbo", help="turbo (default), jet, magma, inferno, viridis, gray")
    parser.add_argument("--png-scale", type=float, default=None,
                        help="uint16 PNG stores disparity x this (default 256, lowered if the range needs it)")
    parser.add_argument("--depth-png-scale", type=float, default=None,
                        help="uint16 depth PNG stores depth x this (default: the largest power of two that holds "
                             "the depth of a 1 px disparity)")
    parser.add_argument("--calib", help="calibration for depth: stereo_calib.json, Middlebury calib.txt, "
                                        "OpenCV YAML or StereoMIS .ini")
    parser.add_argument("--fx", type=float, help="rectified focal length in px (instead of --calib)")
    parser.add_argument("--baseline", type=float, help="baseline (depth comes out in its unit, e.g. mm)")
    parser.add_argument("--cx", type=float, help="principal point x for --ply (default: image centre)")
    parser.add_argument("--cy", type=float, help="principal point y for --ply (default: image centre)")
    parser.add_argument("--doffs", type=float, default=0.0, help="x-difference of principal points (Middlebury)")
    parser.add_argument("--ply", action="store_true", help="also write a coloured PLY point cloud per frame")
    parser.add_argument("--save-video", action="store_true", help="also write the colourised disparity as mp4")


def _check_output_arguments(args: argparse.Namespace) -> None:
    """Before any model is built or folder written: the output settings that cannot work."""
    from stereomamba.inference.outputs import COLORMAPS

    if args.max_frames is not None and args.max_frames < 1:
        raise ValueError(f"--max-frames must be >= 1, got {args.max_frames}")
    for flag, value in (("--png-scale", args.png_scale), ("--depth-png-scale", args.depth_png_scale)):
        if value is not None and not (math.isfinite(value) and value > 0):  # NaN passes "<= 0"
            raise ValueError(f"{flag} must be a positive number, got {value}")
    if args.vmax is not None and not (math.isfinite(args.vmax) and args.vmax > 0):
        raise ValueError(f"--vmax must be a positive number (the top of the colour range in px), got {args.vmax}")
    if args.colormap not in COLORMAPS:
        raise ValueError(f"--colormap must be one of {', '.join(COLORMAPS)}, got {args.colormap!r}")


def _source(args: argparse.Namespace):  # type: ignore[no-untyped-def]
    from stereomamba.inference import sources

    chosen = [name for name, given in (("LEFT RIGHT", args.left or args.right),
                                       ("--left-dir/--right-dir", args.left_dir or args.right_dir),
                                       ("--video", args.video),
                                       ("--left-video/--right-video", args.left_video or args.right_video)) if given]
    if len(chosen) != 1:
        raise ValueError("give exactly one input: LEFT RIGHT, --left-dir/--right-dir, --video or "
                         f"--left-video/--right-video (got {', '.join(chosen) or 'none'})")
    if args.layout is not None and not args.video:
        raise ValueError(f"--layout describes a --video holding both views; it does not apply to {chosen[0]}")
    if args.left or args.right:
        if not (args.left and args.right):
            raise ValueError("a single pair needs both LEFT and RIGHT image paths")
        return sources.single_pair(args.left, args.right)
    if args.left_dir or args.right_dir:
        if not (args.left_dir and args.right_dir):
            raise ValueError("--left-dir and --right-dir go together")
        return sources.folder_pairs(args.left_dir, args.right_dir)
    if args.video:
        return sources.StereoVideoSource(args.video, args.layout or "stacked")
    if not (args.left_video and args.right_video):
        raise ValueError("--left-video and --right-video go together")
    return sources.TwoVideoSource(args.left_video, args.right_video, max_frames=args.max_frames)


def _calibration(args: argparse.Namespace):  # type: ignore[no-untyped-def]
    from stereomamba.inference.outputs import DepthCalibration

    if args.calib and (args.fx is not None or args.baseline is not None):
        raise ValueError("give either --calib FILE or --fx/--baseline, not both")
    if args.calib and (args.cx is not None or args.cy is not None or args.doffs):
        raise ValueError("--cx, --cy and --doffs go with --fx/--baseline; a --calib file gives its own")
    if args.calib:
        from stereomamba.inference.calibration import load_depth_calibration

        return load_depth_calibration(args.calib)
    if (args.fx is None) != (args.baseline is None):
        raise ValueError("depth needs both --fx and --baseline")
    if args.fx is None:
        if args.ply:
            raise ValueError("--ply needs a calibration: --calib FILE or --fx F --baseline B")
        unused = [flag for flag, given in (("--cx", args.cx is not None), ("--cy", args.cy is not None),
                                           ("--doffs", bool(args.doffs)),
                                           ("--depth-png-scale", args.depth_png_scale is not None)) if given]
        if unused:
            raise ValueError(f"{', '.join(unused)} describe(s) depth, which needs --fx F --baseline B (or --calib FILE)")
        return None
    return DepthCalibration(args.fx, args.baseline, args.cx, args.cy, args.doffs)


def _output_options(args: argparse.Namespace, predictor, calib, out: Path, width: int):  # type: ignore[no-untyped-def]
    """Output settings, fixed for the whole run from the first pair's width (an exported graph's
    disparity range grows with the images it is stretched back to)."""
    from stereomamba.inference.outputs import OutputOptions, png_scale_for

    max_disp = predictor.max_disp_for(width)
    vmax = args.vmax if args.vmax is not None else max_disp
    png_scale = args.png_scale if args.png_scale is not None else png_scale_for(max_disp * 1.25)
    depth_scale = args.depth_png_scale
    if depth_scale is None:
        depth_scale = 1.0 if calib is None else png_scale_for(calib.farthest_depth(), largest=2.0**16)
    return OutputOptions(out, args.save_numpy, png_scale, vmax, args.colormap, calib, args.ply, depth_scale)


def run(args: argparse.Namespace) -> int:
    import torch
    from tqdm import tqdm

    from stereomamba.inference.outputs import ColorVideoWriter, write_frame_outputs

    _check_output_arguments(args)
    out = Path(args.out)
    inputs = [args.left, args.right, args.left_dir, args.right_dir, args.video, args.left_video, args.right_video,
              args.calib]
    earlier = _earlier_run_files(out, args.force, inputs)
    source = _source(args)
    calib = _calibration(args)
    predictor = build_predictor(args)
    for path in earlier:  # only now that the new run can start
        path.unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    opts, video, width, height = None, None, None, None
    # some video streams do not report their frame count (0): then the bar has no total
    known = len(source) or None
    total = args.max_frames if known is None else min(known, args.max_frames or known)
    expected = None if known is None else total  # what a whole input gives
    times: list[float] = []
    files: list[str] = []
    failure: str | None = None
    bar = tqdm(total=total, desc="predict", unit="pair")
    try:
        # islice: a pair past --max-frames is never read (a bad one there must not fail the run)
        for frame in itertools.islice(source, args.max_frames):
            if opts is None:
                height, width = frame.left.shape[:2]
                opts = _output_options(args, predictor, calib, out, width)
                fixed = getattr(predictor.model, "fixed_input_size", None)
                if fixed is not None and tuple(fixed) != (height, width):
                    tqdm.write(f"note: the graph was exported at {fixed[0]}x{fixed[1]}: pairs of {height}x{width} are "
                               "resized to it and the disparity mapped back (export at this size for full detail)",
                               file=sys.stderr)
                if args.save_video:
                    video = ColorVideoWriter(out / "disparity_color.mp4", source.fps, opts.vmax, args.colormap)
                    files.append(video.path.name)
            if calib is not None:  # before the network runs and before any of the frame's files
                calib.check_image(frame.left.shape[1], frame.left.shape[0], f"pair {frame.name!r}")
            start = time.perf_counter()
            try:
                disp = predictor(frame.left, frame.right)
            except ValueError as e:  # a bad pair: say which one
                raise ValueError(f"pair {frame.name!r}: {e}") from None
            if predictor.device.type == "cuda":
                torch.cuda.synchronize(predictor.device)
            times.append(time.perf_counter() - start)
            written = write_frame_outputs(opts, frame.name, disp, frame.left)
            files.extend(path.name for path in written.values())
            if video is not None:
                video.add(disp)
            bar.update(1)
            bar.set_postfix(fps=f"{network_fps(times):.2f}")
        if not times:
            raise ValueError(f"{_input_name(args)}: no frame could be read (an empty, truncated or undecodable input)")
    except BaseException as e:
        failure = "interrupted" if isinstance(e, KeyboardInterrupt) else f"{type(e).__name__}: {e}"
        raise
    finally:
        bar.close()
        if video is not None:
            video.close()
        # also after a failure: predict.json says how far the run got and why it stopped
        _write_summary(args, predictor, opts, out, (height, width), times, failure, known, expected, files)
    if expected is not None and len(times) < expected:
        # a truncated or damaged video decodes fewer frames than its header announces
        warnings.warn(f"the input's header announced {known} frames but only {len(times)} could be read: the "
                      "outputs stop there (a truncated or damaged file? some containers only estimate the count)",
                      stacklevel=2)
    fps = network_fps(times)
    print(f"{len(times)} pair(s) -> {out}; network time {fps:.2f} FPS on {predictor.device_name}, precision "
          f"{predictor.dtype_name} (I/O not included)")
    return 0


def network_fps(times: list[float]) -> float:
    """Frames per second of the network alone, leaving out the first frame where there are more:
    it pays one-time costs (kernel compilation and loading, cuDNN's algorithm search)."""
    steady = times[1:] if len(times) > 1 else times
    return len(steady) / sum(steady) if steady and sum(steady) > 0 else 0.0


def _earlier_run_files(out: Path, force: bool, inputs: list[str | None]) -> list[Path]:
    """The files of an earlier predict run in ``out`` (its predict.json lists them), which would
    otherwise lie beside this run's under the new predict.json: refused unless ``force``, and
    then returned for removal. Everything that would stop the removal half-way, or remove what
    predict did not write (a listed path, a folder, this run's own inputs), is refused first."""
    record = out / "predict.json"
    blocking = next((p for p in (out, *out.parents) if p.exists() and not p.is_dir()), None)
    if blocking is not None:
        raise ValueError(f"--out {out}: {blocking} is a file, not a folder for the outputs")
    if record.exists() and not record.is_file():
        raise ValueError(f"{record} is in the way: a folder (or other non-file) where the run's record goes")
    if not record.is_file():
        return []
    try:
        data = json.loads(record.read_text())
    except (ValueError, UnicodeDecodeError):
        data = None
    listed = data.get("files") if isinstance(data, dict) else None
    if not isinstance(listed, list) or not all(isinstance(name, str) for name in listed):
        # a damaged record, or one of a version that did not list its files: what it wrote is unknown
        if not force:
            raise FileExistsError(f"--out {out} holds a predict.json that does not list its run's files (damaged, or "
                                  "from an earlier version): choose another folder, or --force to replace it (files "
                                  "of that run would stay)")
        warnings.warn(f"{record} lists no files: only it is replaced; outputs of that run stay in {out}", stacklevel=2)
        return [record]
    if listed and not force:  # a run that failed before its first file leaves nothing to mix
        raise FileExistsError(f"--out {out} holds an earlier predict run (predict.json, {len(listed)} files): they "
                              "would be mixed with this run's; choose another folder, or --force to replace them")
    # predict writes plain names into --out: anything else was not written by it
    odd = [name for name in listed if name in ("", ".", "..") or name != Path(name).name]
    if odd:
        raise ValueError(f"{record} lists {odd[0]!r}, which is not a file predict writes (damaged?): remove the "
                         "earlier outputs yourself or choose another folder")
    paths = [out / name for name in sorted(set(listed))]
    folders = [p for p in paths if p.is_dir() and not p.is_symlink()]
    if folders:
        raise ValueError(f"{folders[0]} is a folder where the earlier run wrote a file: remove it or choose another folder")
    own = {Path(p).resolve() for p in inputs if p}
    taken = [p for p in paths if p.resolve() in own]
    if taken:
        raise ValueError(f"{taken[0]} is an input of this run and a file of the earlier one that --force would remove: "
                         "copy it elsewhere, or choose another --out")
    return paths + [record]


def _input_name(args: argparse.Namespace) -> str:
    if args.video:
        return args.video
    if args.left_video:
        return f"{args.left_video} / {args.right_video}"
    if args.left_dir:
        return f"{args.left_dir} / {args.right_dir}"
    return f"{args.left} / {args.right}"


def _write_summary(args, predictor, opts, out: Path, size: tuple[int | None, int | None],  # type: ignore[no-untyped-def]
                   times: list[float], failure: str | None, announced: int | None = None,
                   expected: int | None = None, files: list[str] | None = None) -> None:
    import torch

    calib = None if opts is None else opts.calib
    height, width = size
    summary = {
        "completed": failure is None, "error": failure,
        "model": args.model, "weights": args.weights, "onnx": getattr(args, "onnx", None),
        "architecture": predictor.config.architecture,
        "device": predictor.device_name, "dtype": predictor.dtype_name, "threads": torch.get_num_threads(),
        "scale": predictor.scale,
        "max_disp_full_resolution": None if width is None else predictor.max_disp_for(width),
        "disparity_png": None if opts is None else {
            "scale": opts.png_scale, "meaning": "disparity_px = value / scale; 0 = invalid"},
        "color": None if opts is None else {
            "vmin": 0.0, "vmax": opts.vmax, "colormap": opts.colormap, "invalid": "black"},
        "depth": None if calib is None else {
            "fx": calib.fx, "fy": calib.fy if calib.fy is not None else calib.fx,
            # without one given, the image centre: the first pair's here (each pair uses its own)
            "cx": calib.cx if calib.cx is not None else (width - 1) / 2,
            "cy": calib.cy if calib.cy is not None else (height - 1) / 2,
            "baseline": calib.baseline, "doffs": calib.doffs,
            "unit": calib.units or "the baseline's unit (the calibration does not state it)",
            "formula": "depth = fx * baseline / (disparity + doffs)",
            "png": {"scale": opts.depth_scale,
                    "meaning": "depth = value / scale in that unit; 0 = none or beyond 65535 / scale"},
            "ply": None if not opts.ply else "binary little-endian; points in the left rectified camera frame "
                   "(X right, Y down, Z forward, OpenCV's), in the depth unit; pixels without depth left out"},
        "frames": len(times),
        # what the input's header announced (None where it does not say), and the frames that
        # should have been read but could not (a truncated or damaged video)
        "frames_announced": announced,
        "frames_missing": max(expected - len(times), 0) if expected is not None and failure is None else None,
        "network_seconds_per_frame": (1.0 / network_fps(times)) if times and network_fps(times) else None,
        "network_seconds_first_frame": times[0] if times else None,
        "fps_network_only": network_fps(times) if times else None,
        "fps_note": "network only, I/O not included; both over the frames after the first where there are more",
        "files": files or [],
    }
    (out / "predict.json").write_text(json.dumps(summary, indent=2) + "\n")
