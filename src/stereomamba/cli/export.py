"""``stereomamba export``: ONNX of a model's eval-mode forward, checked with onnxruntime."""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def configure(parser: argparse.ArgumentParser) -> None:
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--model", help="registered model name (e.g. default, stereomamba-tiny)")
    src.add_argument("--weights", help="model directory in our format (weights.safetensors + config.json)")
    parser.add_argument("--format", default="onnx", choices=["onnx"], help="export format (default onnx)")
    parser.add_argument("--size", required=True, help="input size HxW fixed in the graph, e.g. 256x512")
    parser.add_argument("-o", "--output", required=True, help="output .onnx file (a .onnx.json sidecar is written too)")
    parser.add_argument("--opset", type=int, default=17, help="ONNX opset, 14 up to the newest torch writes (default 17)")
    parser.add_argument("--max-disp", type=int, default=None, help="rebuild with another disparity range")
    parser.add_argument("--no-verify", action="store_true",
                        help="skip the onnxruntime-vs-PyTorch check on a random input")
    parser.add_argument("--force", action="store_true", help="replace an existing -o file (and its sidecar)")


def verify(model, path, height: int, width: int) -> float:  # type: ignore[no-untyped-def]
    """max |Δ disparity| between onnxruntime and PyTorch on one random normalised pair."""
    import torch

    from stereomamba.export import OnnxStereoModel

    g = torch.Generator().manual_seed(0)
    left, right = torch.randn(1, 3, height, width, generator=g), torch.randn(1, 3, height, width, generator=g)
    with torch.no_grad():
        ref = model.eval()(left, right)
    got = OnnxStereoModel(path)(left, right)
    return float((ref - got).abs().max())


def run(args: argparse.Namespace) -> int:
    from stereomamba.export import export_onnx
    from stereomamba.export.onnx import check_opset, require_onnx, sidecar_path
    from stereomamba.inference.benchmark import parse_size
    from stereomamba.inference.predictor import load_model_for_inference

    height, width = parse_size(args.size)
    from stereomamba.inference.predictor import MIN_NETWORK_SIDE

    if min(height, width) < MIN_NETWORK_SIDE:
        # a graph this small runs, but its 1/4 and 1/16 resolution maps hold little but padding
        raise ValueError(f"--size {args.size}: the network needs at least {MIN_NETWORK_SIDE} px a side")
    if not args.output.endswith(".onnx"):
        raise ValueError(f"-o must name a .onnx file, got {args.output!r}")
    output = Path(args.output)
    for path in (output, sidecar_path(output)):
        if path.is_dir():
            raise ValueError(f"-o {args.output}: {path} is a folder; name a .onnx file whose place is free")
    blocking = next((p for p in output.parents if p.exists() and not p.is_dir()), None)
    if blocking is not None:
        raise ValueError(f"-o {args.output}: {blocking} is a file, not a folder")
    existing = [p for p in (output, sidecar_path(output)) if p.exists()]
    if existing and not args.force:
        raise FileExistsError(f"{', '.join(map(str, existing))} exist(s): give another -o, or --force to replace")
    # everything that can be known to fail is checked before minutes of tracing
    check_opset(args.opset)
    require_onnx()
    if not args.no_verify:
        try:
            import onnxruntime  # noqa: F401
        except ImportError:
            raise RuntimeError("the check against PyTorch needs onnxruntime: pip install 'stereomamba[onnx]', "
                               "or export unchecked with --no-verify") from None
    model = load_model_for_inference(args.model, args.weights, max_disp=args.max_disp)
    # written in a hidden folder beside -o and moved there only once checked: a graph that failed
    # the check (or a run killed half-way) never sits where predict/evaluate --onnx would load it,
    # and two exports to one -o do not share a staging file
    import shutil
    import tempfile

    output.parent.mkdir(parents=True, exist_ok=True)
    staging_dir = Path(tempfile.mkdtemp(prefix=f".{output.stem}.", suffix=".partial", dir=output.parent))
    staging = staging_dir / output.name
    try:
        # tracing unrolls the scans and prints nothing itself: say what the wait is
        print(f"tracing the model at {height}x{width} and writing ONNX (tens of seconds)...", flush=True)
        t0 = time.perf_counter()
        export_onnx(model, staging, height, width, opset=args.opset)
        seconds = time.perf_counter() - t0
        if not args.no_verify:
            print("checking the graph with onnxruntime against PyTorch...", flush=True)
            diff = verify(model, staging, height, width)
            print(f"onnxruntime vs PyTorch: max |Δ disparity| = {diff:.2e} px")
            if diff > 1e-2:
                raise RuntimeError(f"exported graph disagrees with PyTorch by {diff:.3g} px (> 0.01 px); nothing written")
        sidecar_path(staging).replace(sidecar_path(output))
        staging.replace(output)
    finally:
        shutil.rmtree(staging_dir, ignore_errors=True)
    print(f"wrote {output} ({output.stat().st_size / 1e6:.1f} MB) in {seconds:.1f} s; "
          f"input {height}x{width}, batch dynamic, opset {args.opset}")
    return 0
