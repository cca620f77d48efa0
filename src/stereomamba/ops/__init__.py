"""State-space scan operators that run on any PyTorch device.

* :func:`selective_scan` - Mamba-1 (``mamba_ssm.selective_scan_fn`` semantics), used by SS2D.
* :func:`ssd` - Mamba-2 SSD (``mamba_chunk_scan_combined`` semantics), used by the cross branch.
* :func:`cross_scan` / :func:`cross_merge` - VMamba's four scan orders and their adjoint.
* :func:`backend_report` - which implementation each device uses (printed by ``stereomamba doctor``).

The recurrent state is always kept in promote(input dtype, float32); outputs come back in the
input's dtype. Gating, D skip, bias and softplus are applied here with plain autograd ops so
every backend only implements the bare scan and its gradient.
"""

from __future__ import annotations

import operator

import torch
import torch.nn.functional as F

from . import backends
from .cross import cross_merge, cross_scan

__all__ = ["backend_report", "cross_merge", "cross_scan", "selective_scan", "ssd"]


def backend_report() -> dict[str, object]:
    return backends.report()


def _compute_dtype(*tensors: torch.Tensor) -> torch.dtype:
    dtype = torch.float32
    for t in tensors:
        if not t.is_floating_point():
            raise ValueError(f"scan inputs must be floating point, got {t.dtype}")
        dtype = torch.promote_types(dtype, t.dtype)
    return dtype


def _check(name: str, t: torch.Tensor, shape: tuple[int, ...], ref_device: torch.device) -> None:
    if tuple(t.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(t.shape)}")
    if t.device != ref_device:
        raise ValueError(f"{name} is on {t.device} but u/x is on {ref_device}")


def _validate_selective(u, delta, A, B, C, D, z, delta_bias) -> tuple[int, int, int, int, int]:
    if u.dim() != 3:
        raise ValueError(f"u must be (batch, dim, L), got shape {tuple(u.shape)}")
    b, d, length = u.shape
    if A.dim() != 2 or A.shape[0] != d:
        raise ValueError(f"A must be (dim={d}, N), got shape {tuple(A.shape)}")
    if A.is_complex():
        raise ValueError("complex A is not supported")
    n = A.shape[1]
    if B.dim() not in (3, 4):
        raise ValueError(f"B must be (batch, N, L) or (batch, groups, N, L), got shape {tuple(B.shape)}")
    groups = 1 if B.dim() == 3 else B.shape[1]
    if groups < 1 or d % groups:
        raise ValueError(f"dim={d} is not divisible by the number of B/C groups {groups}")
    bc_shape = (b, n, length) if B.dim() == 3 else (b, groups, n, length)
    dev = u.device
    _check("delta", delta, (b, d, length), dev)
    _check("A", A, (d, n), dev)
    _check("B", B, bc_shape, dev)
    _check("C", C, bc_shape, dev)
    if D is not None:
        _check("D", D, (d,), dev)
    if z is not None:
        _check("z", z, (b, d, length), dev)
    if delta_bias is not None:
        _check("delta_bias", delta_bias, (d,), dev)
    return b, d, length, groups, n


def _selective_core(u, delta, A, B, C, backend: str) -> torch.Tensor:
    if backend == "cpp":
        from .cpp_kernel import scan_core_cpp

        return scan_core_cpp(u, delta, A, B, C)
    from .selective_scan_torch import scan_core_torch

    return scan_core_torch(u, delta, A, B, C)


def _float_or_none(t: torch.Tensor | None) -> torch.Tensor | None:
    """Parameters (A, D, biases) as mamba_ssm's kernels take them: float32."""
    return None if t is None else t.float()


def _empty_result(empty: torch.Tensor, *inputs: torch.Tensor) -> torch.Tensor:
    """An empty output still connected to every input that requires grad (zero gradients), so
    that a backward through an L = 0 call works as it does for any other length."""
    for t in inputs:
        if t.requires_grad:
            empty = empty + (t.sum() * 0).to(empty.dtype)
    return empty


def selective_scan(
    u: torch.Tensor,
    delta: torch.Tensor,
    A: torch.Tensor,
    B: torch.Tensor,
    C: torch.Tensor,
    D: torch.Tensor | None = None,
    z: torch.Tensor | None = None,
    delta_bias: torch.Tensor | None = None,
    delta_softplus: bool = False,
) -> torch.Tensor:
    """Mamba-1 selective scan with ``mamba_ssm.selective_scan_fn`` semantics.

    u, delta: (batch, dim, L); A: (dim, N); B, C: (batch, N, L) or (batch, groups, N, L) where
    channel c uses group c // (dim // groups); D, delta_bias: (dim,); z: (batch, dim, L) gates
    the output by SiLU(z). ``delta = softplus(delta + delta_bias)`` when ``delta_softplus``.
    Returns (batch, dim, L) in u's dtype.
    """
    b, d, length, groups, n = _validate_selective(u, delta, A, B, C, D, z, delta_bias)
    backend = backends.choose(u.device, u.dtype)
    optional = [t for t in (D, z, delta_bias) if t is not None]
    dtype = _compute_dtype(u, delta, A, B, C, *optional)
    if length == 0:  # before any backend: not every compiled kernel accepts an empty sequence
        return _empty_result(u.new_zeros(b, d, 0), u, delta, A, B, C, *optional)
    if backend == "mamba_ssm":
        from mamba_ssm.ops.selective_scan_interface import selective_scan_fn

        # its CUDA kernel wants float32 weights (A, D, delta_bias) and delta, B, C (input-dependent,
        # "variable" B/C) in u's dtype, which it checks; our API accepts any mix of float32 /
        # float16 / bfloat16
        return selective_scan_fn(u, delta.to(u.dtype), A.float(), B.to(u.dtype), C.to(u.dtype), _float_or_none(D),
                                 None if z is None else z.to(u.dtype), _float_or_none(delta_bias),
                                 delta_softplus)
    uf, dl = u.to(dtype), delta.to(dtype)
    if delta_bias is not None:
        dl = dl + delta_bias.to(dtype).unsqueeze(-1)
    if delta_softplus:
        dl = F.softplus(dl)
    Bg = B.view(b, 1, n, length) if B.dim() == 3 else B
    Cg = C.view(b, 1, n, length) if C.dim() == 3 else C
    y = _selective_core(uf, dl, A.to(dtype), Bg.to(dtype), Cg.to(dtype), backend)
    if D is not None:
        y = y + uf * D.to(dtype).unsqueeze(-1)
    if z is not None:
        y = y * F.silu(z.to(dtype))
    return y.to(u.dtype)


