"""Batch-1 latency / FPS / peak memory of models, measured the same way for each (§4 "Speed").

Protocol: random normalised inputs already on the device (I/O not included), ``warmup`` untimed
runs, then ``runs`` timed runs, each closed by a device synchronisation; we report the median,
the spread (min, max, inter-quartile range) and FPS = 1 / median. Peak memory is
``torch.cuda.max_memory_allocated`` on GPU, and on CPU the peak resident-set size during the
timed runs minus the resident size before them, read after the warm-up and after freed memory
has been handed back to the OS: the working memory of a forward, excluding the weights and
one-time buffers, and independent of what ran before.
"""

from __future__ import annotations

import os
import platform
import threading
import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn as nn
from tqdm import tqdm


@dataclass
class BenchResult:
    model: str
    height: int
    width: int
    device: str
    dtype: str
    threads: int  # of the pool that ran it (thread_pool)
    parameters: int | None  # None: not known (an ONNX file exported without the count)
    warmup: int
    runs: int
    median_ms: float
    min_ms: float
    max_ms: float
    iqr_ms: float
    fps: float
    peak_memory_mb: float
    memory_kind: str
    io_included: bool = False
    tf32: str = "n/a (CPU)"
    thread_pool: str = "torch"  # torch, OpenCV (sgbm) or onnxruntime
    max_disp: float | None = None  # the disparity range searched (time grows with it)

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def parse_size(text: str) -> tuple[int, int]:
    """``"512x960"`` -> (512, 960): height x width."""
    parts = text.lower().replace("×", "x").split("x")
    try:
        h, w = (int(p) for p in parts)
    except ValueError:
        raise ValueError(f"--size must be HxW, e.g. 512x960, got {text!r}") from None
    if h <= 0 or w <= 0:
        raise ValueError(f"--size must be positive, got {text!r}")
    return h, w


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            model = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), model)
    except OSError:
        pass
    return f"CPU {model} ({os.cpu_count()} logical cores)"


def tf32_state(device: torch.device) -> str:
    """Whether float32 matmuls and cuDNN convolutions may round to TF32 on this CUDA device: it
    changes the float32 figures several-fold on Ampere and later, so every CUDA result records it."""
    if device.type != "cuda":
        return "n/a (CPU)"
    matmul = torch.backends.cuda.matmul.allow_tf32
    conv = torch.backends.cudnn.allow_tf32
    return f"matmul {'on' if matmul else 'off'}, cuDNN conv {'on' if conv else 'off'}"


def set_tf32(mode: str) -> None:
    """``on`` / ``off`` for both float32 matmuls and cuDNN convolutions; ``default`` leaves torch's
    own setting (matmul off, cuDNN conv on)."""
    if mode not in ("default", "on", "off"):
        raise ValueError(f"--tf32 must be default, on or off, got {mode!r}")
    if mode != "default":
        torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = mode == "on"


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _release_free_memory() -> None:
    """Hand memory freed by earlier models back to the OS, so the next model's resident-size
    baseline is not padded by what the allocator kept (a later model would look smaller)."""
    import ctypes
    import gc

    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc: nothing to trim with
        pass


def _reset_high_water_mark() -> bool:
    """Reset the kernel's peak-RSS counter (VmHWM) of this process; False where not allowed."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _high_water_mark_bytes() -> int | None:
    try:
        with open("/proc/self/status") as f:
            line = next((x for x in f if x.startswith("VmHWM:")), None)
    except OSError:
        return None
    return None if line is None else int(line.split()[1]) * 1024


class _RssPeak:
    """Peak resident memory during the runs: the kernel's high-water mark where it can be reset
    (it sees peaks of any length), else a thread sampling every 2 ms; both after freed memory has
    been returned, so the figure does not depend on what ran before."""

    def __init__(self) -> None:
        _release_free_memory()
        self.exact = _reset_high_water_mark()
        self.base = _rss_bytes()
        self.peak = self.base
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)

    def _sample(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, _rss_bytes())
            self._stop.wait(0.002)

    def __enter__(self) -> _RssPeak:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss_bytes())
        mark = _high_water_mark_bytes() if self.exact else None
        if mark is not None:
            self.peak = max(self.peak, mark)


# data-and-protocols.md's speed protocol: at least this many warm-up and timed runs
PROTOCOL_WARMUP, PROTOCOL_RUNS = 10, 30


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def count_parameters(model: nn.Module) -> int | None:
    """The network's parameter count; an ONNX model reports the count recorded at export."""
    if hasattr(model, "num_parameters"):  # OnnxStereoModel holds no torch parameters
        return model.num_parameters  # type: ignore[no-any-return]
    return sum(p.numel() for p in model.parameters())


