"""selective_scan / ssd against sequential float64 loops, for every backend usable here."""

from __future__ import annotations

import pytest
import torch

from ops_reference_loops import backend_variants, selective_scan_loop, ssd_loop, use_backend
from stereomamba import ops
from stereomamba.ops import backends, selective_scan_torch, ssd_torch


@pytest.fixture(params=backend_variants())
def backend(request, monkeypatch) -> str:
    use_backend(monkeypatch, request.param)
    return request.param


def _selective_inputs(b, d, length, n, groups, seed=0, dtype=torch.float64, dt_scale=1.0, a_scale=5.0):
    gen = torch.Generator().manual_seed(seed)
    shape_bc = (b, groups, n, length) if groups else (b, n, length)
    return dict(
        u=torch.randn(b, d, length, generator=gen, dtype=dtype),
        delta=torch.rand(b, d, length, generator=gen, dtype=dtype) * dt_scale,
        A=-torch.rand(d, n, generator=gen, dtype=dtype) * a_scale - 1e-3,
        B=torch.randn(*shape_bc, generator=gen, dtype=dtype),
        C=torch.randn(*shape_bc, generator=gen, dtype=dtype),
    )


def _assert_grads_match(out, ref, inputs):
    grad = torch.randn_like(ref)
    got = torch.autograd.grad(out, inputs, grad.to(out.dtype))
    want = torch.autograd.grad(ref, inputs, grad)
    for name_idx, (g, w) in enumerate(zip(got, want)):
        scale = w.abs().max().clamp_min(1.0)
        assert ((g - w).abs().max() / scale) < 1e-6, f"gradient {name_idx} differs"


@pytest.mark.parametrize("use_z", [False, True])
@pytest.mark.parametrize("use_d", [False, True])
@pytest.mark.parametrize("groups", [0, 1, 3])
def test_selective_scan_matches_loop(backend, groups, use_d, use_z):
    inp = _selective_inputs(2, 6, 37, 4, groups)
    extra = dict(
        D=torch.randn(6, dtype=torch.float64) if use_d else None,
        z=torch.randn(2, 6, 37, dtype=torch.float64) if use_z else None,
        delta_bias=torch.randn(6, dtype=torch.float64),
        delta_softplus=True,
    )
    leaves = {k: v.requires_grad_() for k, v in {**inp, **extra}.items() if isinstance(v, torch.Tensor)}
    out = ops.selective_scan(**inp, **extra)
    ref = selective_scan_loop(**inp, **extra)
    assert out.shape == (2, 6, 37) and out.dtype == torch.float64
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)
    _assert_grads_match(out, ref, list(leaves.values()))


def test_selective_scan_many_blocks(backend, monkeypatch):
    """Force tiny blocks so the recompute-per-block backward carries state across many blocks."""
    monkeypatch.setattr(selective_scan_torch, "_BLOCK_ELEMENTS", 64)
    inp = {k: v.requires_grad_() for k, v in _selective_inputs(1, 4, 203, 3, 2).items()}
    out = ops.selective_scan(**inp)
    ref = selective_scan_loop(**inp)
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)
    _assert_grads_match(out, ref, list(inp.values()))


@pytest.mark.parametrize("length", [1, 2, 300, 1030])
@pytest.mark.parametrize("groups", [1, 2])
def test_selective_scan_one_state(backend, length, groups):
    # N = 1 (the tiny model) has its own C++ path: decays vectorised over t, only the recurrence
    # sequential; lengths over the forward's 256-token tile carry the state across tiles
    inp = {k: v.requires_grad_() for k, v in _selective_inputs(2, 4, length, 1, groups, seed=5).items()}
    out = ops.selective_scan(**inp, delta_bias=None)
    ref = selective_scan_loop(**inp)
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)
    _assert_grads_match(out, ref, list(inp.values()))


@pytest.mark.parametrize("length", [1, 2, 31, 64, 65])
def test_selective_scan_lengths(backend, length):
    inp = _selective_inputs(1, 3, length, 2, 1)
    torch.testing.assert_close(ops.selective_scan(**inp), selective_scan_loop(**inp), rtol=1e-10, atol=1e-10)


