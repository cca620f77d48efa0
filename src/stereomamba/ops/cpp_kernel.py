"""Our own fused C++ kernels for CPU tensors: the scans (Mamba-1 selective scan, Mamba-2 SSD),
the soft-argmin disparity regression, the group-wise correlation cost volume, and for the 3D
head the depth-tap gather of its folded convolutions and a channels-last training batch norm.

Built on first use with ``torch.utils.cpp_extension.load`` from ``csrc/*.cpp`` (our source,
six translation units compiled in parallel by ninja) and cached by torch (``TORCH_EXTENSIONS_DIR``, default ~/.cache/torch_extensions), so only the
first process on a machine pays the ~30 s compile. Where no compiler (or ninja) is available
the build fails, :func:`status` says why in one line, and the pure-PyTorch backend is used.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import platform
import shutil
import sys
import warnings
from pathlib import Path
from types import ModuleType

import torch

from .blockwise import refuse_double_backward

_SOURCES = [Path(__file__).with_name("csrc") / name
            for name in ("selective_scan.cpp", "ssd.cpp", "soft_argmin.cpp", "depth_taps.cpp", "batch_norm.cpp",
                          "gwc_volume.cpp")]
# -ffast-math lets gcc vectorise exp (glibc libmvec); the state stays in the input precision
_CFLAGS = ["-O3", "-march=native", "-ffast-math", "-fopenmp"]


def _cpu_features() -> str:
    """What -march=native compiles for: the CPU flags on Linux, the processor's name elsewhere."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):  # x86 / ARM
                    return " ".join(sorted(line.partition(":")[2].split()))
    except OSError:
        pass
    return platform.processor()


def _extension_name() -> str:
    source = "".join(path.read_text() for path in _SOURCES)
    # the name changes with the source and flags, so an edited kernel is never served stale, and
    # with where the sources and torch live: torch writes those absolute paths into the build
    # files, so two environments sharing one folder would rebuild it for each other in turn
    where = f"{_SOURCES[0].parent.resolve()} {Path(torch.__file__).resolve().parent}"
    # and with the CPU's instruction sets: -march=native code from a newer CPU, found in a shared
    # cache (a cluster home, a container image), would die of SIGILL on an older one
    tag = hashlib.sha1((source + " ".join(_CFLAGS) + platform.machine() + _cpu_features() + torch.__version__
                        + where).encode())
    return f"stereomamba_scan_{tag.hexdigest()[:10]}"


def _build_directory(name: str) -> Path:
    try:  # torch's own rule (extensions root, python / accelerator sub-folder), private but stable
        from torch.utils.cpp_extension import _get_build_directory

        return Path(_get_build_directory(name, verbose=False))
    except ImportError:  # pragma: no cover - a torch that renamed it
        from torch.utils.cpp_extension import get_default_build_root

        return Path(os.environ.get("TORCH_EXTENSIONS_DIR") or get_default_build_root()) / name


@contextlib.contextmanager
def _exclusive_build(build_dir: Path):  # type: ignore[no-untyped-def]
    """Hold an flock while building. torch's own ``lock`` file outlives a killed build and then
    makes every later process wait forever; an flock dies with its process, so a ``lock`` file
    found while we hold the flock was left by a build that is no longer running."""
    import fcntl

    build_dir.mkdir(parents=True, exist_ok=True)
    with open(build_dir.parent / f".{build_dir.name}.flock", "w") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            sys.stderr.write("stereomamba: waiting for another process that is compiling the C++ kernels...\n")
            fcntl.flock(handle, fcntl.LOCK_EX)
        stale = build_dir / "lock"
        if stale.exists():
            warnings.warn(f"removing {stale}, left by an interrupted build of the C++ kernels", RuntimeWarning,
                          stacklevel=4)
            stale.unlink(missing_ok=True)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _failure_reason(exc: Exception) -> str:
    """The line of a build failure that says why (a compiler error, a missing tool), not ninja's
    closing "build stopped"."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    for needle in ("not found", "error:", "Error:", "No such file"):
        hit = next((line for line in lines if needle in line), None)
        if hit:
            return hit
    return lines[-1] if lines else ""


# a build that failed for one of these reasons may well succeed next time: not remembered
_TRANSIENT_FAILURES = ("Killed", "terminated by signal", "No space left", "Cannot allocate memory",
                       "virtual memory exhausted", "Resource temporarily unavailable", "Interrupted")


def _is_transient(text: str) -> bool:
    """A build killed for memory, a full disk or an interrupt, rather than a compile error."""
    return any(needle in text for needle in _TRANSIENT_FAILURES)


def _put_pip_ninja_on_path() -> None:
    """torch looks for ``ninja`` on PATH; the pip package installs it beside the interpreter, which
    is not on PATH when a virtual environment's python is run without activating it."""
    if shutil.which("ninja") is not None:
        return
    try:
        import ninja
    except ImportError:
        return
    os.environ["PATH"] = str(ninja.BIN_DIR) + os.pathsep + os.environ.get("PATH", "")