def thread_pool(model: nn.Module) -> tuple[str, int]:
    """(pool, threads) that run ``model``'s forward: SGBM runs on OpenCV's pool and an exported
    graph on onnxruntime's, each with its own thread count, whatever torch's is."""
    if hasattr(model, "session"):  # OnnxStereoModel
        return "onnxruntime", int(model.threads)  # type: ignore[arg-type]
    from ..models.sgbm import SGBM

    if isinstance(model, SGBM):
        import cv2

        return "OpenCV", int(cv2.getNumThreads())
    return "torch", torch.get_num_threads()


def execution(model: nn.Module, device: torch.device, dtype_name: str) -> tuple[str, str, bool]:
    """(device, precision, runs outside torch) as they really are for ``model``: SGBM is OpenCV on
    the CPU whatever tensors it is given (8-bit images; autocast changes nothing), an exported
    graph runs on its onnxruntime provider at its exported precision."""
    pool, _ = thread_pool(model)
    if pool == "OpenCV":
        from .predictor import SGBM_PRECISION

        return device_name(torch.device("cpu")), SGBM_PRECISION, True
    if pool == "onnxruntime":
        return f"onnxruntime {model.providers[0]}", "float32 (fixed at export)", True  # type: ignore[attr-defined]
    return device_name(device), dtype_name, False


def disparity_range(model: nn.Module) -> float | None:
    """The disparity range a model searches (px at its input's resolution), as the table states it."""
    cfg = getattr(model, "config", None)
    if cfg is None or not hasattr(cfg, "max_disp"):
        return None
    if getattr(cfg, "architecture", "") == "sgbm":
        from ..models.sgbm import searched_range

        return float(searched_range(cfg))
    return float(cfg.max_disp)


def time_model(model: nn.Module, name: str, size: tuple[int, int], device: torch.device, dtype: torch.dtype,
               dtype_name: str, runs: int = 30, warmup: int = 10, progress: bool = True) -> BenchResult:
    """Benchmark one model at one size (see the module docstring for the protocol)."""
    if runs < 1 or warmup < 0:
        raise ValueError(f"--runs must be >= 1 and --warmup >= 0, got {runs} and {warmup}")
    h, w = size
    gen = torch.Generator().manual_seed(0)
    left = torch.randn(1, 3, h, w, generator=gen).to(device)
    right = torch.randn(1, 3, h, w, generator=gen).to(device)
    model = model.to(device).eval()
    autocast = nullcontext() if dtype == torch.float32 else torch.autocast(device.type, dtype=dtype)
    times: list[float] = []
    where, precision, outside_torch = execution(model, device, dtype_name)
    gpu_memory = device.type == "cuda" and not outside_torch  # torch's counters see only torch's tensors
    if gpu_memory:
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)
        before = torch.cuda.memory_allocated(device)
    bar = tqdm(total=warmup + runs, desc=f"{name} {h}x{w}", unit="run", disable=not progress, leave=False)
    with torch.inference_mode(), autocast:
        for _ in range(warmup):
            model(left, right)
            bar.update(1)
        _sync(device)
        # CPU memory counts from here: one-time buffers of the warm-up are in the baseline, the
        # blocks it freed are handed back first (see _RssPeak)
        with _RssPeak() as rss:
            for _ in range(runs):
                _sync(device)
                start = time.perf_counter()
                model(left, right)
                _sync(device)
                times.append(time.perf_counter() - start)
                bar.update(1)
    bar.close()
    if gpu_memory:
        peak, kind = torch.cuda.max_memory_allocated(device) - before, "cuda max allocated"
    else:
        peak = rss.peak - rss.base
        kind = "RSS peak (VmHWM) - RSS before" if rss.exact else "RSS peak (sampled) - RSS before"
        if outside_torch and "CUDA" in where:
            kind += " (host only; the provider's GPU memory is not measured)"
    ms = np.array(times) * 1000.0
    q1, q3 = np.percentile(ms, [25, 75])
    pool, threads = thread_pool(model)
    return BenchResult(
        model=name, height=h, width=w, device=where, dtype=precision,
        threads=threads, thread_pool=pool, parameters=count_parameters(model), max_disp=disparity_range(model),
        warmup=warmup, runs=runs, median_ms=float(np.median(ms)), min_ms=float(ms.min()), max_ms=float(ms.max()),
        iqr_ms=float(q3 - q1), fps=float(1000.0 / np.median(ms)), peak_memory_mb=peak / 2**20, memory_kind=kind,
        tf32=tf32_state(device) if not outside_torch else "n/a (not torch)")


