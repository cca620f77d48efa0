"""Run a recurrence block by block and differentiate it by recomputing one block at a time.

Autograd through a whole scan keeps several float32 values per (token, channel, state) element,
which is the memory wall for d_state 16 (see shared/spec/cpu-measurements.md). Here the forward
pass keeps only the inputs and the recurrent state at each block boundary; the backward pass
walks the blocks in reverse, re-runs one block under autograd, and hands the gradient of its
incoming state to the block before it. Peak memory is one block's graph plus O(L) inputs.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

# step(state_in or None, seq_blocks, static) -> (out_block, state_out)
StepFn = Callable[[torch.Tensor | None, list[torch.Tensor], list[torch.Tensor]], tuple[torch.Tensor, torch.Tensor]]


def _forward_blocks(step: StepFn, seq: Sequence[torch.Tensor], seq_dims: Sequence[int],
                    static: Sequence[torch.Tensor], out_dim: int, block_len: int
                    ) -> tuple[torch.Tensor, list[int], list[torch.Tensor | None]]:
    """Run the blocks in order; returns (output, block starts, incoming state of each block)."""
    length = seq[0].shape[seq_dims[0]]
    starts = list(range(0, length, block_len))
    outs, boundaries = [], []
    state: torch.Tensor | None = None
    for start in starts:
        boundaries.append(state)
        blocks = [t.narrow(dim, start, min(block_len, length - start)) for t, dim in zip(seq, seq_dims)]
        out, state = step(state, blocks, list(static))
        outs.append(out)
    return (torch.cat(outs, dim=out_dim) if len(outs) > 1 else outs[0]), starts, boundaries


def refuse_double_backward() -> None:
    """Called first in a scan's backward: that backward builds no graph of its own, so under
    ``create_graph=True`` (grad mode on in the backward) a second derivative would silently miss
    the scan's part; raise instead."""
    if torch.is_grad_enabled():
        raise RuntimeError("second derivatives through stereomamba's scans are not supported (their "
                           "backward is not itself differentiable); use create_graph=False")


class _Blockwise(torch.autograd.Function):
    @staticmethod
    def forward(ctx, step, seq_dims, out_dim, block_len, n_seq, *tensors):  # type: ignore[override]
        seq, static = list(tensors[:n_seq]), list(tensors[n_seq:])
        out, starts, boundaries = _forward_blocks(step, seq, seq_dims, static, out_dim, block_len)
        ctx.step, ctx.seq_dims, ctx.out_dim, ctx.block_len, ctx.n_seq = step, seq_dims, out_dim, block_len, n_seq
        ctx.starts, ctx.length = starts, seq[0].shape[seq_dims[0]]
        ctx.has_state = [s is not None for s in boundaries]
        ctx.save_for_backward(*tensors, *[s for s in boundaries if s is not None])
        return out

    @staticmethod
    def backward(ctx, grad_out):  # type: ignore[override]
        refuse_double_backward()
        saved = ctx.saved_tensors
        n_in = len(saved) - sum(ctx.has_state)
        tensors, states_iter = saved[:n_in], iter(saved[n_in:])
        boundaries = [next(states_iter) if has else None for has in ctx.has_state]
        seq, static = tensors[: ctx.n_seq], tensors[ctx.n_seq :]
        static_req = [s.detach().requires_grad_(s.requires_grad) for s in static]
        static_grads: list[torch.Tensor | None] = [None] * len(static)
        seq_grads: list[list[torch.Tensor]] = [[] for _ in seq]
        grad_state: torch.Tensor | None = None
        for idx in reversed(range(len(ctx.starts))):
            start = ctx.starts[idx]
            size = min(ctx.block_len, ctx.length - start)
            blocks = [
                t.narrow(dim, start, size).detach().requires_grad_(t.requires_grad)
                for t, dim in zip(seq, ctx.seq_dims)
            ]
            state_in = boundaries[idx]
            if state_in is not None:
                state_in = state_in.detach().requires_grad_(True)
            with torch.enable_grad():
                out, state_out = ctx.step(state_in, blocks, static_req)
            pairs = [(out, grad_out.narrow(ctx.out_dim, start, size))]
            if grad_state is not None:
                pairs.append((state_out, grad_state))
            # an output none of the differentiated inputs reaches carries no graph (the state of
            # the first block when only C requires grad): leave it out rather than fail
            pairs = [(o, g) for o, g in pairs if o.requires_grad]
            wrt = [x for x in [state_in, *blocks, *static_req] if x is not None and x.requires_grad]
            if pairs:
                found = torch.autograd.grad([o for o, _ in pairs], wrt, [g for _, g in pairs], allow_unused=True)
            else:
                found = (None,) * len(wrt)
            got = iter(found)
            grad_state = next(got) if state_in is not None else None
            for i, blk in enumerate(blocks):
                g = next(got) if blk.requires_grad else None
                seq_grads[i].append(torch.zeros_like(blk) if g is None else g)
            for i, s in enumerate(static_req):
                if s.requires_grad:
                    g = next(got)
                    if g is not None:
                        static_grads[i] = g if static_grads[i] is None else static_grads[i] + g
        out_seq: list[torch.Tensor | None] = []
        for i, t in enumerate(seq):
            out_seq.append(torch.cat(seq_grads[i][::-1], dim=ctx.seq_dims[i]) if t.requires_grad else None)
        return (None, None, None, None, None, *out_seq, *static_grads)


def run_blockwise(
    step: StepFn,
    seq: Sequence[torch.Tensor],
    seq_dims: Sequence[int],
    static: Sequence[torch.Tensor],
    out_dim: int,
    block_len: int,
) -> torch.Tensor:
    """Apply ``step`` over consecutive blocks of the sequence tensors, carrying its state.

    ``seq[i]`` is split along ``seq_dims[i]``; ``static`` tensors are passed whole to every
    block; block outputs are concatenated along ``out_dim``.
    """
    if block_len < 1:
        raise ValueError(f"block_len must be >= 1, got {block_len}")
    needs_grad = torch.is_grad_enabled() and any(t.requires_grad for t in (*seq, *static))
    if torch.jit.is_tracing() or not needs_grad:
        # no backward to save memory for; tracing (ONNX export) must see plain tensor ops,
        # not a Python autograd.Function it cannot export
        return _forward_blocks(step, seq, seq_dims, static, out_dim, block_len)[0]
    return _Blockwise.apply(step, tuple(seq_dims), out_dim, block_len, len(seq), *seq, *static)
