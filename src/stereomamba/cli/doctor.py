"""``stereomamba doctor``: what this installation will run on."""

from __future__ import annotations

import argparse
import os
import platform


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print the report as JSON")


def report() -> dict[str, object]:
    import numpy
    import torch

    import stereomamba
    from stereomamba.inference.benchmark import device_name

    info: dict[str, object] = {
        "stereomamba": stereomamba.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "torch": torch.__version__,
        "numpy": numpy.__version__,
        "cuda_available": torch.cuda.is_available(),
        "device": device_name(torch.device("cuda" if torch.cuda.is_available() else "cpu")),
        "torch_threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "(unset)"),
    }
    try:
        import cv2

        info["opencv"] = cv2.__version__
    except ImportError:
        info["opencv"] = "missing"
    # optional: ONNX export needs onnx, its check and --onnx runs need onnxruntime
    from importlib.metadata import PackageNotFoundError, version

    for package, distributions in (("onnx", ("onnx",)), ("onnxruntime", ("onnxruntime", "onnxruntime-gpu"))):
        info[package] = "not installed (export and --onnx: pip install 'stereomamba[onnx]')"
        for name in distributions:
            try:
                info[package] = f"{version(name)}{'' if name == package else f' ({name})'}"
                break
            except PackageNotFoundError:
                continue
    try:
        from stereomamba.ops import backend_report

        info.update(backend_report())
    except ImportError:
        info["scan_backend"] = "unavailable (ops not built)"
    return info


def run(args: argparse.Namespace) -> int:
    info = report()
    if args.json:
        import json

        print(json.dumps(info, indent=2))
    else:
        width = max(map(len, info))
        for k, v in info.items():
            print(f"{k:<{width}}  {v}")
    # a setting that cannot work is a failure a script (CI) should see, not only a line to read
    return 1 if any(str(v).startswith("error:") for k, v in info.items() if k.startswith("scan_backend")) else 0