def markdown_table(results: list[BenchResult]) -> str:
    """One row per (model, size). Device, dtype, TF32 and the memory measure go in the header
    where every row shares them, else into columns of their own (SGBM and exported graphs run
    elsewhere than torch's rows)."""
    if not results:
        return "(no results)\n"
    def value(r: BenchResult, key: str) -> str:  # every "n/a (...)" TF32 is one: no column of n/a cells
        v = getattr(r, key)
        return "n/a" if key == "tf32" and v.startswith("n/a") else v

    shared = {key: {value(r, key) for r in results} for key in ("device", "dtype", "tf32", "memory_kind")}
    uniform = {key: next(iter(values)) for key, values in shared.items() if len(values) == 1}
    header = []
    if "device" in uniform:
        header.append(f"Device: {uniform['device']}")
    if "dtype" in uniform:
        header.append(f"dtype {uniform['dtype']}")
    if "tf32" in uniform and not uniform["tf32"].startswith("n/a"):
        header.append(f"TF32 {uniform['tf32']}")
    header += ["batch 1", "device-synchronised", "I/O not included"]
    if "memory_kind" in uniform:
        header.append(f"memory = {uniform['memory_kind']}")
    extra = [key for key in ("device", "dtype", "tf32", "memory_kind") if key not in uniform]
    titles = {"device": "device", "dtype": "dtype", "tf32": "TF32", "memory_kind": "memory measure"}
    lines = ["; ".join(header) + ".", "",
             "| model | parameters | input HxW | max disp | " + "".join(f"{titles[k]} | " for k in extra)
             + "threads | warm-up + timed runs | median ms | min–max ms | IQR ms | FPS | peak memory MB |",
             "|---|---:|---|---:|" + "---|" * len(extra) + "---|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        params = "n/a" if r.parameters is None else f"{r.parameters:,}"
        max_disp = "n/a" if r.max_disp is None else f"{r.max_disp:g}"
        cells = "".join(f"{value(r, k)} | " for k in extra)
        lines.append(f"| {r.model} | {params} | {r.height}x{r.width} | {max_disp} | {cells}{r.threads} ({r.thread_pool}) | "
                     f"{r.warmup} + {r.runs} | {r.median_ms:.1f} | {r.min_ms:.1f}–{r.max_ms:.1f} | {r.iqr_ms:.1f} | "
                     f"{r.fps:.3g} | {r.peak_memory_mb:.0f} |")
    short = [f"{r.model} {r.height}x{r.width}" for r in results if r.warmup < PROTOCOL_WARMUP or r.runs < PROTOCOL_RUNS]
    if short:
        lines += ["", f"Below the speed protocol's minimum ({PROTOCOL_WARMUP} warm-up, {PROTOCOL_RUNS} timed runs), "
                  f"so a rough figure: {', '.join(short)}."]
    return "\n".join(lines) + "\n"
