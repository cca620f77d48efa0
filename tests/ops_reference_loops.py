"""Sequential reference recurrences for the scan tests (tests only: one token per step, no tricks).

They follow the published recurrences literally, in float64, so they are an independent
reference for every backend of stereomamba.ops.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def selective_scan_loop(u, delta, A, B, C, D=None, z=None, delta_bias=None, delta_softplus=False):
    """Mamba-1: h_t = exp(delta_t A) h_{t-1} + delta_t B_t u_t; y_t = <C_t, h_t> + D u_t; y *= silu(z)."""
    u, delta, A, B, C = (t.double() for t in (u, delta, A, B, C))
    b, d, length = u.shape
    if delta_bias is not None:
        delta = delta + delta_bias.double()[:, None]
    if delta_softplus:
        delta = F.softplus(delta)
    if B.dim() == 3:
        B, C = B[:, None], C[:, None]
    per_group = d // B.shape[1]
    Bd = B.repeat_interleave(per_group, dim=1)  # (b, d, N, L)
    Cd = C.repeat_interleave(per_group, dim=1)
    h = torch.zeros(b, d, A.shape[1], dtype=torch.float64, device=u.device)
    ys = []
    for t in range(length):
        h = torch.exp(delta[:, :, t, None] * A) * h + (delta[:, :, t] * u[:, :, t])[..., None] * Bd[..., t]
        ys.append((h * Cd[..., t]).sum(-1))
    y = torch.stack(ys, -1) if ys else u.new_zeros(b, d, 0)
    if D is not None:
        y = y + u * D.double()[:, None]
    if z is not None:
        y = y * F.silu(z.double())
    return y


def ssd_loop(x, dt, A, B, C, D=None, dt_bias=None, dt_softplus=False):
    """Mamba-2: h_t = exp(dt_t A) h_{t-1} + dt_t x_t B_t^T (P x N per head); y_t = h_t C_t + D x_t."""
    x, dt, A, B, C = (t.double() for t in (x, dt, A, B, C))
    b, length, heads, p = x.shape
    if dt_bias is not None:
        dt = dt + dt_bias.double()
    if dt_softplus:
        dt = F.softplus(dt)
    dt = dt.clamp_min(0.0)  # mamba_chunk_scan_combined's default dt_limit=(0, inf)
    per_group = heads // B.shape[2]
    Bh = B.repeat_interleave(per_group, dim=2)  # (b, L, h, N)
    Ch = C.repeat_interleave(per_group, dim=2)
    h = torch.zeros(b, heads, p, B.shape[-1], dtype=torch.float64, device=x.device)
    ys = []
    for t in range(length):
        decay = torch.exp(dt[:, t] * A)[..., None, None]
        h = decay * h + (dt[:, t, :, None] * x[:, t])[..., None] * Bh[:, t, :, None, :]
        ys.append((h * Ch[:, t, :, None, :]).sum(-1))
    y = torch.stack(ys, 1)
    if D is not None:
        Dd = D.double()
        y = y + x * (Dd[:, None] if Dd.dim() == 1 else Dd)
    return y


def backend_variants() -> list[str]:
    """Every scan implementation these tests can reach on CPU.

    "torch-chunked" is the pure-PyTorch chunked (log-depth) formulation that CUDA tensors use;
    on CPU the torch backend normally steps token by token, so the tests switch it on here.
    """
    from stereomamba.ops import backends

    return ["torch", "torch-chunked"] + (["cpp"] if backends.cpp_status()[0] else [])


def device_variants() -> list[str]:
    """backend_variants() plus, where torch sees a GPU, the CUDA backends: "cuda-torch" (the chunked
    pure-PyTorch formulation) and "cuda-mamba_ssm" when mamba_ssm is importable. Only tests that put
    their inputs on ``variant_device(variant)`` may use these."""
    from stereomamba.ops import backends

    variants = backend_variants()
    if torch.cuda.is_available():
        variants.append("cuda-torch")
        if backends.mamba_ssm_status()[0]:
            variants.append("cuda-mamba_ssm")
    return variants


def variant_device(variant: str) -> torch.device:
    return torch.device("cuda") if variant.startswith("cuda-") else torch.device("cpu")


def use_backend(monkeypatch, variant: str) -> None:
    from stereomamba.ops import backends, selective_scan_torch

    if variant.startswith("cuda-"):
        forced = variant.removeprefix("cuda-")
    else:
        forced = "torch" if variant.startswith("torch") else variant
    monkeypatch.setenv(backends.ENV_VAR, forced)
    monkeypatch.setattr(selective_scan_torch, "STEPWISE_ON_CPU", variant != "torch-chunked")
