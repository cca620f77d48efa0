"""stereomamba.runtime: the long-running commands keep freed memory instead of re-faulting it."""

from __future__ import annotations

import platform
import resource
import sys

import pytest
import torch


def test_opt_outs_leave_malloc_alone(monkeypatch: pytest.MonkeyPatch) -> None:
    from stereomamba import runtime

    retain = runtime.retain_freed_memory.__wrapped__  # bypass the once-per-process cache
    monkeypatch.setenv("STEREOMAMBA_RETAIN_MEMORY", "0")
    assert retain() is False
    monkeypatch.delenv("STEREOMAMBA_RETAIN_MEMORY")
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "131072")  # the user tuned glibc already
    assert retain() is False


@pytest.mark.skipif(not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc",
                    reason="mallopt tuning is glibc-specific")
def test_freed_tensors_are_reused_without_page_faults(monkeypatch: pytest.MonkeyPatch) -> None:
    from stereomamba import runtime

    monkeypatch.delenv("STEREOMAMBA_RETAIN_MEMORY", raising=False)
    for name in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_"):
        monkeypatch.delenv(name, raising=False)
    assert runtime.retain_freed_memory.__wrapped__() is True
    pages = 24 * 2**20 // resource.getpagesize()  # one 24 MiB tensor

    def faults_of_five_allocations() -> int:
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        for _ in range(5):
            torch.empty(6 * 2**20).fill_(1.0)  # 24 MiB, written (touched) and freed
        return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before

    faults_of_five_allocations()  # the first one may fault its pages in
    # returned to the OS, each allocation would fault all its pages in again (5 x 6,144 here)
    assert faults_of_five_allocations() < pages // 2
