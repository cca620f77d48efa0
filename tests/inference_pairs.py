"""Test helper for the inference/metrics tests: stereo pairs with a known positive disparity."""

from __future__ import annotations

import numpy as np

from conftest import make_shifted_pair as _conftest_pair


def positive_shift_pair(h: int, w: int, shift: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A textured pair with true left disparity +shift: ``left(x) == right(x - shift)``.

    conftest's ``make_shifted_pair`` returns ``left(x) == right(x + shift)`` (a negative disparity,
    whatever its docstring says; SGBM finds nothing on it), so its two images are swapped here.
    """
    first, second = _conftest_pair(h, w, shift, seed)
    return second, first
