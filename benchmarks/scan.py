"""Speed and memory of stereomamba.ops at the paper model's sizes, against a per-step PyTorch loop.

    OMP_WAIT_POLICY=PASSIVE python benchmarks/scan.py [--lengths 8192 81920] [--torch-max-length 8192]
    python benchmarks/scan.py --device cuda [--dtype bfloat16]

Rows: SS2D stage 1 (batch 1, 4 directions x 192 channels = 768, N 16, B/C in 4 groups) and the
cross SSD (16 heads x 16, N 64, one group, chunk 256). Columns: ms per call forward and
forward+backward (best of --repeats: other jobs only ever slow a call down), the per-step loop
measured in the same run the same way, the
speed-ups, and the peak memory added by one forward+backward (on CPU the Linux VmHWM after
resetting it, on CUDA torch's peak allocation). Each row runs in a fresh process so that one
row's freed memory cannot hide the next row's peak. Rows use the automatic backend choice, plus the pure-PyTorch backend up
to --torch-max-length tokens.

The per-step loop is timed on at most --loop-steps tokens and scaled linearly to L (its cost per
token is constant); the table marks those figures with "~". This is a benchmark that prints
figures, not a test: on a shared machine the numbers are noisy.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch
import torch.nn.functional as F
from tqdm import tqdm

from stereomamba import ops
from stereomamba.ops import backends


def _rss_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return 0


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _peak_mib(fn: Callable[[], object], device: torch.device) -> float:
    """Extra peak memory of one call in MiB: CUDA allocations, or RSS on CPU (Linux only)."""
    if device.type == "cuda":
        _sync(device)
        torch.cuda.reset_peak_memory_stats(device)
        before = torch.cuda.memory_allocated(device)
        fn()
        _sync(device)
        return (torch.cuda.max_memory_allocated(device) - before) / 2**20
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return float("nan")
    before = _rss_kib("VmRSS")
    fn()
    return (_rss_kib("VmHWM") - before) / 1024


def _best_ms(fn: Callable[[], object], repeats: int, device: torch.device) -> float:
    """Fastest of ``repeats`` calls: other jobs on a shared machine only ever slow a call down."""
    times = []
    for _ in range(repeats):
        _sync(device)
        start = time.perf_counter()
        fn()
        _sync(device)  # CUDA calls return before the kernels finish
        times.append((time.perf_counter() - start) * 1e3)
    return min(times)


def ss2d_inputs(length: int) -> dict[str, torch.Tensor]:
    d, n, gen = 4 * 192, 16, torch.Generator().manual_seed(0)
    return dict(
        u=torch.randn(1, d, length, generator=gen),
        delta=torch.randn(1, d, length, generator=gen) - 3.0,
        A=-torch.arange(1, n + 1, dtype=torch.float32).repeat(d, 1),
        B=torch.randn(1, 4, n, length, generator=gen),
        C=torch.randn(1, 4, n, length, generator=gen),
        D=torch.ones(d),
        delta_bias=torch.rand(d, generator=gen) - 4.0,
    )


def ssd_inputs(length: int) -> dict[str, torch.Tensor]:
    heads, p, n, gen = 16, 16, 64, torch.Generator().manual_seed(0)
    return dict(
        x=torch.randn(1, length, heads, p, generator=gen),
        dt=torch.randn(1, length, heads, generator=gen) - 3.0,
        A=-torch.linspace(1, 16, heads),
        B=torch.randn(1, length, 1, n, generator=gen),
        C=torch.randn(1, length, 1, n, generator=gen),
        D=torch.ones(heads),
        dt_bias=torch.rand(heads, generator=gen) - 4.0,
    )


def ss2d_loop(u, delta, A, B, C, D, delta_bias):
    """Per-step Mamba-1 loop (what VMamba falls back to on CPU): one token per iteration.

    Tokens are taken with one ``unbind`` so that the backward does not rebuild a full-size
    gradient per step (that would make the loop quadratic and the comparison unfair).
    """
    delta = F.softplus(delta + delta_bias[:, None])
    per_group = u.shape[1] // B.shape[1]
    Bs = B.repeat_interleave(per_group, 1).unbind(-1)
    Cs = C.repeat_interleave(per_group, 1).unbind(-1)
    h = u.new_zeros(u.shape[0], u.shape[1], A.shape[1])
    ys = []
    for dt, ut, Bt, Ct in zip(delta.unbind(-1), u.unbind(-1), Bs, Cs):
        h = torch.exp(dt[..., None] * A) * h + (dt * ut)[..., None] * Bt
        ys.append((h * Ct).sum(-1))
    return torch.stack(ys, -1) + u * D[:, None]


def ssd_loop(x, dt, A, B, C, D, dt_bias):
    """Per-step Mamba-2 loop: one token per iteration, P x N state per head."""
    dt = F.softplus(dt + dt_bias)
    per_group = x.shape[2] // B.shape[2]
    Bs = B.repeat_interleave(per_group, 2).unbind(1)
    Cs = C.repeat_interleave(per_group, 2).unbind(1)
    h = x.new_zeros(x.shape[0], x.shape[2], x.shape[3], B.shape[-1])
    ys = []
    for dtt, xt, Bt, Ct in zip(dt.unbind(1), x.unbind(1), Bs, Cs):
        h = torch.exp(dtt * A)[..., None, None] * h + (dtt[..., None] * xt)[..., None] * Bt[:, :, None]
        ys.append((h * Ct[:, :, None]).sum(-1))
    return torch.stack(ys, 1) + x * D[:, None]


def _ours(kind: str) -> Callable[..., torch.Tensor]:
    if kind == "ss2d":
        return lambda **kw: ops.selective_scan(**kw, delta_softplus=True)
    return lambda **kw: ops.ssd(**kw, chunk_size=256, dt_softplus=True)


def _fwd_bwd(fn: Callable[..., torch.Tensor], inputs: dict[str, torch.Tensor]) -> Callable[[], None]:
    def run() -> None:
        leaves = {k: v.detach().requires_grad_() for k, v in inputs.items()}
        fn(**leaves).sum().backward()

    return run


def _forward(fn: Callable[..., torch.Tensor], inputs: dict[str, torch.Tensor]) -> Callable[[], None]:
    def run() -> None:
        with torch.no_grad():
            fn(**inputs)

    return run


def _truncate(kind: str, inputs: dict[str, torch.Tensor], steps: int) -> dict[str, torch.Tensor]:
    seq_dim = {"ss2d": {"u": 2, "delta": 2, "B": 3, "C": 3}, "ssd": {"x": 1, "dt": 1, "B": 1, "C": 1}}[kind]
    return {k: (v.narrow(seq_dim[k], 0, steps).contiguous() if k in seq_dim else v) for k, v in inputs.items()}


def _on(inputs: dict[str, torch.Tensor], device: torch.device, dtype: torch.dtype) -> dict[str, torch.Tensor]:
    """Inputs on ``device``; the activations in ``dtype``, the parameters (A, D, biases) kept float32
    as a model under autocast passes them."""
    params = {"A", "D", "delta_bias", "dt_bias"}
    return {k: v.to(device, torch.float32 if k in params else dtype) for k, v in inputs.items()}


def measure(kind: str, length: int, backend: str, repeats: int, loop_steps: int, device_name: str = "cpu",
            dtype_name: str = "float32") -> dict[str, object]:
    device, dtype = torch.device(device_name), getattr(torch, dtype_name)
    inputs = _on((ss2d_inputs if kind == "ss2d" else ssd_inputs)(length), device, dtype)
    os.environ[backends.ENV_VAR] = backend
    chosen = backends.choose(device)
    ours = _ours(kind)
    _fwd_bwd(ours, _truncate(kind, inputs, min(length, 64)))()  # warm-up (loads the C++ kernel)
    _fwd_bwd(ours, inputs)()  # and at full size (CUDA: allocator, Triton autotuning)
    row: dict[str, object] = dict(kind=kind, L=length, backend=chosen, device=str(device), dtype=dtype_name)
    row["peak_fwdbwd_mib"] = _peak_mib(_fwd_bwd(ours, inputs), device)
    row["fwd_ms"] = _best_ms(_forward(ours, inputs), repeats, device)
    row["fwdbwd_ms"] = _best_ms(_fwd_bwd(ours, inputs), repeats, device)
    steps = min(length, loop_steps)
    loop = ss2d_loop if kind == "ss2d" else ssd_loop
    short = _truncate(kind, inputs, steps)
    scale = length / steps
    row["loop_fwd_ms"] = _best_ms(_forward(loop, short), repeats, device) * scale
    row["loop_fwdbwd_ms"] = _best_ms(_fwd_bwd(loop, short), max(1, repeats - 1), device) * scale
    row["loop_extrapolated"] = steps < length
    return row


def measure_in_subprocess(kind: str, length: int, backend: str, repeats: int, loop_steps: int, device: str,
                          dtype: str) -> dict[str, object]:
    cmd = [sys.executable, __file__, "--row", kind, str(length), backend, str(repeats), str(loop_steps),
           "--device", device, "--dtype", dtype]
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"benchmark row {kind} L={length} {backend} failed:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def format_table(rows: list[dict[str, object]]) -> str:
    head = (
        "| op | L | backend | device, dtype | fwd ms | fwd+bwd ms | loop fwd ms | loop fwd+bwd ms | fwd speed-up | "
        "fwd+bwd speed-up | peak MiB (fwd+bwd) |\n|---|---|---|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for r in rows:
        mark = "~" if r["loop_extrapolated"] else ""
        name = "SS2D stage 1 (768 ch, N 16)" if r["kind"] == "ss2d" else "cross SSD (16x16, N 64)"
        lines.append(
            f"| {name} | {r['L']:,} | {r['backend']} | {r['device']}, {r['dtype']} | {r['fwd_ms']:.0f} | {r['fwdbwd_ms']:.0f} | "
            f"{mark}{r['loop_fwd_ms']:.0f} | {mark}{r['loop_fwdbwd_ms']:.0f} | "
            f"{r['loop_fwd_ms'] / r['fwd_ms']:.1f}x | {r['loop_fwdbwd_ms'] / r['fwdbwd_ms']:.1f}x | "
            f"{r['peak_fwdbwd_mib']:.0f} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lengths", type=int, nargs="+", default=[8192, 81920])
    parser.add_argument("--ops", nargs="+", choices=["ss2d", "ssd"], default=["ss2d", "ssd"])
    parser.add_argument("--torch-max-length", type=int, default=8192,
                        help="also time the pure-PyTorch backend up to this L (0: never)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--loop-steps", type=int, default=1024, help="tokens the per-step loop is timed on")
    parser.add_argument("--device", default="cpu", help="cpu or cuda (the backend is chosen for it)")
    parser.add_argument("--dtype", default="float32", choices=["float32", "bfloat16", "float16"],
                        help="dtype of the activations (A, D and the biases stay float32)")
    parser.add_argument("--json", type=Path, help="also write the rows as JSON here")
    parser.add_argument("--row", nargs=5, help=argparse.SUPPRESS)  # internal: one row, JSON on stdout
    args = parser.parse_args()
    if args.row:
        kind, length, backend, repeats, loop_steps = args.row
        print(json.dumps(measure(kind, int(length), backend, int(repeats), int(loop_steps), args.device,
                                 args.dtype)))
        return
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        parser.error(f"--device {args.device}: torch {torch.__version__} sees no CUDA device")
    jobs = [(k, n, "auto") for k in args.ops for n in args.lengths]
    jobs += [(k, n, "torch") for k in args.ops for n in args.lengths if n <= args.torch_max_length]
    rows = [measure_in_subprocess(*job, args.repeats, args.loop_steps, args.device, args.dtype)
            for job in tqdm(jobs, desc="scan benchmark")]
    if args.device.startswith("cuda"):
        print(f"{torch.cuda.get_device_name(args.device)}, torch {torch.__version__}, CUDA {torch.version.cuda}")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', '(unset)')}, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.1f} at the end")
    print(format_table(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    if any(r["loop_extrapolated"] for r in rows):
        print(f"~ loop timed on the first {args.loop_steps} tokens and scaled linearly to L.")


if __name__ == "__main__":
    main()
