"""Pure-PyTorch Mamba-2 SSD core (scalar decay per head), chunked exactly like the reference kernels.

``h_t = exp(dt_t A) h_{t-1} + dt_t x_t B_t^T`` (P x N per head), ``y_t = h_t C_t``.
Within a chunk the causal term uses the segment sums of dt*A over (j, i] (i >= j), summed
segment by segment for precision, so only exp of non-positive numbers is taken; the state is carried chunk to chunk with exp(cs_last).
Blocks of chunks are differentiated by recomputation (blockwise.py): memory is linear in L.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .blockwise import run_blockwise

# chunks per block: bounds the (batch, heads, chunk, chunk) temporaries kept for one block's backward
_BLOCK_ELEMENTS = 1 << 22


def _segment_sums(log_decay: torch.Tensor) -> torch.Tensor:
    """[..., i, j] = sum_{j < k <= i} log_decay[..., k] (for i >= j; garbage above the diagonal).

    Summing only the terms inside each segment, instead of subtracting two long cumulative
    sums, keeps the segment's own precision: cs_i - cs_j loses digits once |cs| is large,
    and so do the gradients that flow back through the difference.
    """
    chunk = log_decay.shape[-1]
    strictly_below = torch.ones(chunk, chunk, dtype=torch.bool, device=log_decay.device).tril(-1)
    terms = log_decay.unsqueeze(-1).expand(*log_decay.shape, chunk).masked_fill(~strictly_below, 0.0)
    return torch.cumsum(terms, dim=-2)


def _ssd_block(
    state: torch.Tensor | None, seq: list[torch.Tensor], static: list[torch.Tensor], chunk: int
) -> tuple[torch.Tensor, torch.Tensor]:
    x, dt, B, C = seq
    (A,) = static
    b, length, heads, p = x.shape
    groups, n = B.shape[2], B.shape[3]
    per_group = heads // groups
    pad = (-length) % chunk
    if pad:
        # dt = 0 means decay 1 and no input: the padded tail leaves the state exact
        x, dt = F.pad(x, (0, 0, 0, 0, 0, pad)), F.pad(dt, (0, 0, 0, pad))
        B, C = F.pad(B, (0, 0, 0, 0, 0, pad)), F.pad(C, (0, 0, 0, 0, 0, pad))
    nc = (length + pad) // chunk
    # (b, nc, g, hg, T, P) etc.: heads split into (group, head-in-group) so B/C broadcast
    xc = x.reshape(b, nc, chunk, groups, per_group, p).permute(0, 1, 3, 4, 2, 5)
    dtc = dt.reshape(b, nc, chunk, groups, per_group).permute(0, 1, 3, 4, 2)
    Bc = B.reshape(b, nc, chunk, groups, n).permute(0, 1, 3, 2, 4).unsqueeze(3)  # (b,nc,g,1,T,N)
    Cc = C.reshape(b, nc, chunk, groups, n).permute(0, 1, 3, 2, 4).unsqueeze(3)
    log_decay = dtc * A.view(groups, per_group, 1)  # (b,nc,g,hg,T), <= 0
    cs = torch.cumsum(log_decay, dim=-1)
    seg = _segment_sums(log_decay)  # [i, j] = sum of log_decay over (j, i]
    causal = torch.ones(chunk, chunk, dtype=torch.bool, device=x.device).tril()
    decay_ij = torch.exp(seg.masked_fill(~causal, float("-inf")))
    scores = (Cc @ Bc.transpose(-1, -2)) * decay_ij * dtc.unsqueeze(-2)  # (b,nc,g,hg,T,T)
    y = scores @ xc
    # state contributed by each chunk alone, decayed to the chunk's end
    weight = (decay_ij[..., -1, :] * dtc).unsqueeze(-1)
    chunk_states = (xc * weight).transpose(-1, -2) @ Bc  # (b,nc,g,hg,P,N)
    chunk_decay = torch.exp(cs[..., -1]).unsqueeze(-1).unsqueeze(-1)  # (b,nc,g,hg,1,1)
    h = state.view(b, groups, per_group, p, n) if state is not None else torch.zeros_like(chunk_states[:, 0])
    starts = []
    for c in range(nc):
        starts.append(h)
        h = torch.addcmul(chunk_states[:, c], chunk_decay[:, c], h)
    start_states = torch.stack(starts, 1)  # (b,nc,g,hg,P,N)
    y = y + (Cc @ start_states.transpose(-1, -2)) * torch.exp(cs).unsqueeze(-1)
    y = y.permute(0, 1, 4, 2, 3, 5).reshape(b, nc * chunk, heads, p)[:, :length]
    return y, h.reshape(b, heads, p, n)


def ssd_core_torch(
    x: torch.Tensor, dt: torch.Tensor, A: torch.Tensor, B: torch.Tensor, C: torch.Tensor, chunk: int
) -> torch.Tensor:
    """x (b, L, h, P); dt (b, L, h) (final, after bias/softplus); A (h,); B, C (b, L, g, N) -> (b, L, h, P)."""
    b, _, heads, _ = x.shape
    if x.device.type == "cpu":
        # on CPU the (chunk x chunk) work dominates beyond 64; the result does not depend on it
        chunk = min(chunk, 64)
    chunks_per_block = max(1, _BLOCK_ELEMENTS // max(1, b * heads * chunk * chunk))
    block = chunk * chunks_per_block

    def step(state, blocks, stat):
        return _ssd_block(state, blocks, stat, chunk)

    return run_blockwise(step, [x, dt, B, C], [1, 1, 1, 1], [A], out_dim=1, block_len=block)