def _unavailable(reason: str) -> tuple[None, str]:
    """The fallback to pure PyTorch, said once as a warning (to the caller of :func:`status`)."""
    message = f"C++ kernel unavailable ({reason}); using pure PyTorch on CPU"
    warnings.warn(message, RuntimeWarning, stacklevel=4)
    return None, message


@functools.lru_cache(maxsize=1)
def _build() -> tuple[ModuleType | None, str]:
    compiler = os.environ.get("CXX", "c++")
    if shutil.which(compiler) is None:
        return _unavailable(f"no C++ compiler: {compiler!r} is not on PATH; set CXX or install g++")
    _put_pip_ninja_on_path()
    if shutil.which("ninja") is None:  # a missing tool is not a failed build: nothing to remember
        return _unavailable("ninja, which torch builds extensions with, is not installed: pip install ninja")
    name = _extension_name()
    failed_marker: Path | None = None
    try:
        from torch.utils.cpp_extension import load

        build_dir = _build_directory(name)
        failed_marker = build_dir.parent / f".{name}.failed"
        if failed_marker.is_file():
            # a compile error repeats: every new process would pay minutes for the same failure
            reason = failed_marker.read_text().strip()
            return _unavailable(f"an earlier build failed: {reason}; delete {failed_marker} to retry")
        with _exclusive_build(build_dir):
            if not (build_dir / f"{name}.so").is_file():
                sys.stderr.write("stereomamba: compiling the C++ CPU kernels (first use on this machine; "
                                 "a few minutes)...\n")
            module = load(
                name=name,
                sources=[str(path) for path in _SOURCES],
                extra_cflags=_CFLAGS,
                extra_ldflags=["-fopenmp"],
                with_cuda=False,
                verbose=False,
            )
    except Exception as exc:  # no ninja, a compiler error, read-only cache, ...: fall back, say why
        reason = f"{type(exc).__name__}: {_failure_reason(exc)[:200]}"
        if failed_marker is not None and not _is_transient(str(exc)):
            with contextlib.suppress(OSError):  # a read-only cache cannot remember; it retries next time
                failed_marker.write_text(reason + "\n")
        return _unavailable(reason)
    return module, f"C++ kernel built ({module.__name__})"


def _loaded_module() -> ModuleType:
    """The built extension, for the autograd functions (only reached once :func:`status` said it is built)."""
    module, message = _build()
    if module is None:
        raise RuntimeError(message)
    return module


def status() -> tuple[bool, str]:
    if os.environ.get("STEREOMAMBA_NO_CPP", "") not in ("", "0"):
        return False, "C++ kernel disabled by STEREOMAMBA_NO_CPP"
    module, message = _build()
    return module is not None, message


