"""Our checkpoint format: strict loading with readable reports, version checks, malformed files."""

from __future__ import annotations

import json

import pytest
import torch

import stereomamba as sm
from stereomamba.checkpoint import (
    FORMAT_VERSION,
    CheckpointError,
    check_state_dict,
    load_model,
    read_config,
    save_model,
)


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return sm.create_model("stereomamba-tiny")


def test_save_records_versions_and_round_trips(tmp_path, tiny):
    save_model(tiny, tmp_path / "m", extra={"note": "x"})
    meta = json.loads((tmp_path / "m" / "config.json").read_text())
    assert meta["format_version"] == FORMAT_VERSION and meta["note"] == "x"
    assert meta["written_by"] == {"stereomamba": sm.__version__, "torch": torch.__version__}
    loaded = load_model(tmp_path / "m")
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), tiny.state_dict().values()))
    with pytest.raises(CheckpointError, match="may not replace format_version, model"):
        save_model(tiny, tmp_path / "n", extra={"model": "oops", "format_version": 7})


def test_a_wrong_model_is_summarised_not_dumped(tiny):
    other = sm.create_model("gwcnet-gc").state_dict()
    with pytest.raises(CheckpointError) as info:
        check_state_dict(tiny, other, "g.pth")
    text = str(info.value)
    n_own = len(tiny.state_dict())
    assert f"missing ({n_own}): " in text and f"... and {n_own - 10} more" in text
    assert len(text) < 3000  # the counts and the first keys, not every one


def test_a_wrapper_prefix_is_pointed_out(tiny):
    state = {"model." + k: v for k, v in tiny.state_dict().items()}
    with pytest.raises(CheckpointError, match="extra prefix 'model.'; strip it"):
        check_state_dict(tiny, state, "lightning.ckpt")


@pytest.mark.parametrize("content,message", [
    ("[1, 2]", "expected a JSON object with a 'model' mapping"),
    ('{"model": {"max_disp": 96}}', "no integer format_version"),
    ('{"format_version": 99, "model": {}}', "format_version 99 is newer"),
    ('{"format_version": 0, "model": {}}', "format_version 0 is not one stereomamba ever wrote"),
    ('{"format_version": 1, "model": {"max_disp": "x"}}', "model.max_disp|max_disp"),
    ("{not json", "not a JSON file"),
])
def test_malformed_config_json_names_the_file(tmp_path, content, message):
    (tmp_path / "config.json").write_text(content)
    with pytest.raises(CheckpointError, match=message) as info:
        read_config(tmp_path)
    assert "config.json" in str(info.value)


def test_non_utf8_config_json(tmp_path):
    (tmp_path / "config.json").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(CheckpointError, match="config.json: not a JSON file"):
        read_config(tmp_path)


def test_a_config_json_missing_fields_is_refused_not_filled_with_defaults(tmp_path, tiny):
    save_model(tiny, tmp_path / "m")
    meta = json.loads((tmp_path / "m" / "config.json").read_text())
    for key in ("max_disp", "mean", "std"):
        del meta["model"][key]  # defaults would be 192 and other statistics than the weights'
    (tmp_path / "m" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="config.json: the 'model' config lacks max_disp, mean, std"):
        load_model(tmp_path / "m")


def test_normalisation_and_quirk_of_loaded_weights_cannot_be_overridden(tmp_path, tiny):
    save_model(tiny, tmp_path / "m")
    for key, value in (("mean", (0.0, 0.0, 0.0)), ("std", (1.0, 1.0, 1.0)), ("right_view_skips_conv", True)):
        with pytest.raises(CheckpointError, match=f"{key} belong to these weights"):
            load_model(tmp_path / "m", overrides={key: value})
    assert load_model(tmp_path / "m", overrides={"max_disp": 48}).config.max_disp == 48
    assert load_model(tmp_path / "m", overrides={"mean": tiny.config.mean}) is not None  # the stored value
    with pytest.raises(CheckpointError, match="mean belong"):
        sm.create_model("default", pretrained=True, mean=(0.0, 0.0, 0.0))
    # predict / evaluate / benchmark load --weights and --model default through the same check
    from stereomamba.inference.predictor import load_model_for_inference

    for source in ({"weights": tmp_path / "m"}, {"model_name": "default"}):
        with pytest.raises(CheckpointError, match="std belong"):
            load_model_for_inference(**source, overrides={"std": (0.2, 0.2, 0.2)})


def test_weights_come_back_in_the_dtype_they_were_saved_in_and_integer_weights_are_refused(tmp_path):
    import copy

    from safetensors.torch import load_file, save_file

    torch.manual_seed(0)
    model = sm.create_model("stereomamba-tiny").double()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1e-10)  # below float32's resolution: a cast would lose it
    save_model(model, tmp_path / "f64")
    loaded = load_model(tmp_path / "f64")
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), model.state_dict().values()))
    # a float weight stored as integers would load as truncated values
    save_model(copy.deepcopy(model).float(), tmp_path / "int")
    state = load_file(str(tmp_path / "int" / "weights.safetensors"))
    key = "backbone.patch_embed.proj.weight"
    state[key] = (state[key] * 100).to(torch.int8)
    save_file(state, str(tmp_path / "int" / "weights.safetensors"))
    with pytest.raises(CheckpointError, match=r"backbone.patch_embed.proj.weight: model torch.float32 vs .* torch.int8"):
        load_model(tmp_path / "int")


def test_images_of_another_dtype_than_the_weights_are_named(tiny):
    left = torch.rand(1, 3, 64, 64, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"images are torch.float64 but the weights torch.float32"):
        tiny.eval()(left, left.clone())
    gwc = sm.create_model("gwcnet-g", max_disp=48).eval()
    with pytest.raises(ValueError, match=r"images are torch.bfloat16 but the weights torch.float32"):
        gwc(left.bfloat16(), left.bfloat16())
    with torch.autocast("cpu", dtype=torch.bfloat16):  # autocast runs float32 weights on bf16 itself
        assert tiny(left.float(), left.float()).shape == (1, 64, 64)

