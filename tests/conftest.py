"""Shared fixtures: small generated stereo pairs and a locator for ``../shared``."""

from __future__ import annotations

import os

# Many small ops on 2 cores stall when OpenMP threads spin-wait on each other (see
# shared/spec/cpu-measurements.md); passive waiting keeps the suite's timings sane.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("STEREOMAMBA_SHARED", REPO_ROOT.parent / "shared"))


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--runslow", action="store_true", help="also run tests marked slow")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="slow: run with --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


def _shared_dir(sub: str) -> Path:
    path = SHARED / sub
    if not path.is_dir():
        pytest.skip(f"{path} is absent (shared material is not part of the repository)")
    return path


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` (real stereo pairs); the test is skipped with a reason where it is absent."""
    return _shared_dir("data")


@pytest.fixture(scope="session")
def reference_io() -> Path:
    """``../shared/spec/reference_io`` (official model outputs); skipped where absent."""
    return _shared_dir("spec/reference_io")


def make_shifted_pair(h: int, w: int, shift: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A textured RGB pair in [0, 1] whose true left disparity is ``shift`` everywhere.

    The right image is the texture moved ``shift`` pixels to the left, so
    ``left(x) == right(x - shift)`` exactly for ``x >= shift`` (x_right = x_left - d).
    """
    rng = np.random.default_rng(seed)
    wide = rng.random((h, w + shift, 3), dtype=np.float32)
    # smooth a little so the texture is image-like rather than white noise
    wide = (wide + np.roll(wide, 1, 0) + np.roll(wide, 1, 1) + np.roll(wide, (1, 1), (0, 1))) / 4
    left = wide[:, :w, :]
    right = wide[:, shift:, :]
    return np.ascontiguousarray(left), np.ascontiguousarray(right)


@pytest.fixture
def shifted_pair() -> tuple[np.ndarray, np.ndarray, int]:
    left, right = make_shifted_pair(64, 128, 6)
    return left, right, 6


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)


@pytest.fixture
def no_tf32():  # type: ignore[no-untyped-def]
    """Full float32 on CUDA for parity checks: TF32 matmuls/convolutions would exceed the
    reference_io README's float32 tolerances (its section 7). Restores torch's flags afterwards."""
    saved = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    yield
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = saved
