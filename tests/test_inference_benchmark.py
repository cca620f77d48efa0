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
    assert f"| sleeper | 7 | 8x16 | {torch.get_num_threads()} (torch) | 2 + 5 |" in table and "I/O not included" in table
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
    assert f"| sgbm | 0 | 48x128 | {torch.get_num_threads()} (OpenCV) | 1 + 3 |" in capsys.readouterr().out
    assert cv2.getNumThreads() == torch.get_num_threads()
    assert all(r["thread_pool"] == "OpenCV" for r in rows)
    assert main(["benchmark", "--model", "no-such-model", "--size", "32x96"]) == 1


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


def test_a_failing_target_keeps_the_others_figures(tmp_path, capsys):
    out = tmp_path / "b.json"
    # sgbm with a 64 px range cannot match 48 px wide images; the 128 px wide size still runs,
    # and a weights folder that does not exist is reported, not fatal
    rc = main(["benchmark", "--model", "sgbm", "--weights", str(tmp_path / "missing"), "--size", "32x48",
               "--size", "32x128", "--runs", "2", "--warmup", "0", "--device", "cpu", "--max-disp", "64",
               "--json", str(out)])
    text = capsys.readouterr().out
    assert rc == 1
    rows = json.loads(out.read_text())
    measured = [r for r in rows if "error" not in r]
    failed = [(r["model"], r["height"], r["width"]) for r in rows if "error" in r]
    assert [(r["model"], r["width"]) for r in measured] == [("sgbm", 128)]
    assert failed == [("sgbm", 32, 48), ("missing", 32, 48), ("missing", 32, 128)]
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
