"""The benchmark harness: it times what it runs, counts runs, and reports in table and JSON."""

from __future__ import annotations

import json
import time

import pytest
import torch
import torch.nn as nn

from stereomamba.cli.main import main
from stereomamba.inference.benchmark import markdown_table, parse_size, time_model


class _Sleeper(nn.Module):
    """Takes a known 15 ms per call and counts its calls."""

    def __init__(self) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(7))
        self.calls = 0

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        time.sleep(0.015)
        return left[:, 0]


def test_time_model_measures_the_call_and_counts_warmup_and_runs():
    model = _Sleeper()
    r = time_model(model, "sleeper", (8, 16), torch.device("cpu"), torch.float32, "float32", runs=5, warmup=2,
                   progress=False)
    assert model.calls == 7 and r.runs == 5 and r.warmup == 2
    assert 15.0 <= r.min_ms <= r.median_ms <= r.max_ms
    assert r.median_ms < 100.0
    assert r.fps == pytest.approx(1000.0 / r.median_ms)
    assert r.parameters == 7 and (r.height, r.width) == (8, 16) and not r.io_included
    table = markdown_table([r])
    assert f"| sleeper | 7 | 8x16 | n/a | {torch.get_num_threads()} (torch) | 2 + 5 |" in table and "I/O not included" in table
    assert "Below the speed protocol's minimum (10 warm-up, 30 timed runs), so a rough figure: sleeper 8x16" in table
    r.warmup, r.runs = 10, 30
    assert "Below" not in markdown_table([r])


def test_parse_size():
    assert parse_size("512x960") == (512, 960)
    for bad in ("512", "axb", "0x4"):
        with pytest.raises(ValueError, match="--size"):
            parse_size(bad)


def test_benchmark_cli_writes_json_for_each_model_and_size(tmp_path, capsys):
    out = tmp_path / "b.json"
    rc = main(["benchmark", "--model", "sgbm", "--size", "32x96", "--size", "48x128", "--runs", "3",
               "--warmup", "1", "--device", "cpu", "--max-disp", "16", "--json", str(out)])
    assert rc == 0
    rows = json.loads(out.read_text())
    assert [(r["model"], r["height"], r["width"]) for r in rows] == [("sgbm", 32, 96), ("sgbm", 48, 128)]
    assert all(r["runs"] == 3 and r["median_ms"] > 0 for r in rows)
    import cv2

    # SGBM runs on OpenCV's pool, given torch's thread count: the row records that pool
    text = capsys.readouterr().out
    assert f"| sgbm | 0 | 48x128 | 16 | {torch.get_num_threads()} (OpenCV) | 1 + 3 |" in text
    assert "dtype n/a (OpenCV, 8-bit images)" in text  # not the --dtype that OpenCV never used
    assert cv2.getNumThreads() == torch.get_num_threads()
    assert all(r["thread_pool"] == "OpenCV" and r["max_disp"] == 16 for r in rows)


def test_targets_are_checked_before_any_timing(tmp_path, capsys):
    # a typo after a model that would time fine: an error at once, on stderr, nothing timed
    assert main(["benchmark", "--model", "sgbm", "--model", "no-such-model", "--size", "32x96", "--max-disp", "16",
                 "--device", "cpu"]) == 1
    captured = capsys.readouterr()
    assert "no-such-model: unknown model" in captured.err and "median" not in captured.out
    assert main(["benchmark", "--weights", str(tmp_path / "missing"), "--size", "32x96"]) == 1
    assert "missing" in capsys.readouterr().err
    # inputs smaller than predict and export accept are not timed either (sgbm has no such limit)
    assert main(["benchmark", "--model", "default", "--size", "16x40"]) == 1
    assert "needs at least 32 px a side; --size 16x40" in capsys.readouterr().err


def test_rows_that_run_elsewhere_get_their_own_columns():
    from stereomamba.inference.benchmark import BenchResult

    common = dict(height=32, width=96, threads=1, parameters=0, warmup=10, runs=30, median_ms=1.0, min_ms=1.0,
                  max_ms=1.0, iqr_ms=0.0, fps=1000.0, peak_memory_mb=1.0)
    rows = [BenchResult(model="net", device="NVIDIA H100", dtype="bf16", memory_kind="cuda max allocated",
                        tf32="matmul off, cuDNN conv on", **common),
            BenchResult(model="sgbm", device="CPU x", dtype="n/a (OpenCV, 8-bit images)",
                        memory_kind="RSS peak (VmHWM) - RSS before", tf32="n/a (not torch)", **common)]
    table = markdown_table(rows)
    assert table.startswith("batch 1; device-synchronised; I/O not included.")
    assert "| model | parameters | input HxW | max disp | device | dtype | TF32 | memory measure | threads |" in table
    assert "| sgbm | 0 | 32x96 | n/a | CPU x | n/a (OpenCV, 8-bit images) | n/a |" in table
    # on a CPU every TF32 is n/a, whatever the reason: no column of n/a cells
    rows[0].device, rows[0].tf32, rows[0].memory_kind = "CPU x", "n/a (CPU)", rows[1].memory_kind
    assert "| model | parameters | input HxW | max disp | dtype | threads |" in markdown_table(rows)


def test_tf32_switch_sets_and_reports_both_flags(no_tf32):
    from stereomamba.inference.benchmark import set_tf32, tf32_state

    # no_tf32 (conftest) saves torch's flags and restores them afterwards; pytest's monkeypatch
    # cannot always restore these properties of torch's backend modules (it may try to delete them)
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = False, True  # torch's defaults
    assert tf32_state(torch.device("cpu")) == "n/a (CPU)"
    assert tf32_state(torch.device("cuda")) == "matmul off, cuDNN conv on"
    set_tf32("default")
    assert tf32_state(torch.device("cuda")) == "matmul off, cuDNN conv on"
    set_tf32("on")
    assert tf32_state(torch.device("cuda")) == "matmul on, cuDNN conv on"
    set_tf32("off")
    assert tf32_state(torch.device("cuda")) == "matmul off, cuDNN conv off"
    with pytest.raises(ValueError, match="--tf32"):
        set_tf32("maybe")


def test_a_size_that_fails_at_run_time_keeps_the_others_figures(tmp_path, capsys):
    out = tmp_path / "b.json"
    # sgbm with a 64 px range cannot match 48 px wide images; the 128 px wide size still runs
    rc = main(["benchmark", "--model", "sgbm", "--size", "32x48", "--size", "32x128", "--runs", "2", "--warmup", "0",
               "--device", "cpu", "--max-disp", "64", "--json", str(out)])
    text = capsys.readouterr().out
    assert rc == 1
    rows = json.loads(out.read_text())
    measured = [r for r in rows if "error" not in r]
    failed = [(r["model"], r["height"], r["width"]) for r in rows if "error" in r]
    assert [(r["model"], r["width"]) for r in measured] == [("sgbm", 128)]
    assert failed == [("sgbm", 32, 48)]
    assert "| sgbm |" in text and "Not measured: sgbm 32x48" in text


def test_memory_baseline_does_not_depend_on_what_ran_before():
    """The allocator keeps freed blocks for reuse: without handing them back first, a second,
    identical model reads as using almost nothing (measured: 64 MiB, then 0)."""
    from stereomamba.inference.benchmark import _RssPeak

    def peak_mib():
        with _RssPeak() as rss:
            blocks = [torch.ones(2**20) for _ in range(16)]  # 16 x 4 MiB, like a model's activations
            del blocks
        return (rss.peak - rss.base) / 2**20

    figures = [peak_mib() for _ in range(3)]
    assert all(60 < f < 80 for f in figures), figures