def _ssd_inputs(b, length, heads, p, groups, n, seed=0, dtype=torch.float64):
    gen = torch.Generator().manual_seed(seed)
    return dict(
        x=torch.randn(b, length, heads, p, generator=gen, dtype=dtype),
        dt=torch.rand(b, length, heads, generator=gen, dtype=dtype),
        A=-torch.rand(heads, generator=gen, dtype=dtype) * 4 - 1e-3,
        B=torch.randn(b, length, groups, n, generator=gen, dtype=dtype),
        C=torch.randn(b, length, groups, n, generator=gen, dtype=dtype),
    )


@pytest.mark.parametrize("chunk", [1, 16, 64])
@pytest.mark.parametrize("groups", [1, 2])
@pytest.mark.parametrize("d_shape", [None, "h", "hp"])
def test_ssd_matches_loop(backend, chunk, groups, d_shape):
    inp = _ssd_inputs(2, 70, 4, 3, groups, 5)
    D = {None: None, "h": torch.randn(4, dtype=torch.float64), "hp": torch.randn(4, 3, dtype=torch.float64)}[d_shape]
    extra = dict(D=D, dt_bias=torch.randn(4, dtype=torch.float64), dt_softplus=True)
    leaves = [v.requires_grad_() for v in [*inp.values(), *(t for t in extra.values() if isinstance(t, torch.Tensor))]]
    out = ops.ssd(**inp, chunk_size=chunk, **extra)
    ref = ssd_loop(**inp, **extra)
    assert out.shape == inp["x"].shape and out.dtype == torch.float64
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)
    _assert_grads_match(out, ref, leaves)


def test_ssd_many_blocks(backend, monkeypatch):
    monkeypatch.setattr(ssd_torch, "_BLOCK_ELEMENTS", 1)
    inp = {k: v.requires_grad_() for k, v in _ssd_inputs(1, 53, 2, 2, 1, 3).items()}
    out = ops.ssd(**inp, chunk_size=8)
    ref = ssd_loop(**inp)
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)
    _assert_grads_match(out, ref, list(inp.values()))


def test_ssd_length_one(backend):
    inp = _ssd_inputs(1, 1, 2, 2, 1, 3)
    torch.testing.assert_close(ops.ssd(**inp, chunk_size=256), ssd_loop(**inp), rtol=1e-10, atol=1e-10)


def test_ssd_clamps_negative_steps_at_zero_like_mamba_ssm(backend):
    # mamba_chunk_scan_combined's default dt_limit=(0, inf): a negative step (no softplus) is a
    # zero step, not a growth factor exp(-dt A) > 1, and no gradient flows through the clamp
    import numpy as np

    inp = _ssd_inputs(1, 40, 2, 3, 1, 4)
    inp["dt"] = inp["dt"] - 0.5  # about half the steps negative
    negative = inp["dt"] < 0
    leaves = [v.requires_grad_() for v in inp.values()]
    out = ops.ssd(**inp, chunk_size=16)
    zeroed = {**inp, "dt": inp["dt"].detach().clamp_min(0)}
    expected = ssd_loop(**zeroed)
    torch.testing.assert_close(out, expected, rtol=1e-10, atol=1e-10)
    (grad_dt,) = torch.autograd.grad(out.sum(), [leaves[1]])
    assert negative.any() and (grad_dt[negative] == 0).all() and (grad_dt[~negative] != 0).any()
    assert ops.ssd(**{k: v.detach() for k, v in inp.items()}, chunk_size=np.int64(16)).shape == out.shape


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(delta=torch.zeros(1, 4, 9)), "delta must have shape"),
        (dict(A=torch.zeros(3, 2)), "A must be"),
        (dict(B=torch.zeros(1, 3, 2, 10)), "not divisible"),
        (dict(D=torch.zeros(5)), "D must have shape"),
    ],
)
def test_selective_scan_rejects_bad_shapes(change, message):
    inp = dict(u=torch.zeros(1, 4, 10), delta=torch.zeros(1, 4, 10), A=-torch.ones(4, 2),
               B=torch.zeros(1, 2, 10), C=torch.zeros(1, 2, 10))
    inp.update(change)
    with pytest.raises(ValueError, match=message):
        ops.selective_scan(**inp)


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(x=torch.zeros(1, 0, 4, 2, dtype=torch.int64), dt=torch.zeros(1, 0, 4), B=torch.zeros(1, 0, 1, 3),
              C=torch.zeros(1, 0, 1, 3)), "float"),  # an empty sequence is still checked
        (dict(D=torch.zeros(4, device="meta")), "D is on meta"),
        (dict(chunk_size=True), "chunk_size must be a positive int"),
        (dict(chunk_size=0), "chunk_size must be a positive int"),
        (dict(chunk_size=4.0), "chunk_size must be a positive int"),
        (dict(dt=torch.zeros(1, 6, 3)), "dt must have shape"),
    ],
)
def test_ssd_rejects_bad_inputs(change, message):
    inp = dict(x=torch.zeros(1, 6, 4, 2), dt=torch.zeros(1, 6, 4), A=-torch.ones(4), B=torch.zeros(1, 6, 1, 3),
               C=torch.zeros(1, 6, 1, 3), chunk_size=4)
    inp.update(change)
    with pytest.raises(ValueError, match=message):
        ops.ssd(**inp)