def _validate_ssd(x, dt, A, B, C, chunk_size, D, dt_bias) -> None:
    if x.dim() != 4:
        raise ValueError(f"x must be (batch, L, heads, P), got shape {tuple(x.shape)}")
    b, length, heads, p = x.shape
    if B.dim() != 4:
        raise ValueError(f"B must be (batch, L, groups, N), got shape {tuple(B.shape)}")
    groups, n = B.shape[2], B.shape[3]
    if groups < 1 or heads % groups:
        raise ValueError(f"heads={heads} is not divisible by the number of B/C groups {groups}")
    dev = x.device
    _check("dt", dt, (b, length, heads), dev)
    _check("A", A, (heads,), dev)
    _check("B", B, (b, length, groups, n), dev)
    _check("C", C, (b, length, groups, n), dev)
    if D is not None:
        if tuple(D.shape) not in ((heads,), (heads, p)):
            raise ValueError(f"D must have shape ({heads},) or ({heads}, {p}), got {tuple(D.shape)}")
        _check("D", D, tuple(D.shape), dev)
    if dt_bias is not None:
        _check("dt_bias", dt_bias, (heads,), dev)
    try:  # any integer type (a numpy int from a config), but not a bool or a float
        valid = not isinstance(chunk_size, bool) and operator.index(chunk_size) >= 1
    except TypeError:
        valid = False
    if not valid:
        raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")


def ssd(
    x: torch.Tensor,
    dt: torch.Tensor,
    A: torch.Tensor,
    B: torch.Tensor,
    C: torch.Tensor,
    chunk_size: int = 256,
    D: torch.Tensor | None = None,
    dt_bias: torch.Tensor | None = None,
    dt_softplus: bool = False,
) -> torch.Tensor:
    """Mamba-2 SSD with ``mamba_chunk_scan_combined`` semantics (zero initial state).

    x: (batch, L, heads, P); dt: (batch, L, heads); A: (heads,); B, C: (batch, L, groups, N)
    (head h uses group h // (heads // groups)); D: (heads,) or (heads, P) adds D*x;
    ``dt = softplus(dt + dt_bias)`` when ``dt_softplus``, then clamped at 0 as mamba_ssm's default
    ``dt_limit=(0, inf)`` does (a negative step would turn the decay into growth; no gradient flows
    where it clamps). Returns (batch, L, heads, P) in x's dtype.
    ``chunk_size`` is the chunk length of the chunked computation; the result does not depend on it
    beyond rounding.
    """
    _validate_ssd(x, dt, A, B, C, chunk_size, D, dt_bias)
    chunk_size = operator.index(chunk_size)
    backend = backends.choose(x.device, x.dtype)
    optional = [t for t in (D, dt_bias) if t is not None]
    dtype = _compute_dtype(x, dt, A, B, C, *optional)  # refuses integer inputs, also for L = 0
    if x.shape[1] == 0:  # before any backend, as in selective_scan
        return _empty_result(x.new_zeros(x.shape), x, dt, A, B, C, *optional)
    if backend == "mamba_ssm":
        from mamba_ssm.ops.triton.ssd_combined import mamba_chunk_scan_combined

        # its Triton kernels multiply B, C and x in tl.dot, which wants one operand dtype: B and C
        # follow x (as they do in mamba_ssm's own Mamba2, where all three come from one projection)
        return mamba_chunk_scan_combined(
            x, dt, A.float(), B.to(x.dtype), C.to(x.dtype), chunk_size, D=_float_or_none(D),
            dt_bias=_float_or_none(dt_bias),
            dt_softplus=dt_softplus,
        )
    xf, dtf = x.to(dtype), dt.to(dtype)
    if dt_bias is not None:
        dtf = dtf + dt_bias.to(dtype)
    if dt_softplus:
        dtf = F.softplus(dtf)
    dtf = dtf.clamp_min(0.0)  # mamba_ssm's default dt_limit (0, inf), applied in its kernels too
    if backend == "cpp":
        from .cpp_kernel import ssd_core_cpp

        y = ssd_core_cpp(xf, dtf, A.to(dtype), B.to(dtype), C.to(dtype))
    else:
        from .ssd_torch import ssd_core_torch

        y = ssd_core_torch(xf, dtf, A.to(dtype), B.to(dtype), C.to(dtype), chunk_size)
    if D is not None:
        Df = D.to(dtype)
        y = y + xf * (Df.unsqueeze(-1) if Df.dim() == 1 else Df)
    return y.to(x.dtype)
