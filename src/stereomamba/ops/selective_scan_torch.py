"""Pure-PyTorch Mamba-1 selective scan core: ``y_t = <C_t, h_t>``, ``h_t = exp(delta_t A) h_{t-1} + delta_t B_t u_t``.

Numerics: every decay is a product of factors exp(delta*A) <= 1, so nothing overflows whatever
A*delta is (no division by cumulated decays; underflow to 0 is the correct limit).

On accelerators, inside a chunk of ``chunk`` tokens the recurrence is solved by a log-depth
(Hillis-Steele) scan over (decay, input) pairs, vectorised over every chunk at once; the state
is then carried across chunks with one multiply-add per chunk. On CPU, where that scan's extra
memory traffic costs more than it saves (measured: slower than a plain loop), a block is
stepped token by token instead. Either way blocks are differentiated by recomputation (see
blockwise.py), so memory stays linear in L. The compiled C++ kernel is the fast CPU path;
this module is the fallback where no compiler exists, and the default on CUDA.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .blockwise import run_blockwise

# tokens per block: bounds the (batch, dim, N, block) temporaries kept for one block's backward
_BLOCK_ELEMENTS = 1 << 22
# CPU tensors step token by token (see above); tests switch this off to cover the chunked path
STEPWISE_ON_CPU = True


def _inclusive_scan(decay: torch.Tensor, inp: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Along the last dim: cumulative decay products and states of h_t = a_t h_{t-1} + x_t from h = 0."""
    length = decay.shape[-1]
    step = 1
    while step < length:
        inp = torch.cat([inp[..., :step], torch.addcmul(inp[..., step:], decay[..., step:], inp[..., :-step])], -1)
        decay = torch.cat([decay[..., :step], decay[..., step:] * decay[..., :-step]], -1)
        step *= 2
    return decay, inp


def _scan_block_stepwise(
    state: torch.Tensor | None, seq: list[torch.Tensor], static: list[torch.Tensor]
) -> tuple[torch.Tensor, torch.Tensor]:
    u, delta, B, C = seq
    (A,) = static
    b, d, length = u.shape
    groups, n = B.shape[1], A.shape[1]
    per_group = d // groups
    A4 = A.view(groups, per_group, n)
    h = state.view(b, groups, per_group, n) if state is not None else u.new_zeros(b, groups, per_group, n)
    du = (delta * u).view(b, groups, per_group, length)
    dl = delta.view(b, groups, per_group, length)
    ys = []
    # unbind once: indexing a token per step would make the backward rebuild full-size gradients
    for dt, x, Bt, Ct in zip(dl.unbind(-1), du.unbind(-1), B.unbind(-1), C.unbind(-1)):
        h = torch.addcmul(x.unsqueeze(-1) * Bt.unsqueeze(2), torch.exp(dt.unsqueeze(-1) * A4), h)
        ys.append((h * Ct.unsqueeze(2)).sum(-1))
    return torch.stack(ys, -1).reshape(b, d, length), h.reshape(b, d, n)


def _scan_block(
    state: torch.Tensor | None, seq: list[torch.Tensor], static: list[torch.Tensor], chunk: int
) -> tuple[torch.Tensor, torch.Tensor]:
    u, delta, B, C = seq
    (A,) = static
    b, d, length = u.shape
    groups, n = B.shape[1], A.shape[1]
    per_group = d // groups
    dl = delta.view(b, groups, per_group, 1, length)
    decay = torch.exp(dl * A.view(1, groups, per_group, n, 1))
    inp = (dl * u.view(b, groups, per_group, 1, length)) * B.view(b, groups, 1, n, length)
    pad = (-length) % chunk
    if pad:
        # decay 1 and input 0 leave the state untouched, so the end state stays exact
        decay = F.pad(decay, (0, pad), value=1.0)
        inp = F.pad(inp, (0, pad))
    n_chunks = (length + pad) // chunk
    decay = decay.reshape(b, groups, per_group, n, n_chunks, chunk)
    inp = inp.reshape(b, groups, per_group, n, n_chunks, chunk)
    decay, inp = _inclusive_scan(decay, inp)
    h = state.view(b, groups, per_group, n) if state is not None else torch.zeros_like(inp[..., 0, 0])
    chunk_starts = []
    for c in range(n_chunks):
        chunk_starts.append(h)
        h = torch.addcmul(inp[..., c, -1], decay[..., c, -1], h)
    states = torch.addcmul(inp, decay, torch.stack(chunk_starts, -1).unsqueeze(-1))
    states = states.reshape(b, groups, per_group, n, n_chunks * chunk)[..., :length]
    y = (states * C.view(b, groups, 1, n, length)).sum(3)
    return y.reshape(b, d, length), h.reshape(b, d, n)


def scan_core_torch(
    u: torch.Tensor, delta: torch.Tensor, A: torch.Tensor, B: torch.Tensor, C: torch.Tensor, chunk: int = 32
) -> torch.Tensor:
    """u, delta (b, d, L); A (d, N); B, C (b, g, N, L), all one floating dtype -> y (b, d, L)."""
    b, d, length = u.shape
    n = A.shape[1]
    tracing = torch.jit.is_tracing()
    if tracing:
        # an exported graph unrolls every Python loop: 64-token chunks keep it small
        chunk = 64
    block = max(chunk, (_BLOCK_ELEMENTS // max(1, b * d * n)) // chunk * chunk)

    def step(state, blocks, stat):
        if u.device.type == "cpu" and STEPWISE_ON_CPU and not tracing:
            return _scan_block_stepwise(state, blocks, stat)
        return _scan_block(state, blocks, stat, chunk)

    return run_blockwise(step, [u, delta, B, C], [2, 2, 3, 3], [A], out_dim=2, block_len=block)
