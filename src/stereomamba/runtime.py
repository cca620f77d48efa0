"""Process-wide malloc setting for training (``Trainer.fit`` applies it).

glibc hands large freed blocks back to the operating system (blocks above its mmap threshold,
which starts at 128 KiB, and the top of the heap above its trim threshold), so every training
step re-faults its activations into fresh zeroed pages: 66,000 page faults and 0.34 s of kernel time per
``stereomamba-tiny`` step at 256x512 (2-core Xeon, 2026-12-16), about 10 % of the step.
:func:`retain_freed_memory` makes the allocator keep freed memory for reuse instead. The cost is
that the process keeps its peak memory until it exits, which a training process reaches every
step anyway. Inference does not apply it: a high-resolution forward's tensors fragment the kept
heap (stereomamba at 1024x1280: peak RSS 3.66 GiB with it, 3.15 GiB without).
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
# Blocks above this still get their own mapping and go back to the OS when freed: kept in the heap,
# the large tensors of a high-resolution forward fragment it (stereomamba at 1024x1280 peaked at
# 6.6 GiB with a 1 GiB threshold, 3.2 GiB with the default). 32 MiB is glibc's own ceiling for
# its dynamic threshold and above every tensor of a tiny-model training step.
_MMAP_THRESHOLD = 32 << 20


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
    return bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD))
