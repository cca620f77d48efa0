"""Placeholder until the compiled kernel lands: reports itself unavailable."""

from __future__ import annotations


def status() -> tuple[bool, str]:
    return False, "C++ kernel not built yet"