def test_forced_unusable_backend_is_an_error(monkeypatch):
    monkeypatch.setenv(backends.ENV_VAR, "mamba_ssm")
    inp = _selective_inputs(1, 2, 4, 2, 1)
    with pytest.raises(RuntimeError, match="mamba_ssm cannot run here"):
        ops.selective_scan(**inp)
    monkeypatch.setenv(backends.ENV_VAR, "nonsense")
    with pytest.raises(ValueError, match="not one of"):
        ops.selective_scan(**inp)


@pytest.mark.parametrize("wanted", ["u", "delta", "A", "B", "C"])
def test_gradients_reach_each_input_alone_across_blocks(backend, monkeypatch, wanted):
    # one input requiring grad: the first block's state may then carry no graph at all (only C)
    monkeypatch.setattr(selective_scan_torch, "_BLOCK_ELEMENTS", 64)
    monkeypatch.setattr(ssd_torch, "_BLOCK_ELEMENTS", 1)
    inp = _selective_inputs(1, 4, 203, 3, 2)
    inp[wanted].requires_grad_()
    _assert_grads_match(ops.selective_scan(**inp), selective_scan_loop(**inp), [inp[wanted]])
    ssd_in = _ssd_inputs(1, 53, 2, 2, 1, 3)
    name = {"u": "x", "delta": "dt"}.get(wanted, wanted)
    ssd_in[name].requires_grad_()
    _assert_grads_match(ops.ssd(**ssd_in, chunk_size=8), ssd_loop(**ssd_in), [ssd_in[name]])


def test_empty_batches_and_sequences_differentiate_to_zero(backend):
    for b, length in ((0, 5), (1, 0)):
        inp = {k: v.requires_grad_() for k, v in _selective_inputs(b, 4, length, 2, 1).items()}
        out = ops.selective_scan(**inp)
        assert out.shape == (b, 4, length)
        out.sum().backward()  # the C++ kernel used to divide by the batch size here
        assert all(t.grad is not None and not t.grad.any() for t in inp.values())
        ssd_in = {k: v.requires_grad_() for k, v in _ssd_inputs(b, length, 2, 2, 1, 3).items()}
        y = ops.ssd(**ssd_in, chunk_size=8)
        y.sum().backward()
        assert y.shape == ssd_in["x"].shape and all(not t.grad.any() for t in ssd_in.values())


def test_a_second_derivative_is_refused_not_wrong(backend):
    inp = _selective_inputs(1, 4, 40, 2, 1)
    inp["delta"].requires_grad_()
    out = ops.selective_scan(**inp, delta_softplus=True).sum()
    # the scans' backward builds no graph: create_graph=True would give a partial second derivative
    with pytest.raises(RuntimeError, match="second derivatives through stereomamba"):
        torch.autograd.grad(out, inp["delta"], create_graph=True)
    (g,) = torch.autograd.grad(ops.selective_scan(**inp, delta_softplus=True).sum(), inp["delta"])
    assert torch.isfinite(g).all()
