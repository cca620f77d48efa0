"""Experiment configs: registry-based model sections, strict keys, shipped configs."""

from __future__ import annotations

from pathlib import Path

import pytest

from stereomamba.config import ConfigError, ExperimentConfig, load_yaml, save_yaml
from stereomamba.engine import build_model, load_experiment, resolve_experiment
from stereomamba.registry import get_entry

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_model_name_takes_the_entry_defaults_and_applies_the_model_section() -> None:
    cfg = resolve_experiment({"model_name": "stereomamba-tiny", "model": {"max_disp": 48}})
    tiny = get_entry("stereomamba-tiny").default_config
    assert cfg.model.max_disp == 48
    assert cfg.model.dims == tiny.dims and cfg.model.depths == tiny.depths  # not the paper's defaults
    assert ExperimentConfig().model.dims != tiny.dims


def test_an_emptied_model_section_keeps_the_named_models_config(tmp_path: Path) -> None:
    # every line of `model:` commented out: YAML gives None, which must not mean the paper model
    (tmp_path / "exp.yaml").write_text("model_name: stereomamba-tiny\nmodel:\n  # max_disp: 64\ndata:\n")
    cfg = load_experiment(tmp_path / "exp.yaml")
    tiny = get_entry("stereomamba-tiny").default_config
    assert (cfg.model.dims, cfg.model.depths, cfg.model.max_disp) == (tiny.dims, tiny.depths, tiny.max_disp)
    assert cfg.data == ExperimentConfig().data


def test_overrides_apply_after_the_file_and_unknown_keys_fail_by_name() -> None:
    cfg = resolve_experiment({"model_name": "stereomamba-tiny", "optim": {"lr": 0.1}},
                             ["optim.lr=0.5", "model.agg_channels=4"])
    assert cfg.optim.lr == 0.5 and cfg.model.agg_channels == 4
    with pytest.raises(ConfigError, match="train.sed"):
        resolve_experiment({}, ["train.sed=1"])
    with pytest.raises(ConfigError, match="model_name: unknown model 'nope'"):
        resolve_experiment({"model_name": "nope"})


def test_resolved_config_reloads_to_the_same_model(tmp_path: Path) -> None:
    cfg = resolve_experiment({"model_name": "stereomamba-tiny"}, ["model.max_disp=32"])
    save_yaml(cfg, tmp_path / "config.yaml")
    again = load_experiment(tmp_path / "config.yaml")
    assert again == cfg
    assert load_yaml(tmp_path / "config.yaml", ExperimentConfig) == cfg
    a, b = build_model(cfg), build_model(again)
    assert [(k, v.shape) for k, v in a.state_dict().items()] == [(k, v.shape) for k, v in b.state_dict().items()]


@pytest.mark.parametrize("name", ["sceneflow.yaml", "scared-finetune.yaml", "scared-finetune-onecycle.yaml",
                                  "tiny-synthetic.yaml"])
def test_shipped_configs_load_strictly(name: str) -> None:
    cfg = load_experiment(CONFIGS / name)
    assert cfg.loss.weights == (0.5, 0.5, 0.7, 1.0)
    assert cfg.optim.name == "adamw"


def test_shipped_recipes_follow_the_paper() -> None:
    sf = load_experiment(CONFIGS / "sceneflow.yaml")
    assert (sf.optim.lr, sf.optim.betas, sf.optim.weight_decay) == (2e-4, (0.9, 0.999), 1e-4)
    assert (sf.schedule.name, sf.schedule.epochs, sf.data.batch_size) == ("onecycle", 40, 14)
    assert sf.data.crop_size == (256, 512) and sf.model.max_disp == 192
    ft = load_experiment(CONFIGS / "scared-finetune.yaml")
    oc = load_experiment(CONFIGS / "scared-finetune-onecycle.yaml")
    assert (ft.schedule.name, oc.schedule.name) == ("constant", "onecycle")
    for c in (ft, oc):
        assert (c.optim.lr, c.schedule.epochs, c.data.batch_size, c.data.crop_size) == (1e-3, 150, 5, (384, 640))


