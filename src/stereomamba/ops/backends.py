"""Which implementation runs a scan: chosen per call from the tensors' device and dtype.

``STEREOMAMBA_SCAN_BACKEND`` = ``torch`` | ``cpp`` | ``mamba_ssm`` forces one (an error if it
cannot handle the device or dtype); unset or ``auto`` picks: CUDA -> mamba_ssm when importable
and the inputs are float32 / float16 / bfloat16 (it has no float64 kernels), else torch;
CPU -> our compiled C++ kernel when it builds, else torch.
"""

from __future__ import annotations

import functools
import os

import torch

ENV_VAR = "STEREOMAMBA_SCAN_BACKEND"
BACKENDS = ("torch", "cpp", "mamba_ssm")
_MAMBA_SSM_DTYPES = (torch.float32, torch.float16, torch.bfloat16)


@functools.lru_cache(maxsize=1)
def mamba_ssm_status() -> tuple[bool, str]:
    """(importable, reason) for mamba_ssm's CUDA kernels."""
    try:
        from mamba_ssm.ops.selective_scan_interface import selective_scan_fn  # noqa: F401
        from mamba_ssm.ops.triton.ssd_combined import mamba_chunk_scan_combined  # noqa: F401
    except Exception as exc:  # any import failure (missing, no CUDA, ABI mismatch) means unusable
        return False, f"mamba_ssm not importable: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
    return True, "mamba_ssm importable"


def cpp_status() -> tuple[bool, str]:
    from . import cpp_kernel

    return cpp_kernel.status()


def _usable(name: str, device: torch.device, dtype: torch.dtype | None = None) -> tuple[bool, str]:
    if name == "torch":
        return True, "pure PyTorch runs on every device"
    if name == "cpp":
        if device.type != "cpu":
            return False, f"the C++ kernel runs on CPU tensors only, got device {device}"
        return cpp_status()
    if name == "mamba_ssm":
        if device.type != "cuda":
            return False, f"mamba_ssm kernels need CUDA tensors, got device {device}"
        if dtype is not None and dtype not in _MAMBA_SSM_DTYPES:
            return False, f"mamba_ssm kernels take float32, float16 or bfloat16 inputs, got {dtype}"
        return mamba_ssm_status()
    raise ValueError(f"{ENV_VAR}={name!r} is not one of {', '.join(BACKENDS)} (or auto)")


def requested() -> str:
    return os.environ.get(ENV_VAR, "auto").strip().lower() or "auto"


def choose(device: torch.device, dtype: torch.dtype | None = None) -> str:
    """The backend for tensors on ``device`` (of ``dtype`` where given); raises RuntimeError if a
    forced one cannot run there."""
    name = requested()
    if name != "auto":
        ok, reason = _usable(name, device, dtype)
        if not ok:
            raise RuntimeError(f"{ENV_VAR}={name} cannot run here: {reason}")
        return name
    preferred = ("mamba_ssm", "torch") if device.type == "cuda" else ("cpp", "torch")
    for candidate in preferred:
        if _usable(candidate, device, dtype)[0]:
            return candidate
    return "torch"


def report() -> dict[str, object]:
    """What doctor prints: the forced setting and the backend each device would use."""
    info: dict[str, object] = {"scan_backend_setting": requested()}
    devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
    for device in devices:
        try:
            info[f"scan_backend_{device.type}"] = choose(device)
        except (RuntimeError, ValueError) as exc:
            info[f"scan_backend_{device.type}"] = f"error: {exc}"
    info["scan_cpp_kernel"] = cpp_status()[1]
    info["scan_mamba_ssm"] = mamba_ssm_status()[1]
    return info