class _SelectiveScanCpp(torch.autograd.Function):
    @staticmethod
    def forward(ctx, u, delta, A, B, C):  # type: ignore[override]
        module = _loaded_module()
        u, delta, A = u.contiguous(), delta.contiguous(), A.contiguous()
        Bt, Ct = B.transpose(-1, -2).contiguous(), C.transpose(-1, -2).contiguous()
        ctx.save_for_backward(u, delta, A, Bt, Ct)
        return module.forward(u, delta, A, Bt, Ct)

    @staticmethod
    def backward(ctx, grad_y):  # type: ignore[override]
        refuse_double_backward()
        module = _loaded_module()
        u, delta, A, Bt, Ct = ctx.saved_tensors
        if grad_y.numel() == 0:  # batch 0: nothing to differentiate (the kernel splits work by batch)
            return tuple(torch.zeros_like(t) for t in (u, delta, A)) + tuple(
                torch.zeros_like(t).transpose(-1, -2) for t in (Bt, Ct))
        gu, gdelta, gA, gBt, gCt = module.backward(u, delta, A, Bt, Ct, grad_y.contiguous())
        return gu, gdelta, gA, gBt.transpose(-1, -2), gCt.transpose(-1, -2)


def scan_core_cpp(u: torch.Tensor, delta: torch.Tensor, A: torch.Tensor, B: torch.Tensor, C: torch.Tensor) -> torch.Tensor:
    """Same contract as ``scan_core_torch``: u, delta (b, d, L); A (d, N); B, C (b, g, N, L) -> (b, d, L)."""
    if u.device.type != "cpu":
        raise RuntimeError(f"the C++ scan kernel needs CPU tensors, got {u.device}")
    return _SelectiveScanCpp.apply(u, delta, A, B, C)


class _SsdCpp(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, dt, A, B, C):  # type: ignore[override]
        module = _loaded_module()
        x, dt, A, B, C = (t.contiguous() for t in (x, dt, A, B, C))
        needs_grad = any(ctx.needs_input_grad)
        y, checkpoints = module.ssd_forward(x, dt, A, B, C, needs_grad)
        if needs_grad:
            ctx.save_for_backward(x, dt, A, B, C, checkpoints)
        return y

    @staticmethod
    def backward(ctx, grad_y):  # type: ignore[override]
        refuse_double_backward()
        module = _loaded_module()
        x, dt, A, B, C, checkpoints = ctx.saved_tensors
        if grad_y.numel() == 0:  # batch 0: nothing to differentiate (the kernel splits work by batch)
            return tuple(torch.zeros_like(t) for t in (x, dt, A, B, C))
        return tuple(module.ssd_backward(x, dt, A, B, C, grad_y.contiguous(), checkpoints))


def ssd_core_cpp(x: torch.Tensor, dt: torch.Tensor, A: torch.Tensor, B: torch.Tensor, C: torch.Tensor) -> torch.Tensor:
    """Same contract as ``ssd_core_torch`` (without chunking): x (b, L, h, P), dt (b, L, h), A (h,), B, C (b, L, g, N)."""
    if x.device.type != "cpu":
        raise RuntimeError(f"the C++ SSD kernel needs CPU tensors, got {x.device}")
    return _SsdCpp.apply(x, dt, A, B, C)


class _SoftArgminCpp(torch.autograd.Function):
    @staticmethod
    def forward(ctx, U, *taps):  # type: ignore[override]
        module = _loaded_module()
        U = U.contiguous()
        out, softmax_max, softmax_sum = module.soft_argmin_forward(U, *taps)
        # the per-pixel softmax max and sum spare the backward two passes over the levels
        ctx.save_for_backward(U, *taps, out, softmax_max, softmax_sum)
        return out

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        module = _loaded_module()
        grad_U = module.soft_argmin_backward(*ctx.saved_tensors, grad.contiguous())
        return (grad_U,) + (None,) * 8


