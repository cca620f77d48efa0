from __future__ import annotations

import dataclasses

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


def test_values_that_would_break_a_builder_are_refused():
    for override, shown in (("model.num_groups=0", "num_groups=0"), ("model.d_state=0", "d_state=0"),
                            ("model.std=[0.2, 0, 0.2]", "std=(0.2, 0.0, 0.2)"),
                            ("model.drop_path_rate=1.5", "drop_path_rate=1.5")):
        with pytest.raises(ConfigError, match=shown.replace("(", r"\(").replace(")", r"\)")):
            apply_overrides(ExperimentConfig(), [override])
    assert apply_overrides(ModelConfig(), {"depths": [2, 0]}).depths == (2, 0)  # an empty stage is legal
    for text in ("optim.lr=.inf", "optim.lr=nan", "optim.lr=inf"):
        with pytest.raises(ConfigError, match="finite number"):
            apply_overrides(ExperimentConfig(), [text])


def test_strings_yaml_turned_into_numbers_or_booleans():
    # a folder named 2024 is a string field's value, not an error
    assert apply_overrides(ExperimentConfig(), ["data.root=2024"]).data.root == "2024"
    # YAML 1.1 reads `no` as false: say so instead of "expected a string, got False"
    with pytest.raises(ConfigError, match="quote the value"):
        apply_overrides(ExperimentConfig(), ["train.amp=no"])


def test_a_section_with_every_line_commented_out_is_its_defaults(tmp_path):
    (tmp_path / "c.yaml").write_text("model:\n  # max_disp: 96\noptim:\n  lr: 0.001\n")
    cfg = load_yaml(tmp_path / "c.yaml")
    assert cfg.model == ModelConfig() and cfg.optim.lr == 1e-3


def test_a_yaml_error_names_the_file_once(tmp_path):
    from stereomamba.engine.experiment import load_experiment

    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError) as info:
        load_experiment(tmp_path / "list.yaml")
    assert str(info.value).count("list.yaml") == 1 and "expected a mapping" in str(info.value)


@pytest.mark.parametrize("text, where", [("model:\n  name: [oops\n", "at line 3, column 1"),
                                         ("a: 1\n  b: 2\n", "at line 2, column 4"),
                                         ("model:\n  x: 1\x07\n", "unacceptable character #x0007")])
def test_bad_yaml_is_one_line_with_its_place(tmp_path, text, where):
    (tmp_path / "bad.yaml").write_text(text)
    with pytest.raises(ConfigError) as info:
        load_yaml(tmp_path / "bad.yaml")
    assert "\n" not in str(info.value) and where in str(info.value)


def test_a_binary_config_file_is_named(tmp_path):
    (tmp_path / "bin.yaml").write_bytes(b"\xdb\xff\x00model: 1")
    with pytest.raises(ConfigError, match="bin.yaml: not a YAML text file"):
        load_yaml(tmp_path / "bin.yaml")


def test_a_bad_override_value_is_one_line():
    with pytest.raises(ConfigError) as info:
        apply_overrides(ExperimentConfig(), ["model.max_disp=[1"])
    assert "\n" not in str(info.value) and "model.max_disp=[1" in str(info.value)


def test_apply_overrides_leaves_the_given_config_untouched():
    from stereomamba.config import ExperimentConfig, apply_overrides

    cfg = ExperimentConfig()
    changed = apply_overrides(cfg, ["data.dataset_options.min_disp=2.0"])
    assert changed.data.dataset_options == {"min_disp": 2.0}
    assert cfg.data.dataset_options == {}  # a dict field of the original was edited in place before


def test_normalisation_statistics_by_name():
    from stereomamba.config import NORMALIZATION_STATISTICS, from_dict, to_dict

    cfg = apply_overrides(ExperimentConfig(), ["model.mean=scared", "model.std=Scared"])
    # data-and-protocols.md's SCARED figures, stored as numbers (config.json stays plain)
    assert cfg.model.mean == (0.5339, 0.3666, 0.4537) and cfg.model.std == (0.2006, 0.1978, 0.2128)
    assert list(to_dict(cfg)["model"]["mean"]) == [0.5339, 0.3666, 0.4537]
    assert from_dict(ModelConfig, {"mean": "imagenet"}).mean == (0.485, 0.456, 0.406)
    assert set(NORMALIZATION_STATISTICS) == {"imagenet", "sceneflow", "scared", "ris2017", "stereomis"}
    with pytest.raises(ConfigError, match=r"model.mean: 'kitti' names no statistics; named ones: imagenet"):
        apply_overrides(ExperimentConfig(), ["model.mean=kitti", "model.std=kitti"])
    # a mean of one dataset with the std of another normalises for neither
    with pytest.raises(ConfigError, match=r"model.mean names 'scared' but model.std is \[0.229, 0.224, 0.225\]"):
        apply_overrides(ExperimentConfig(), ["model.mean=scared"])
    with pytest.raises(ConfigError, match="mean names 'scared' but std names 'ris2017'"):
        from_dict(ModelConfig, {"mean": "scared", "std": "ris2017"})
    # the constructor and dataclasses.replace resolve names too
    assert ModelConfig(mean=" SCARED", std="scared").std == (0.2006, 0.1978, 0.2128)
    assert dataclasses.replace(ModelConfig(), mean="stereomis", std="stereomis").mean == (0.2516, 0.3255, 0.5639)