def test_the_retired_eval_section_loads_only_with_its_old_inert_defaults(tmp_path: Path) -> None:
    import yaml

    from stereomamba.config import to_dict

    data = yaml.safe_load((CONFIGS / "tiny-synthetic.yaml").read_text())
    # run folders written before its removal hold this section with its defaults
    old = {**data, "eval": {"protocol": "disparity", "max_disp": 192.0, "min_gt_fraction": 0.1}}
    assert resolve_experiment(old) == resolve_experiment(data)
    stored = tmp_path / "config.yaml"
    stored.write_text(yaml.safe_dump({**to_dict(resolve_experiment(data)), "eval": old["eval"]}))
    assert load_yaml(stored) == resolve_experiment(data)
    # a value someone set there never had an effect: say so instead of ignoring it again
    with pytest.raises(ConfigError, match=r"eval: this section never reached any code.*--gt-max-disp"):
        resolve_experiment({**data, "eval": {"max_disp": 96}})


def test_validation_panels_draw_one_frame_in_the_same_colours_whatever_the_prediction() -> None:
    import torch

    from stereomamba.engine.visualize import validation_panel

    left = torch.zeros(3, 8, 10)
    gt = torch.full((8, 10), 20.0)
    gt[0, 0] = 40.0
    a = validation_panel(left, torch.full((8, 10), 20.0), gt)
    b = validation_panel(left, torch.full((8, 10), 60.0), gt)
    assert (a[8:, :10] == b[8:, :10]).all()  # the ground-truth quadrant


def test_packaged_configs_are_found_from_any_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    from stereomamba.engine.experiment import packaged_configs

    # the repository's configs/ is the packaged folder (a link), so an installed package has them
    assert sorted(p.name for p in packaged_configs().glob("*.yaml")) == sorted(p.name for p in CONFIGS.glob("*.yaml"))
    monkeypatch.chdir(tmp_path)
    want = load_experiment(CONFIGS / "tiny-synthetic.yaml")
    assert load_experiment("configs/tiny-synthetic.yaml") == want == load_experiment("tiny-synthetic")
    assert "using the packaged" in capsys.readouterr().err
    (tmp_path / "configs").mkdir()
    (tmp_path / "configs" / "tiny-synthetic.yaml").write_text("model_name: stereomamba-tiny\n")
    assert load_experiment("configs/tiny-synthetic.yaml") != want  # a file that is there wins
    with pytest.raises(ConfigError, match="config file not found: no-such-config"):
        load_experiment("no-such-config")


def test_a_bad_override_is_blamed_on_the_command_line_not_the_file(tmp_path):
    from stereomamba.config import ConfigError

    (tmp_path / "exp.yaml").write_text("model_name: stereomamba-tiny\n")
    with pytest.raises(ConfigError, match=r"^--set schedule.max_step=3: unknown config key"):
        load_experiment(tmp_path / "exp.yaml", ["schedule.max_step=3"])
    (tmp_path / "bad.yaml").write_text("model_name: stereomamba-tiny\nschedule: {max_step: 3}\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: unknown config key"):
        load_experiment(tmp_path / "bad.yaml", ["schedule.max_steps=3"])


def test_a_bad_override_beside_a_bad_file_is_still_the_override_s(tmp_path):
    from stereomamba.config import ConfigError

    (tmp_path / "exp.yaml").write_text("model_name: nope-model\n")  # fixed by the --set below
    with pytest.raises(ConfigError, match=r"^--set .*: unknown config key.*schedule.max_stepz"):
        load_experiment(tmp_path / "exp.yaml", ["model_name=stereomamba-tiny", "schedule.max_stepz=1"])


def test_a_bad_file_and_a_bad_override_are_both_named(tmp_path):
    from stereomamba.config import ConfigError

    (tmp_path / "exp.yaml").write_text("model_name: stereomamba-tiny\nschedule: {max_step: 3}\n")
    with pytest.raises(ConfigError, match=r"exp.yaml: .*schedule.max_step\b.*; --set schedule.max_stepz=1: "):
        load_experiment(tmp_path / "exp.yaml", ["schedule.max_stepz=1"])