def soft_argmin_cpp(U: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor, w_lower: torch.Tensor,
                    w_upper: torch.Tensor,
                    columns: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
    """U (b, d, R, w) -> (b, R, W): ``sum_k k softmax_k(w_lower[k] Uc[lower[k]] + w_upper[k] Uc[upper[k]])``.

    ``Uc`` is U interpolated along its columns by ``columns = (lower, upper, w_lower, w_upper)``
    (W = their length), or U itself (W = w) without them. Neither the column-interpolated band
    nor the volume of D = len(lower) levels is ever stored: forward and backward recompute them
    row by row (the backward from the forward's per-pixel softmax max and sum, so in one pass).
    """
    if U.device.type != "cpu":
        raise RuntimeError(f"the C++ soft-argmin kernel needs CPU tensors, got {U.device}")
    if columns is None:
        none = torch.empty(0, dtype=torch.long)
        columns = (none, none, U.new_empty(0), U.new_empty(0))
    return _SoftArgminCpp.apply(U, lower, upper, w_lower, w_upper, *columns)


def depth_taps_cpp(x: torch.Tensor, offsets: list[int], step: int, n: int) -> torch.Tensor:
    """x (b, d, P, c) -> (b, n, P, T, c): slice j, tap t is ``x[:, j*step + offsets[t]]`` (zeros outside).

    No autograd: :func:`depth_taps_grad_cpp` is its adjoint (``models.aggregation`` pairs them).
    """
    return _loaded_module().depth_taps_forward(x.contiguous(), list(offsets), int(step), int(n))


def depth_taps_grad_cpp(grad: torch.Tensor, offsets: list[int], step: int, d: int) -> torch.Tensor:
    """The adjoint of :func:`depth_taps_cpp`: (b, n, P, T, c) -> (b, d, P, c), each tap summed back."""
    return _loaded_module().depth_taps_backward(grad.contiguous(), list(offsets), int(step), int(d))


def batch_norm_rows_cpp(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float, out: torch.Tensor,
                        slots: int = 1, pixels: int = 1,
                        relu: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Training batch norm of (M, C) rows into ``out`` (contiguous (M, C), e.g. a view of a
    channels-last tensor); returns (batch mean, biased batch variance, 1/sqrt(var + eps)).

    ``relu`` writes ``max(0, bn(x))``. ``slots`` G > 1: x's rows are in (plane, pixel, slot) order
    (a folded convolution's G depth slices per 2D sample, ``pixels`` per plane) and ``out``'s in
    (plane, slot, pixel) order, i.e. channels-last-3d with depth slice plane*G + slot.
    """
    return tuple(_loaded_module().batch_norm_rows_forward(x.contiguous(), weight.contiguous(), bias.contiguous(),
                                                          float(eps), out, int(slots), int(pixels),
                                                          bool(relu)))  # type: ignore[return-value]


def batch_norm_rows_grad_cpp(grad: torch.Tensor, x: torch.Tensor, mean: torch.Tensor, invstd: torch.Tensor,
                             weight: torch.Tensor, bias: torch.Tensor, slots: int = 1, pixels: int = 1,
                             relu: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gradients (input, weight, bias) of :func:`batch_norm_rows_cpp` with the same options;
    ``grad`` in ``out``'s row order, the input gradient in ``x``'s."""
    return tuple(_loaded_module().batch_norm_rows_backward(
        grad.contiguous(), x, mean, invstd, weight.contiguous(), bias.contiguous(), int(slots), int(pixels),
        bool(relu)))  # type: ignore[return-value]


def batch_norm_rows_apply_cpp(x: torch.Tensor, scale: torch.Tensor, shift: torch.Tensor, out: torch.Tensor,
                              relu: bool = False) -> None:
    """Eval batch norm of (M, C) rows into ``out``: ``x * scale + shift`` (``relu``: its max with 0). No autograd."""
    _loaded_module().batch_norm_rows_apply(x.contiguous(), scale.contiguous(), shift.contiguous(), out, bool(relu))


def gwc_volume_cpp(left: torch.Tensor, right: torch.Tensor, levels: int, groups: int) -> torch.Tensor:
    """Channels-last features (b, H, W, C) -> group-wise correlation volume (b, levels, H, W, groups).

    No autograd: :func:`gwc_volume_grad_cpp` gives its gradients (``models.aggregation`` pairs them).
    """
    return _loaded_module().gwc_volume_forward(left.contiguous(), right.contiguous(), int(levels), int(groups))


def gwc_volume_grad_cpp(grad: torch.Tensor, left: torch.Tensor,
                        right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Gradients (left, right), each (b, H, W, C), of :func:`gwc_volume_cpp` for ``grad`` (b, levels, H, W, groups)."""
    grad_left, grad_right = _loaded_module().gwc_volume_backward(grad.contiguous(), left.contiguous(),
                                                                 right.contiguous())
    return grad_left, grad_right
