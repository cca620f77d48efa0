"""ONNX export of a model's eval-mode forward, and an onnxruntime runner that behaves like a model.

The exported graph takes and returns exactly what ``model(left, right)`` does in eval mode:
two normalised ``B×3×H×W`` float32 images in, ``B×H×W`` disparity out. The scans are traced
through the pure-PyTorch backend (standard ONNX operators only, no custom ops). Loops over
scan chunks and disparity levels are unrolled by the tracer, so H and W are fixed at export
time; the batch dimension stays dynamic.
"""

from __future__ import annotations

import json
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn

from ..config import ConfigError, ModelConfig, from_dict, to_dict

DEFAULT_OPSET = 17
# the graph uses tril (opset 14) and einsum (12); older opsets fail only after minutes of tracing
MIN_OPSET = 14


def max_opset() -> int:
    """The newest opset the installed torch's TorchScript exporter writes."""
    try:
        from torch.onnx import _constants

        return int(_constants.ONNX_TORCHSCRIPT_EXPORTER_MAX_OPSET)
    except (ImportError, AttributeError):  # pragma: no cover - a torch that moved it
        return 20


def check_opset(opset: int) -> None:
    if not MIN_OPSET <= opset <= max_opset():
        raise ValueError(f"--opset must be between {MIN_OPSET} (the graph needs tril) and {max_opset()} (the newest "
                         f"this torch exports), got {opset}")


def require_onnx() -> None:
    try:
        import onnx  # noqa: F401
    except ImportError:
        raise RuntimeError("ONNX export needs the onnx package: pip install 'stereomamba[onnx]'") from None


@contextmanager
def _scan_backend(name: str):  # type: ignore[no-untyped-def]
    """Force the scan backend for the duration of the export (C++ kernels do not trace)."""
    from ..ops.backends import ENV_VAR

    old = os.environ.get(ENV_VAR)
    os.environ[ENV_VAR] = name
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(ENV_VAR, None)
        else:
            os.environ[ENV_VAR] = old


def sidecar_path(path: Path) -> Path:
    return path.with_suffix(path.suffix + ".json")


def export_onnx(model: nn.Module, path: str | Path, height: int, width: int, batch: int = 1,
                opset: int = DEFAULT_OPSET, check: bool = True) -> Path:
    """Trace ``model`` (eval mode) at ``height×width`` and write ``path`` plus ``path.json``.

    The sidecar JSON records the model config (normalisation statistics, max_disp) and the fixed
    input size, so :class:`OnnxStereoModel` can run the file without any other input.
    """
    cfg = getattr(model, "config", None)
    if not isinstance(cfg, ModelConfig):
        raise ValueError("the model has no ModelConfig in .config (build it with create_model / load_model)")
    if cfg.architecture == "sgbm":
        raise ValueError("sgbm is OpenCV code, not a network: it cannot be exported to ONNX")
    if height < 1 or width < 1:
        raise ValueError(f"export size must be positive, got {height}x{width}")
    check_opset(opset)
    require_onnx()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = model.eval().float().cpu()
    left = torch.randn(batch, 3, height, width)
    right = torch.randn(batch, 3, height, width)
    import warnings

    with _scan_backend("torch"), torch.no_grad(), warnings.catch_warnings():
        # the tracer warns about every Python-level shape check it folds into constants
        warnings.simplefilter("ignore", category=torch.jit.TracerWarning)
        torch.onnx.export(
            model, (left, right), str(path),
            input_names=["left", "right"], output_names=["disparity"],
            dynamic_axes={"left": {0: "batch"}, "right": {0: "batch"}, "disparity": {0: "batch"}},
            opset_version=opset, dynamo=False, do_constant_folding=True,
        )
    if check:
        import onnx

        onnx.checker.check_model(str(path))
    meta = {"model": to_dict(cfg), "height": height, "width": width, "opset": opset,
            "parameters": sum(p.numel() for p in model.parameters()),
            "inputs": "left, right: normalised float32 Bx3xHxW", "output": "disparity: float32 BxHxW"}
    sidecar_path(path).write_text(json.dumps(meta, indent=2) + "\n")
    return path


def providers_for(device: str) -> list[Any]:
    """onnxruntime execution providers for a ``--device`` value: ``auto`` takes CUDA when this
    onnxruntime build has it; an explicit ``cuda[:N]`` without it is an error, not a CPU run."""
    try:
        import onnxruntime as ort
    except ImportError as e:
        raise RuntimeError("onnxruntime is not installed: pip install 'stereomamba[onnx]'") from e
    has_cuda = "CUDAExecutionProvider" in ort.get_available_providers()
    if device == "auto":
        return (["CUDAExecutionProvider"] if has_cuda else []) + ["CPUExecutionProvider"]
    try:
        chosen = torch.device(device)
    except RuntimeError as e:
        raise ValueError(f"--device {device!r} is not a device ({e})") from None
    if chosen.type == "cpu":
        return ["CPUExecutionProvider"]
    if chosen.type != "cuda":
        raise ValueError(f"--device {device}: onnxruntime runs here on cpu or cuda only")
    if not has_cuda:
        raise RuntimeError(f"--device {device}: this onnxruntime has no CUDAExecutionProvider "
                           "(install onnxruntime-gpu, or use --device cpu)")
    return [("CUDAExecutionProvider", {"device_id": chosen.index or 0}), "CPUExecutionProvider"]


