"""The learning check: configs/tiny-synthetic.yaml at least halves validation EPE (slow: ~12-19 min on 2 busy cores)."""

from __future__ import annotations

from pathlib import Path

import pytest

from stereomamba.engine import load_experiment, train
from stereomamba.engine.records import read_metrics

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "tiny-synthetic.yaml"


@pytest.mark.slow
def test_tiny_synthetic_halves_validation_epe(tmp_path: Path) -> None:
    cfg = load_experiment(CONFIG, ["train.progress=false"])
    summary = train(cfg, tmp_path / "learn")
    assert summary["step"] >= 300  # "a few hundred steps"; the time budget may end it before max_steps
    vals = [r for r in read_metrics(tmp_path / "learn") if r.get("val_epe") is not None]
    initial, final = vals[0], vals[-1]
    assert initial["step"] == 0 and final["step"] == summary["step"]
    assert final["val_epe"] <= 0.5 * initial["val_epe"], (
        f"val EPE went from {initial['val_epe']:.3f} to {final['val_epe']:.3f}, not halved")
