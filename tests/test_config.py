from __future__ import annotations

import pytest

from stereomamba.config import (
    ConfigError,
    ExperimentConfig,
    ModelConfig,
    apply_overrides,
    load_yaml,
    save_yaml,
)


def test_yaml_round_trip(tmp_path):
    cfg = apply_overrides(ExperimentConfig(), ["model.max_disp=96", "optim.lr=1e-3", "data.crop_size=[128,256]"])
    save_yaml(cfg, tmp_path / "c.yaml")
    back = load_yaml(tmp_path / "c.yaml")
    assert back == cfg
    assert back.model.max_disp == 96 and back.optim.lr == 1e-3 and back.data.crop_size == (128, 256)


def test_unknown_key_is_named(tmp_path):
    (tmp_path / "c.yaml").write_text("model:\n  max_dips: 96\n")
    with pytest.raises(ConfigError, match="model.max_dips"):
        load_yaml(tmp_path / "c.yaml")
    with pytest.raises(ConfigError, match="optim.lrr"):
        apply_overrides(ExperimentConfig(), ["optim.lrr=1"])
    with pytest.raises(ConfigError, match="nosection"):
        apply_overrides(ExperimentConfig(), ["nosection.x=1"])


def test_wrong_types_fail():
    with pytest.raises(ConfigError, match="model.max_disp"):
        apply_overrides(ExperimentConfig(), ["model.max_disp=abc"])
    with pytest.raises(ConfigError, match="model.cross_attention"):
        apply_overrides(ExperimentConfig(), ["model.cross_attention=3"])
    with pytest.raises(ConfigError, match="not of the form"):
        apply_overrides(ExperimentConfig(), ["model.max_disp"])
    with pytest.raises(ConfigError, match="expected 3 values"):
        apply_overrides(ModelConfig(), {"mean": [0.1, 0.2]})