def _read_sidecar(path: Path) -> dict[str, Any]:
    """The export's ``.onnx.json``: model config, exported size and parameter count, each checked."""
    side = sidecar_path(path)
    if not side.is_file():
        raise FileNotFoundError(f"{side}: missing; it is written by `stereomamba export` beside the .onnx file")
    try:
        meta = json.loads(side.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RuntimeError(f"{side}: not a JSON file ({e})") from None
    missing = [k for k in ("model", "height", "width") if not isinstance(meta, dict) or k not in meta]
    if missing:
        raise RuntimeError(f"{side}: lacks {', '.join(missing)}; not written by `stereomamba export`")
    try:
        config = from_dict(ModelConfig, meta["model"])
        height, width = int(meta["height"]), int(meta["width"])
        count = meta.get("parameters")
        parameters = int(count) if count is not None else None
    except (ConfigError, TypeError, ValueError) as e:
        raise RuntimeError(f"{side}: malformed ({e})") from None
    if height < 1 or width < 1:
        raise RuntimeError(f"{side}: size {height}x{width} is not positive")
    return {"config": config, "height": height, "width": width, "parameters": parameters}


class OnnxStereoModel(nn.Module):
    """An exported model run by onnxruntime, usable wherever a model is (eval mode only)."""

    def __init__(self, path: str | Path, providers: list[str] | None = None, threads: int | None = None,
                 memory_arena: bool = True) -> None:
        """``threads``: onnxruntime's intra-op threads (default: torch's count, so that one setting
        governs both); ``memory_arena=False`` returns each run's buffers (what a benchmark of one
        forward's working memory needs; the arena would keep them after the first run)."""
        super().__init__()
        try:
            import onnxruntime as ort
        except ImportError as e:
            raise RuntimeError("onnxruntime is not installed: pip install 'stereomamba[onnx]'") from e
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"ONNX file not found: {self.path}")
        meta = _read_sidecar(self.path)
        self.config = meta["config"]
        self.height, self.width = meta["height"], meta["width"]
        # the PyTorch model's count, recorded at export (constant folding changes the graph's
        # initializers, so they cannot be counted instead); None for sidecars written before
        self.num_parameters: int | None = meta["parameters"]
        options = ort.SessionOptions()
        self.threads = int(threads if threads is not None else torch.get_num_threads())
        options.intra_op_num_threads = self.threads
        options.enable_cpu_mem_arena = memory_arena
        try:
            self.session = ort.InferenceSession(str(self.path), sess_options=options,
                                                providers=providers or ["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types for corrupt files
            raise RuntimeError(f"{self.path}: onnxruntime cannot load it ({e})") from None
        graph_size = tuple(self.session.get_inputs()[0].shape[2:])
        if all(isinstance(v, int) for v in graph_size) and graph_size != (self.height, self.width):
            raise RuntimeError(f"{sidecar_path(self.path)} says {self.height}x{self.width} but the graph in "
                               f"{self.path.name} takes {graph_size[0]}x{graph_size[1]}: the sidecar belongs to "
                               "another export")
        self.providers: list[str] = list(self.session.get_providers())
        self.eval()

    @property
    def fixed_input_size(self) -> tuple[int, int]:
        """(H, W) the graph was exported at; the Predictor resizes inputs to it."""
        return self.height, self.width

    def train(self, mode: bool = True) -> OnnxStereoModel:
        if mode:
            raise RuntimeError("an ONNX model runs in eval mode only")
        return super().train(False)

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        for name, t in (("left", left), ("right", right)):
            if t.dim() != 4 or t.shape[1] != 3 or tuple(t.shape[2:]) != (self.height, self.width):
                raise ValueError(f"{name} must be Bx3x{self.height}x{self.width} (the size {self.path.name} was "
                                 f"exported at), got {tuple(t.shape)}; `stereomamba predict/evaluate --onnx` "
                                 "resize to it, or re-export with --size")
        if left.shape[0] != right.shape[0]:
            raise ValueError(f"left and right batches differ: {left.shape[0]} vs {right.shape[0]}")
        out = self.session.run(["disparity"], {"left": left.detach().float().cpu().numpy(),
                                               "right": right.detach().float().cpu().numpy()})[0]
        return torch.from_numpy(out).to(left.device)
