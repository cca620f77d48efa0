"""Process-wide CPU runtime setting for the long-running commands (train, predict, evaluate,
benchmark, demo).

glibc hands large freed blocks back to the operating system (blocks above its mmap threshold,
and the top of the heap above its trim threshold), so every training step re-faults its
activations into fresh zeroed pages: 66,000 page faults and 0.34 s of kernel time per
``stereomamba-tiny`` step at 256x512 (2-core Xeon, 2026-12-16), about 10 % of the step.
:func:`retain_freed_memory` makes the allocator keep freed memory for reuse instead. The cost is
that the process keeps its peak memory until it exits, which is what a training or inference
process reaches every step anyway.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os
import sys

_M_TRIM_THRESHOLD = -1  # mallopt parameters of glibc's <malloc.h>
_M_MMAP_THRESHOLD = -3
_TRIM_THRESHOLD = 2**31 - 1  # the largest int mallopt takes: never trim in practice
_MMAP_THRESHOLDS = (1 << 30, 32 << 20)  # glibc builds that cap the threshold take the second


@functools.lru_cache(maxsize=1)
def retain_freed_memory() -> bool:
    """Make glibc's malloc reuse freed large blocks instead of unmapping them. True when applied.

    Not applied (False) off Linux/glibc, when ``STEREOMAMBA_RETAIN_MEMORY=0``, or when the user
    tuned malloc through its own ``MALLOC_*_`` environment variables.
    """
    if os.environ.get("STEREOMAMBA_RETAIN_MEMORY", "1") == "0" or not sys.platform.startswith("linux"):
        return False
    if any(name in os.environ for name in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and others have no mallopt
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    if not mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD):
        return False
    return any(mallopt(_M_MMAP_THRESHOLD, threshold) for threshold in _MMAP_THRESHOLDS)
