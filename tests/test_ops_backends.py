"""Backend choice: device rules, the environment override, and the no-compiler fallback."""

from __future__ import annotations

import pytest
import torch

from stereomamba import ops
from stereomamba.ops import backends, cpp_kernel


@pytest.fixture
def no_compiler(monkeypatch, tmp_path):
    """Make the next kernel build fail the way it does on a machine without a C++ compiler."""
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-c++"))
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path / "ext"))
    # a different flag set means a different extension name, so the cached build is not reused
    monkeypatch.setattr(cpp_kernel, "_CFLAGS", [*cpp_kernel._CFLAGS, "-DSTEREOMAMBA_FALLBACK_TEST"])
    monkeypatch.delenv(backends.ENV_VAR, raising=False)
    cpp_kernel._build.cache_clear()
    yield
    cpp_kernel._build.cache_clear()  # the real kernel is loaded again (from cache) on next use


def test_missing_compiler_falls_back_to_torch(no_compiler, monkeypatch):
    with pytest.warns(RuntimeWarning, match="C\\+\\+ kernel unavailable"):
        ok, reason = cpp_kernel.status()
    assert not ok and "using pure PyTorch" in reason and "\n" not in reason
    assert backends.choose(torch.device("cpu")) == "torch"
    u = torch.randn(1, 2, 5)
    out = ops.selective_scan(u, torch.rand(1, 2, 5), -torch.ones(2, 3), torch.randn(1, 3, 5), torch.randn(1, 3, 5))
    assert out.shape == (1, 2, 5)
    monkeypatch.setenv(backends.ENV_VAR, "cpp")
    with pytest.raises(RuntimeError, match="cpp cannot run here"):
        backends.choose(torch.device("cpu"))


def test_device_rules(monkeypatch):
    monkeypatch.delenv(backends.ENV_VAR, raising=False)
    # a device no compiled backend handles always gets pure PyTorch
    assert backends.choose(torch.device("meta")) == "torch"
    for forced in ("cpp", "mamba_ssm"):
        monkeypatch.setenv(backends.ENV_VAR, forced)
        with pytest.raises(RuntimeError, match=f"{forced} cannot run here"):
            backends.choose(torch.device("meta"))
    monkeypatch.setenv(backends.ENV_VAR, "torch")
    assert backends.choose(torch.device("cpu")) == "torch"


def test_report_names_the_active_backend(monkeypatch):
    monkeypatch.setenv(backends.ENV_VAR, "torch")
    report = ops.backend_report()
    assert report["scan_backend_setting"] == "torch"
    assert report["scan_backend_cpu"] == "torch"
    assert isinstance(report["scan_cpp_kernel"], str) and isinstance(report["scan_mamba_ssm"], str)
