"""Property tests over the dangerous numeric range, for every scan backend usable here.

dt spans 1e-4 .. 10 and A spans -1e-3 .. -20 (log-uniform), so dt*A reaches -200 per token:
the range where formulations that divide by cumulated decays overflow float32. Inputs are
float32 (the production dtype); the reference is the sequential float64 loop on the same values.
Bounds: float32 outputs and gradients within 1e-4 element-wise relative, plus 1e-4 of the tensor's
largest reference value; gradients may also differ by 1e-6 of the largest gradient of any input
(a tiny dL/dA is a sum of large cancelling terms, whose float32 rounding lands there).
Half precisions are bounded by their output rounding, see docs/scan.md.
Where torch sees a GPU the same properties run on the CUDA backends too (inputs moved there, the
reference loop kept on CPU in float64).
"""

from __future__ import annotations

import math
import os
from unittest import mock

import pytest
import torch
import torch.nn.functional as F
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ops_reference_loops import device_variants, selective_scan_loop, ssd_loop, use_backend, variant_device
from stereomamba import ops
from stereomamba.ops import selective_scan_torch, ssd_torch

BACKENDS = device_variants()
# STEREOMAMBA_HYPOTHESIS_EXAMPLES raises the example count for a thorough run; the default suite draws
# the same examples every time (a CI result must not depend on luck), STEREOMAMBA_HYPOTHESIS_RANDOM=1
# explores new ones
SETTINGS = settings(
    max_examples=int(os.environ.get("STEREOMAMBA_HYPOTHESIS_EXAMPLES", "20")),
    derandomize=not os.environ.get("STEREOMAMBA_HYPOTHESIS_RANDOM"),
    deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
# relative bound on outputs and gradients (float32 compute against a float64 loop)
F32_BOUND = 1e-4
# half-precision inputs: the result is rounded to the input dtype, so the bound is a few output ulps
HALF_BOUND = {torch.float16: 2e-3, torch.bfloat16: 1.6e-2}
# scan_core_torch's default chunk: lengths run over several chunks plus a remainder
TORCH_SCAN_CHUNK = 32


def _log_uniform(gen: torch.Generator, shape, lo: float, hi: float) -> torch.Tensor:
    return torch.exp(math.log(lo) + torch.rand(shape, generator=gen, dtype=torch.float64) * math.log(hi / lo))


def _close(got: torch.Tensor, want: torch.Tensor, bound: float, what: str,
           floor: float | torch.Tensor = 0.0) -> None:
    got, want = got.detach().cpu().double(), want.detach()
    assert torch.isfinite(got).all(), f"{what}: non-finite values"
    if not want.numel():
        return
    scale = float(want.abs().max())
    err = (got - want).abs()
    ok = err <= bound * (want.abs() + scale) + floor
    assert bool(ok.all()), f"{what}: max error {float(err.max()):.3g} exceeds {bound} relative (scale {scale:.3g})"


def _term_magnitude(loop, tensors: dict, signed: tuple[str, ...]) -> torch.Tensor:
    """Each output's sum of |terms|: the same recurrence on |inputs| (decays and steps are positive).

    A float32 sum is accurate relative to this, not to its possibly cancelled value (hypothesis found
    an L = 1 output of 0.0073 made of 64 terms of order 0.1). z's gate multiplies afterwards.
    """
    mags = {k: (v.detach().abs() if k in signed else v.detach()) for k, v in tensors.items() if k != "z"}
    with torch.no_grad():
        magnitude = loop(**mags)
    if "z" in tensors:
        magnitude = magnitude * F.silu(tensors["z"].detach()).abs()
    return magnitude


def _close_grads(names, got, want) -> None:
    largest = max(float(w.abs().max()) for w in want if w.numel())
    for name, g, w in zip(names, got, want):
        _close(g, w, F32_BOUND, f"grad {name}", floor=1e-6 * largest)


@st.composite
def selective_case(draw):
    chunk = TORCH_SCAN_CHUNK
    length = draw(st.integers(1, 3 * chunk + chunk - 1))
    n = draw(st.integers(1, 64))
    groups = draw(st.sampled_from([0, 1, 2]))
    per_group = draw(st.integers(1, 2))
    d = max(1, groups) * per_group
    b = draw(st.integers(1, 2))
    dt_lo = draw(st.floats(1e-4, 10.0))
    dt_hi = draw(st.floats(dt_lo, 10.0))
    a_lo = draw(st.floats(1e-3, 20.0))
    a_hi = draw(st.floats(a_lo, 20.0))
    use_d, use_z = draw(st.booleans()), draw(st.booleans())
    seed = draw(st.integers(0, 2**31 - 1))
    gen = torch.Generator().manual_seed(seed)
    bc = (b, groups, n, length) if groups else (b, n, length)
    tensors = dict(
        u=torch.randn(b, d, length, generator=gen, dtype=torch.float64),
        delta=_log_uniform(gen, (b, d, length), dt_lo, dt_hi),
        A=-_log_uniform(gen, (d, n), a_lo, a_hi),
        B=torch.randn(*bc, generator=gen, dtype=torch.float64),
        C=torch.randn(*bc, generator=gen, dtype=torch.float64),
    )
    if use_d:
        tensors["D"] = torch.randn(d, generator=gen, dtype=torch.float64)
    if use_z:
        tensors["z"] = torch.randn(b, d, length, generator=gen, dtype=torch.float64)
    return tensors


@st.composite
def ssd_case(draw):
    chunk = draw(st.sampled_from([1, 8, 32, 64]))
    length = draw(st.integers(1, 3 * max(chunk, 64) + 17))
    n = draw(st.integers(1, 64))
    groups = draw(st.sampled_from([1, 2]))
    heads = groups * draw(st.integers(1, 2))
    p = draw(st.integers(1, 4))
    b = draw(st.integers(1, 2))
    dt_lo = draw(st.floats(1e-4, 10.0))
    dt_hi = draw(st.floats(dt_lo, 10.0))
    a_lo = draw(st.floats(1e-3, 20.0))
    a_hi = draw(st.floats(a_lo, 20.0))
    seed = draw(st.integers(0, 2**31 - 1))
    gen = torch.Generator().manual_seed(seed)
    tensors = dict(
        x=torch.randn(b, length, heads, p, generator=gen, dtype=torch.float64),
        dt=_log_uniform(gen, (b, length, heads), dt_lo, dt_hi),
        A=-_log_uniform(gen, (heads,), a_lo, a_hi),
        B=torch.randn(b, length, groups, n, generator=gen, dtype=torch.float64),
        C=torch.randn(b, length, groups, n, generator=gen, dtype=torch.float64),
    )
    if draw(st.booleans()):
        tensors["D"] = torch.randn(heads, generator=gen, dtype=torch.float64)
    return tensors, chunk


def _grads(out: torch.Tensor, leaves: list[torch.Tensor], grad: torch.Tensor) -> tuple[torch.Tensor, ...]:
    return torch.autograd.grad(out, leaves, grad.to(out.device, out.dtype))


@pytest.mark.parametrize("backend", BACKENDS)
@SETTINGS
@given(case=selective_case())
def test_selective_scan_float32_dangerous_range(backend, monkeypatch, case):
    use_backend(monkeypatch, backend)
    device = variant_device(backend)
    ref_in = {k: v.clone().requires_grad_() for k, v in case.items()}
    f32_in = {k: v.float().to(device).requires_grad_() for k, v in case.items()}
    # the loop sees exactly the float32-rounded values, so only the computation is compared
    ref_in = {k: v.float().double().requires_grad_() for k, v in ref_in.items()}
    with mock.patch.object(selective_scan_torch, "_BLOCK_ELEMENTS", 1):  # several recompute blocks
        out = ops.selective_scan(**f32_in)
        grad = torch.randn(out.shape, dtype=torch.float64)
        got = _grads(out, list(f32_in.values()), grad)
    ref = selective_scan_loop(**ref_in)
    want = torch.autograd.grad(ref, list(ref_in.values()), grad)
    assert out.dtype == torch.float32
    rounding = F32_BOUND * _term_magnitude(selective_scan_loop, ref_in, ("u", "B", "C", "D"))
    _close(out, ref.detach(), F32_BOUND, "output", floor=rounding)
    _close_grads(list(f32_in), got, want)


@pytest.mark.parametrize("backend", BACKENDS)
@SETTINGS
@given(case=ssd_case())
def test_ssd_float32_dangerous_range(backend, monkeypatch, case):
    use_backend(monkeypatch, backend)
    tensors, chunk = case
    f32_in = {k: v.float().to(variant_device(backend)).requires_grad_() for k, v in tensors.items()}
    ref_in = {k: v.float().double().requires_grad_() for k, v in tensors.items()}
    with mock.patch.object(ssd_torch, "_BLOCK_ELEMENTS", 1):
        out = ops.ssd(**f32_in, chunk_size=chunk)
        grad = torch.randn(out.shape, dtype=torch.float64)
        got = _grads(out, list(f32_in.values()), grad)
    ref = ssd_loop(**ref_in)
    want = torch.autograd.grad(ref, list(ref_in.values()), grad)
    assert out.dtype == torch.float32
    rounding = F32_BOUND * _term_magnitude(ssd_loop, ref_in, ("x", "B", "C", "D"))
    _close(out, ref.detach(), F32_BOUND, "output", floor=rounding)
    _close_grads(list(f32_in), got, want)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_inputs(backend, dtype, monkeypatch):
    use_backend(monkeypatch, backend)
    device = variant_device(backend)
    gen = torch.Generator().manual_seed(1)
    sel = dict(
        u=torch.randn(2, 8, 150, generator=gen), delta=torch.rand(2, 8, 150, generator=gen) * 2,
        A=-torch.rand(8, 16, generator=gen) * 10, B=torch.randn(2, 2, 16, 150, generator=gen),
        C=torch.randn(2, 2, 16, 150, generator=gen), D=torch.randn(8, generator=gen),
        z=torch.randn(2, 8, 150, generator=gen),
    )
    half = {k: v.to(device, dtype) for k, v in sel.items()}
    out = ops.selective_scan(**half)
    assert out.dtype == dtype
    _close(out, selective_scan_loop(**{k: v.cpu().double() for k, v in half.items()}), HALF_BOUND[dtype],
           "selective")
    leaves = {k: v.clone().requires_grad_() for k, v in half.items()}
    ops.selective_scan(**leaves).float().sum().backward()
    assert all(v.grad is not None and v.grad.dtype == dtype and torch.isfinite(v.grad).all() for v in leaves.values())

    ssd_in = dict(
        x=torch.randn(1, 150, 4, 8, generator=gen), dt=torch.rand(1, 150, 4, generator=gen),
        A=-torch.rand(4, generator=gen) * 10, B=torch.randn(1, 150, 1, 32, generator=gen),
        C=torch.randn(1, 150, 1, 32, generator=gen),
    )
    half = {k: v.to(device, dtype) for k, v in ssd_in.items()}
    out = ops.ssd(**half, chunk_size=64)
    assert out.dtype == dtype
    _close(out, ssd_loop(**{k: v.cpu().double() for k, v in half.items()}), HALF_BOUND[dtype], "ssd")
