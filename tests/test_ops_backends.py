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
    assert "no C++ compiler" in reason and "no-such-c++" in reason  # the cause, not ninja's last words
    assert backends.choose(torch.device("cpu")) == "torch"
    u = torch.randn(1, 2, 5)
    out = ops.selective_scan(u, torch.rand(1, 2, 5), -torch.ones(2, 3), torch.randn(1, 3, 5), torch.randn(1, 3, 5))
    assert out.shape == (1, 2, 5)
    monkeypatch.setenv(backends.ENV_VAR, "cpp")
    with pytest.raises(RuntimeError, match="cpp cannot run here"):
        backends.choose(torch.device("cpu"))


def test_a_build_killed_earlier_does_not_hang_the_next_process(tmp_path):
    """torch leaves ``lock`` in the build folder when a build is killed; every later process would
    wait on it forever. Ours removes it once it holds the build flock (a copy of the cached build
    stands in for a finished compile, so nothing is compiled here)."""
    import os
    import shutil
    import subprocess
    import sys

    ok, _ = cpp_kernel.status()
    if not ok:
        pytest.skip("the C++ kernel is not built on this machine")
    name = cpp_kernel._extension_name()
    built = cpp_kernel._build_directory(name)
    shutil.copytree(built, tmp_path / name)  # copy2 keeps the times: ninja sees it up to date
    (tmp_path / name / "lock").write_text("")
    env = {**os.environ, "TORCH_EXTENSIONS_DIR": str(tmp_path)}
    env.pop(backends.ENV_VAR, None)
    env.pop("STEREOMAMBA_NO_CPP", None)
    done = subprocess.run([sys.executable, "-c", "from stereomamba.ops import cpp_kernel; print(cpp_kernel.status())"],
                          env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "C++ kernel built" in done.stdout and "left by an interrupted build" in done.stderr
    assert not (tmp_path / name / "lock").exists()


def test_a_failed_build_is_remembered_not_recompiled_by_every_process(no_compiler, monkeypatch, tmp_path):
    import shutil
    import sys

    import torch.utils.cpp_extension as cpp_extension

    monkeypatch.setenv("CXX", sys.executable)  # "a compiler exists"; load() itself is replaced below
    if shutil.which("ninja") is None:
        pytest.skip("ninja is not installed")
    calls = []

    def failing_load(**kwargs):
        calls.append(kwargs["name"])
        raise RuntimeError("Error building extension\nsrc.cpp:1: error: 'foo' was not declared\nninja: build stopped")

    monkeypatch.setattr(cpp_extension, "load", failing_load)
    with pytest.warns(RuntimeWarning, match="error: 'foo' was not declared"):
        ok, _ = cpp_kernel.status()
    assert not ok and len(calls) == 1
    cpp_kernel._build.cache_clear()  # as a new process would start
    with pytest.warns(RuntimeWarning, match=r"an earlier build failed: .*'foo'.*delete .*\.failed to retry"):
        ok, _ = cpp_kernel.status()
    assert not ok and len(calls) == 1  # not compiled again


def test_a_build_killed_for_memory_is_retried_by_the_next_process(no_compiler, monkeypatch):
    import shutil
    import sys

    import torch.utils.cpp_extension as cpp_extension

    monkeypatch.setenv("CXX", sys.executable)
    if shutil.which("ninja") is None:
        pytest.skip("ninja is not installed")
    calls = []

    def killed_load(**kwargs):
        calls.append(kwargs["name"])
        raise RuntimeError("Error building extension\nc++: fatal error: Killed signal terminated program cc1plus\n"
                           "ninja: build stopped")

    monkeypatch.setattr(cpp_extension, "load", killed_load)
    for attempt in (1, 2):
        cpp_kernel._build.cache_clear()  # a new process each time
        with pytest.warns(RuntimeWarning, match="Killed signal"):
            ok, _ = cpp_kernel.status()
        assert not ok and len(calls) == attempt  # built again: an out-of-memory kill is not remembered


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


# ---------------------------------------------------------------------------------------------
# The mamba_ssm route, exercised without CUDA: a stand-in package with mamba_ssm's public
# signatures (positional order included) whose functions are the sequential reference loops.
# A wrong argument order or keyword in our forwarding changes the result or raises here.


@pytest.fixture
def fake_mamba_ssm(monkeypatch):
    import math
    import sys
    import types

    from ops_reference_loops import selective_scan_loop, ssd_loop

    calls: dict[str, dict] = {}

    def selective_scan_fn(u, delta, A, B, C, D=None, z=None, delta_bias=None, delta_softplus=False,
                          return_last_state=False):
        if u.shape[-1] == 0:
            raise RuntimeError("stand-in for a kernel that rejects an empty sequence")
        # like selective_scan.cpp's checks: delta and the input-dependent B, C in u's dtype
        assert delta.dtype == B.dtype == C.dtype == u.dtype, f"u {u.dtype}, delta {delta.dtype}, B {B.dtype}, C {C.dtype}"
        calls["selective_scan_fn"] = dict(D=D, z=z, delta_bias=delta_bias, delta_softplus=delta_softplus)
        return selective_scan_loop(u, delta, A, B, C, D, z, delta_bias, delta_softplus).to(u.dtype)

    def mamba_chunk_scan_combined(x, dt, A, B, C, chunk_size, D=None, z=None, dt_bias=None,
                                  initial_states=None, seq_idx=None, cu_seqlens=None, dt_softplus=False,
                                  dt_limit=(0.0, math.inf), return_final_states=False):
        assert z is None and initial_states is None, "stereomamba never passes z or initial states"
        # like the Triton kernels' tl.dot: one dtype for x, B and C
        assert B.dtype == C.dtype == x.dtype, f"mixed dtypes x {x.dtype}, B {B.dtype}, C {C.dtype}"
        if x.shape[1] == 0:
            raise RuntimeError("stand-in for a kernel that rejects an empty sequence")
        calls["mamba_chunk_scan_combined"] = dict(chunk_size=chunk_size, D=D, dt_bias=dt_bias,
                                                  dt_softplus=dt_softplus)
        return ssd_loop(x, dt, A, B, C, D, dt_bias, dt_softplus).to(x.dtype)

    names = ["mamba_ssm", "mamba_ssm.ops", "mamba_ssm.ops.selective_scan_interface", "mamba_ssm.ops.triton",
             "mamba_ssm.ops.triton.ssd_combined"]
    modules = {name: types.ModuleType(name) for name in names}
    modules["mamba_ssm.ops.selective_scan_interface"].selective_scan_fn = selective_scan_fn
    modules["mamba_ssm.ops.triton.ssd_combined"].mamba_chunk_scan_combined = mamba_chunk_scan_combined
    for name, module in modules.items():
        monkeypatch.setitem(sys.modules, name, module)
    monkeypatch.delenv(backends.ENV_VAR, raising=False)
    backends.mamba_ssm_status.cache_clear()  # the import result is cached per process
    yield calls
    backends.mamba_ssm_status.cache_clear()


def test_cuda_prefers_an_importable_mamba_ssm(fake_mamba_ssm, monkeypatch):
    # choose() looks only at the device type, so a device object stands in for a GPU here
    assert backends.choose(torch.device("cuda")) == "mamba_ssm"
    assert backends.choose(torch.device("cuda"), torch.bfloat16) == "mamba_ssm"
    assert backends.choose(torch.device("cpu")) in ("cpp", "torch")  # never mamba_ssm off CUDA
    # its kernels have no float64 path: float64 tensors on CUDA get pure PyTorch, and forcing is an error
    assert backends.choose(torch.device("cuda"), torch.float64) == "torch"
    monkeypatch.setenv(backends.ENV_VAR, "mamba_ssm")
    with pytest.raises(RuntimeError, match="float32, float16 or bfloat16"):
        backends.choose(torch.device("cuda"), torch.float64)


def test_cuda_without_mamba_ssm_uses_pure_pytorch(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "mamba_ssm", None)  # makes the import fail
    monkeypatch.delenv(backends.ENV_VAR, raising=False)
    backends.mamba_ssm_status.cache_clear()
    try:
        assert backends.choose(torch.device("cuda")) == "torch"
        assert "not importable" in backends.mamba_ssm_status()[1]
    finally:
        backends.mamba_ssm_status.cache_clear()


def test_selective_scan_forwards_every_argument_to_mamba_ssm(fake_mamba_ssm, monkeypatch):
    from ops_reference_loops import selective_scan_loop

    g = torch.Generator().manual_seed(0)
    b, d, n, length, groups = 2, 4, 3, 11, 2
    inp = dict(u=torch.randn(b, d, length, generator=g), delta=torch.randn(b, d, length, generator=g),
               A=-torch.rand(d, n, generator=g) - 0.1, B=torch.randn(b, groups, n, length, generator=g),
               C=torch.randn(b, groups, n, length, generator=g), D=torch.randn(d, generator=g),
               z=torch.randn(b, d, length, generator=g), delta_bias=torch.randn(d, generator=g),
               delta_softplus=True)
    monkeypatch.setattr(backends, "choose", lambda device, dtype=None: "mamba_ssm")
    out = ops.selective_scan(**inp)
    assert fake_mamba_ssm["selective_scan_fn"]["delta_softplus"] is True
    assert fake_mamba_ssm["selective_scan_fn"]["z"] is inp["z"]
    torch.testing.assert_close(out.double(), selective_scan_loop(**inp), rtol=1e-6, atol=1e-6)
    monkeypatch.undo()  # the same call on our own backend gives the same numbers
    torch.testing.assert_close(ops.selective_scan(**inp), out, rtol=1e-4, atol=1e-5)


def test_ssd_forwards_every_argument_to_mamba_ssm(fake_mamba_ssm, monkeypatch):
    from ops_reference_loops import ssd_loop

    g = torch.Generator().manual_seed(1)
    b, length, heads, p, groups, n = 1, 37, 4, 3, 2, 5
    inp = dict(x=torch.randn(b, length, heads, p, generator=g), dt=torch.randn(b, length, heads, generator=g),
               A=-torch.rand(heads, generator=g) - 0.1, B=torch.randn(b, length, groups, n, generator=g),
               C=torch.randn(b, length, groups, n, generator=g), chunk_size=8,
               D=torch.randn(heads, p, generator=g), dt_bias=torch.randn(heads, generator=g), dt_softplus=True)
    monkeypatch.setattr(backends, "choose", lambda device, dtype=None: "mamba_ssm")
    out = ops.ssd(**inp)
    seen = fake_mamba_ssm["mamba_chunk_scan_combined"]
    assert seen["chunk_size"] == 8 and seen["dt_softplus"] is True and seen["dt_bias"] is inp["dt_bias"]
    expected = ssd_loop(inp["x"], inp["dt"], inp["A"], inp["B"], inp["C"], inp["D"], inp["dt_bias"], True)
    torch.testing.assert_close(out.double(), expected, rtol=1e-6, atol=1e-6)
    monkeypatch.undo()
    torch.testing.assert_close(ops.ssd(**inp), out, rtol=1e-4, atol=1e-5)


def test_empty_sequences_never_reach_mamba_ssm(fake_mamba_ssm, monkeypatch):
    monkeypatch.setattr(backends, "choose", lambda device, dtype=None: "mamba_ssm")
    y = ops.selective_scan(torch.zeros(1, 2, 0), torch.zeros(1, 2, 0), -torch.ones(2, 3), torch.zeros(1, 3, 0),
                           torch.zeros(1, 3, 0))
    assert y.shape == (1, 2, 0)
    x = ops.ssd(torch.zeros(1, 0, 2, 4), torch.zeros(1, 0, 2), -torch.ones(2), torch.zeros(1, 0, 1, 3),
                torch.zeros(1, 0, 1, 3))
    assert x.shape == (1, 0, 2, 4) and not fake_mamba_ssm


def test_ssd_gives_mamba_ssm_b_and_c_in_the_dtype_of_x(fake_mamba_ssm, monkeypatch):
    g = torch.Generator().manual_seed(2)
    b, length, heads, p, n = 1, 9, 2, 3, 4
    x = torch.randn(b, length, heads, p, generator=g).bfloat16()
    dt, A = torch.rand(b, length, heads, generator=g), -torch.rand(heads, generator=g) - 0.1
    B, C = torch.randn(b, length, 1, n, generator=g), torch.randn(b, length, 1, n, generator=g)
    monkeypatch.setattr(backends, "choose", lambda device, dtype=None: "mamba_ssm")
    out = ops.ssd(x, dt, A, B, C, chunk_size=4)  # float32 B, C beside bfloat16 x: the stand-in asserts
    assert out.dtype == torch.bfloat16
    monkeypatch.undo()
    torch.testing.assert_close(out.float(), ops.ssd(x, dt, A, B, C, chunk_size=4).float(), rtol=2e-2, atol=2e-2)


def test_selective_scan_gives_mamba_ssm_b_and_c_in_the_dtype_of_u(fake_mamba_ssm, monkeypatch):
    g = torch.Generator().manual_seed(3)
    b, d, n, length = 1, 4, 3, 7
    u = torch.randn(b, d, length, generator=g).half()
    delta, A = torch.rand(b, d, length, generator=g), -torch.rand(d, n, generator=g) - 0.1
    B, C = torch.randn(b, n, length, generator=g), torch.randn(b, n, length, generator=g)  # float32
    monkeypatch.setattr(backends, "choose", lambda device, dtype=None: "mamba_ssm")
    out = ops.selective_scan(u, delta, A, B, C)  # mamba_ssm's kernel refuses float32 B beside half u
    assert out.dtype == torch.float16
