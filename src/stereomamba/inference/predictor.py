"""The inference core: RGB arrays in, full-resolution float32 disparity out.

:class:`Predictor` owns everything between an image pair and a disparity map: input checks,
optional down-scaling for memory (``scale``), normalisation with the statistics that belong to
the weights (``model.config.mean/std``), device placement, ``torch.inference_mode`` and bf16/fp16
autocast. Padding to the network's size multiple is the model's own job (every registered model
pads and crops back), so any H x W goes in.
"""

from __future__ import annotations

import warnings
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn as nn

from ..config import ModelConfig

DTYPES = {"float32": torch.float32, "fp32": torch.float32, "bf16": torch.bfloat16, "bfloat16": torch.bfloat16,
          "fp16": torch.float16, "float16": torch.float16}


def resolve_device(name: str) -> torch.device:
    """``auto`` -> CUDA when present else CPU; an unavailable CUDA device is an error, not a fallback."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as e:
        raise ValueError(f"--device {name!r} is not a torch device ({e})") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(f"--device {name}: CUDA is not available on this machine (use --device cpu)")
    return device


def resolve_dtype(name: str) -> torch.dtype:
    if name not in DTYPES:
        raise ValueError(f"--dtype must be one of {', '.join(DTYPES)}, got {name!r}")
    return DTYPES[name]


def load_model_for_inference(model_name: str | None = None, weights: str | Path | None = None,
                             max_disp: int | None = None, overrides: dict[str, Any] | None = None) -> nn.Module:
    """Build ``--model NAME`` (random init unless it has bundled weights) or load ``--weights DIR``.

    ``max_disp`` rebuilds the model with another disparity range (the cost volume's depth); the
    weights do not depend on it. ``overrides`` are further :class:`ModelConfig` fields.
    """
    from ..checkpoint import load_model
    from ..engine.state import existing_model_dir
    from ..registry import create_model, get_entry

    if (model_name is None) == (weights is None):
        raise ValueError("give exactly one of --model NAME or --weights DIR")
    changes = dict(overrides or {})
    if max_disp is not None:
        if max_disp <= 0:
            raise ValueError(f"--max-disp must be positive, got {max_disp}")
        changes["max_disp"] = int(max_disp)
    if weights is not None:
        directory = existing_model_dir(weights)  # also a run's checkpoints/best or latest
        model = load_model(directory, overrides=changes)  # strict, and the weights' own fields kept
    else:
        entry = get_entry(str(model_name))
        if entry.pretrained_dir is not None:
            model = load_model_for_inference(weights=entry.pretrained_dir, max_disp=max_disp, overrides=overrides)
        else:
            model = create_model(str(model_name), **changes)
            if any(True for _ in model.parameters()):
                # legitimate for benchmarks (speed does not depend on the values), never silent
                warnings.warn(f"model {model_name!r} has no bundled weights: running randomly initialised "
                              "weights (trained ones: --weights DIR where the command takes it, or --model default)",
                              stacklevel=2)
    return model.eval()


# below this, a network's 1/4-resolution features (1/16 in the hourglass) hold a pixel or two:
# its output is padding artefacts, not a disparity
MIN_NETWORK_SIDE = 32


def _resize_disparity(disp: np.ndarray, width: int, height: int) -> np.ndarray:
    """Bilinear resize to width x height, values scaled by the width ratio (disparity is a
    horizontal distance). A pixel that would blend in a hole (not positive, e.g. SGBM's) is a hole:
    blending would invent disparities between 0 and the valid value."""
    from ..geometry.projection import interpolate_disparity

    resized = interpolate_disparity(disp, lambda m: cv2.resize(m, (width, height), interpolation=cv2.INTER_LINEAR))
    return resized * np.float32(width / disp.shape[1])


SGBM_PRECISION = "n/a (OpenCV, 8-bit images)"


class Predictor:
    """Run ``model`` on RGB pairs (H x W x 3 float in [0, 1]); returns H x W float32 disparity.

    ``scale`` < 1 feeds the network a resized pair (less memory and time) and maps the answer
    back to full resolution: the disparity map is resized and multiplied by ``1 / scale``.
    A model with a ``fixed_input_size`` (an exported graph) gets every pair resized to that size
    instead, so ``scale`` must stay 1. :meth:`max_disp_for` is the full-resolution disparity range
    covered (what a fixed colour range and the PNG scale should default to); ``max_disp`` fixes it.
    The model is moved to ``device`` and put in eval mode, and weights of another floating dtype
    are made float32 (``dtype`` picks the precision through autocast), in place as ``nn.Module.to``.
    """

    def __init__(self, model: nn.Module, device: str | torch.device = "cpu", dtype: str = "float32",
                 scale: float = 1.0, max_disp: float | None = None) -> None:
        cfg = getattr(model, "config", None)
        if not isinstance(cfg, ModelConfig):
            raise ValueError("the model has no ModelConfig in .config (build it with create_model / load_model)")
        if not 0 < scale <= 4:
            raise ValueError(f"--scale must be in (0, 4], got {scale}")
        self.device = device if isinstance(device, torch.device) else resolve_device(device)
        self.dtype_name = dtype
        self.dtype = resolve_dtype(dtype)
        if cfg.architecture == "sgbm":
            # OpenCV on the CPU with 8-bit images, whatever the tensors: say so instead of
            # recording a precision or device that never applied
            ignored = [f"--dtype {dtype}"] if self.dtype != torch.float32 else []
            if self.device.type != "cpu" and device != "auto":
                ignored.append(f"--device {device}")
            if ignored:
                warnings.warn(f"sgbm runs OpenCV's StereoSGBM on the CPU with 8-bit images: {' and '.join(ignored)} "
                              "do(es) not apply to it", stacklevel=2)
            self.dtype_name = SGBM_PRECISION
        fixed = getattr(model, "fixed_input_size", None)
        if fixed is not None and scale != 1.0:
            raise ValueError(f"--scale does not apply to a graph exported at a fixed {fixed[0]}x{fixed[1]}: every "
                             "pair is resized to that size (export it at another --size instead)")
        self.scale = float(scale)
        self.config = cfg
        self._max_disp = float(max_disp) if max_disp is not None else None
        # weights saved in float16 / bfloat16 / float64 run as float32 here: --dtype (autocast)
        # chooses the precision, and the inputs are float32
        if any(p.is_floating_point() and p.dtype != torch.float32 for p in model.parameters()):
            model = model.float()
        self.model = model.to(self.device).eval()
        self._mean = torch.tensor(cfg.mean, device=self.device).view(1, 3, 1, 1)
        self._std = torch.tensor(cfg.std, device=self.device).view(1, 3, 1, 1)

    def max_disp_for(self, width: int) -> float:
        """The largest disparity (full-resolution px) the model can answer for ``width``-px images."""
        if self._max_disp is not None:
            return self._max_disp
        fixed = getattr(self.model, "fixed_input_size", None)
        searched = self.config.max_disp
        if self.config.architecture == "sgbm":
            from ..models.sgbm import searched_range

            searched = searched_range(self.config)
        if fixed is not None:  # the pair is resized to the graph's width, the answer stretched back
            return searched * width / fixed[1]
        return searched / self.scale

    @property
    def device_name(self) -> str:
        """Where the network runs, as a person would say it (an ONNX graph: its runtime provider)."""
        providers = getattr(self.model, "providers", None)
        if providers:
            return f"onnxruntime {providers[0]}"
        return "cpu (OpenCV)" if self.config.architecture == "sgbm" else str(self.device)

    def _check_pair(self, left: np.ndarray, right: np.ndarray) -> None:
        for name, img in (("left", left), ("right", right)):
            if img.ndim != 3 or img.shape[2] != 3:
                raise ValueError(f"{name} image must be H x W x 3 RGB, got shape {img.shape}")
            if not np.issubdtype(img.dtype, np.floating):
                raise ValueError(f"{name} image must be float RGB in [0, 1] (e.g. from data.io.read_image), "
                                 f"got dtype {img.dtype}")
            lo, hi = (float(img.min()), float(img.max())) if img.size else (0.0, 0.0)
            # 0-255 floats would be normalised into nonsense without any error further down
            if not (np.isfinite(lo) and np.isfinite(hi)) or lo < -1e-3 or hi > 1 + 1e-3:
                raise ValueError(f"{name} image must be float RGB in [0, 1], got values {lo:.4g}..{hi:.4g}"
                                 + (" (divide 8-bit values by 255)" if hi > 1.5 else ""))
        if left.shape != right.shape:
            raise ValueError(f"left image is {left.shape[1]}x{left.shape[0]} but right is "
                             f"{right.shape[1]}x{right.shape[0]} (width x height): a stereo pair must be rectified to one size")

    def _resize(self, img: np.ndarray, width: int, height: int) -> np.ndarray:
        shrink = width < img.shape[1]
        return cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)

    def _to_tensor(self, img: np.ndarray) -> torch.Tensor:
        t = torch.from_numpy(np.ascontiguousarray(img, dtype=np.float32)).permute(2, 0, 1)[None].to(self.device)
        return (t - self._mean) / self._std

    def _autocast(self):  # type: ignore[no-untyped-def]
        if self.dtype == torch.float32:
            return nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=self.dtype)

    def run_network(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        """Normalised B x 3 x h x w tensors -> B x h x w float32 disparity at network resolution."""
        with torch.inference_mode(), self._autocast():
            disp = self.model(left, right)
        if isinstance(disp, (list, tuple)):
            raise RuntimeError("the model returned a list of maps: it is in train mode")
        return disp.float()

    def __call__(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        left, right = np.asarray(left), np.asarray(right)
        self._check_pair(left, right)
        h, w = left.shape[:2]
        fixed = getattr(self.model, "fixed_input_size", None)  # (H, W) of an exported graph
        if fixed is not None:
            sh, sw = fixed
        else:
            sw, sh = max(1, round(w * self.scale)), max(1, round(h * self.scale))
            if min(sw, sh) < MIN_NETWORK_SIDE and self.config.architecture != "sgbm":
                raise ValueError(f"a {h}x{w} (HxW) pair at --scale {self.scale:g} is {sh}x{sw} at the network, below "
                                 f"{MIN_NETWORK_SIDE} px a side: the network's 1/4-resolution features and 1/16 "
                                 "hourglass have nothing left to match (raise --scale, or give larger images)")
        if (sh, sw) != (h, w):
            left, right = self._resize(left, sw, sh), self._resize(right, sw, sh)
        disp = self.run_network(self._to_tensor(left), self._to_tensor(right))[0].cpu().numpy()
        if disp.shape != (h, w):
            disp = _resize_disparity(disp, w, h)
        return np.ascontiguousarray(disp, dtype=np.float32)
