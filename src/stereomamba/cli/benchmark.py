"""``stereomamba benchmark``: batch-1 latency, FPS and peak memory of models side by side."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", action="append", default=[],
                        help="registered model name (repeat to compare), e.g. --model stereomamba --model sgbm")
    parser.add_argument("--weights", action="append", default=[], help="also time a model directory (repeatable)")
    parser.add_argument("--onnx", action="append", default=[],
                        help="also time an exported .onnx file on onnxruntime (only at its exported size; --device "
                        "picks the provider)")
    parser.add_argument("--size", action="append", default=None, help="input HxW (repeatable; default 256x512)")
    parser.add_argument("--runs", type=int, default=30, help="timed runs per model and size (default 30)")
    parser.add_argument("--warmup", type=int, default=10, help="untimed warm-up runs (default 10)")
    parser.add_argument("--device", default="auto", help="cpu, cuda or auto (default)")
    parser.add_argument("--dtype", default="float32", help="float32, bf16 or fp16 (autocast)")
    parser.add_argument("--tf32", default="default", choices=["default", "on", "off"],
                        help="CUDA float32: let matmuls and cuDNN convolutions use TF32 (default: torch's "
                        "setting, matmul off / conv on); the table states which")
    parser.add_argument("--threads", type=int, default=None,
                        help="intra-op threads of torch, OpenCV (sgbm) and onnxruntime alike (default: torch's "
                        "count, applied to the other two)")
    parser.add_argument("--max-disp", type=int, default=None, help="override the models' disparity range")
    parser.add_argument("--json", help="write the results as JSON here")


def run(args: argparse.Namespace) -> int:
    import torch

    from stereomamba.inference.benchmark import markdown_table, parse_size, set_tf32
    from stereomamba.inference.predictor import resolve_device, resolve_dtype

    sizes = [parse_size(s) for s in (args.size or ["256x512"])]
    device, dtype = resolve_device(args.device), resolve_dtype(args.dtype)
    set_tf32(args.tf32)
    if args.threads is not None:
        if args.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    import cv2

    # SGBM runs on OpenCV's pool and an ONNX graph on onnxruntime's: one count for all three, so
    # that the rows compare on equal terms (each row records its own)
    cv2.setNumThreads(torch.get_num_threads())
    if not (args.model or args.weights or args.onnx):
        raise ValueError("name at least one --model, --weights or --onnx to benchmark")
    # what can be known to fail is refused before minutes of timing
    if args.runs < 1 or args.warmup < 0:
        raise ValueError(f"--runs must be >= 1 and --warmup >= 0, got {args.runs} and {args.warmup}")
    if args.json and (Path(args.json).is_dir() or any(p.exists() and not p.is_dir()
                                                      for p in Path(args.json).parents)):
        raise ValueError(f"--json {args.json}: cannot write a file there (a folder of that name, or a file "
                         "where a folder should be)")
    # --weights / --onnx rows are labelled by the path as given: two runs' checkpoints/best differ
    targets = [(name, dict(model_name=name)) for name in args.model]
    targets += [(str(w), dict(weights=w)) for w in args.weights]
    targets += [(str(f), dict(onnx=f)) for f in args.onnx]
    results = []
    if args.onnx and dtype != torch.float32:
        raise ValueError(f"--dtype {args.dtype} cannot change an exported graph's precision (fixed at export)")
    if args.onnx and args.max_disp is not None:
        raise ValueError("--max-disp cannot change an exported graph's disparity range (fixed at export; "
                         "`stereomamba export --max-disp` rebuilds it)")
    # every model is loaded, and its sizes checked, before the first is timed: a typo in the last
    # --model must not wait for minutes of timing (nor be reported among the figures)
    loaded = [_load_target(label, source, args, device) for label, source in targets]
    for label, model, _ in loaded:
        _check_sizes(label, model, sizes)
    failed: list[dict[str, object]] = []
    try:
        _measure_all(loaded, sizes, args, dtype, results, failed)
    except KeyboardInterrupt:
        # the figures measured so far are kept: printed and written like a finished run's
        failed.append({"model": "(interrupted)", "height": 0, "width": 0, "error": "stopped with Ctrl-C"})
        print("\ninterrupted: reporting what was measured", flush=True)
    print()
    print(markdown_table(results), end="")
    if failed:
        print("\nNot measured: " + "; ".join(f"{f['model']} {f['height']}x{f['width']} ({f['error']})"
                                            for f in failed))
    if args.json:
        # one entry per (model, size): the figures, or {"model", "height", "width", "error"}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps([r.as_dict() for r in results] + failed, indent=2) + "\n")
    if any(f["model"] == "(interrupted)" for f in failed):
        return 130
    return 1 if failed else 0


def _measure_all(loaded, sizes, args, dtype, results, failed) -> None:  # type: ignore[no-untyped-def]
    """Time every (model, size); failures at run time (out of memory, SGBM on images narrower
    than its range) go to ``failed`` and the others are still measured."""
    from stereomamba.inference.benchmark import time_model

    while loaded:
        label, model, run_device = loaded.pop(0)  # each model is freed once timed
        for size in sizes:
            if getattr(model, "fixed_input_size", size) != size:
                error = f"exported at {model.fixed_input_size[0]}x{model.fixed_input_size[1]} only"
                print(f"{label} {size[0]}x{size[1]}: not measured ({error})", flush=True)
                failed.append({"model": label, "height": size[0], "width": size[1], "error": error})
                continue
            try:
                result = time_model(model, label, size, run_device, dtype, args.dtype, runs=args.runs,
                                    warmup=args.warmup)
            except (ValueError, RuntimeError) as e:
                print(f"{label} {size[0]}x{size[1]}: not measured ({e})", flush=True)
                failed.append({"model": label, "height": size[0], "width": size[1], "error": str(e)})
                continue
            results.append(result)
            print(f"{label} {size[0]}x{size[1]}: median {result.median_ms:.1f} ms, {result.fps:.3g} FPS, "
                  f"peak {result.peak_memory_mb:.0f} MB", flush=True)
        del model


def _check_sizes(label: str, model, sizes: list[tuple[int, int]]) -> None:  # type: ignore[no-untyped-def]
    """The networks' smallest input (what predict and export refuse is not timed either)."""
    from stereomamba.inference.predictor import MIN_NETWORK_SIDE

    if getattr(getattr(model, "config", None), "architecture", "") == "sgbm":
        return
    small = [f"{h}x{w}" for h, w in sizes if min(h, w) < MIN_NETWORK_SIDE]
    if small:
        raise ValueError(f"{label}: the network needs at least {MIN_NETWORK_SIDE} px a side; --size {', '.join(small)} "
                         "is smaller")


def _load_target(label: str, source: dict, args: argparse.Namespace, device):  # type: ignore[no-untyped-def]
    """(label, model, device to feed) for one --model / --weights / --onnx."""
    import torch

    from stereomamba.inference.predictor import load_model_for_inference

    if "onnx" not in source:
        try:
            return label, load_model_for_inference(max_disp=args.max_disp, **source), device
        except KeyError as e:  # an unknown model name: KeyError's quotes off, the label on
            raise ValueError(f"{label}: {str(e).strip(chr(39) + chr(34))}") from None
    from stereomamba.export import OnnxStereoModel, providers_for

    # without the arena each run allocates its own buffers, so peak memory is one forward's
    model = OnnxStereoModel(source["onnx"], providers=providers_for(args.device), threads=torch.get_num_threads(),
                            memory_arena=False)
    return label, model, torch.device("cpu")  # the graph takes CPU arrays whichever provider runs it
