"""GwcNet models: registry entries, parameter counts, padding, input checks and strict conversion."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from reference_recipe import official_state_dict, read_tsv
from stereomamba.checkpoint import CheckpointError, load_model, save_model
from stereomamba.models.convert import from_official_state_dict
from stereomamba.models.gwcnet import convert_gwcnet_g, convert_gwcnet_gc
from stereomamba.registry import create_model, get_entry, list_models


@pytest.mark.parametrize("name,params,concat", [("gwcnet-g", 6_518_560, 0), ("gwcnet-gc", 6_909_728, 12)])
def test_registry_entry_and_parameter_count(name: str, params: int, concat: int) -> None:
    assert name in list_models()
    entry = get_entry(name)
    assert entry.size_multiple == 16
    with torch.device("meta"):
        model = create_model(name)
    assert model.config.architecture == name and model.config.max_disp == 192
    assert model.config.num_groups == 40 and model.config.concat_channels == concat
    assert sum(p.numel() for p in model.parameters()) == params


@pytest.mark.parametrize("layout,tsv", [("gwcnet-g", "state_dict_gwcnet-g_0987074.tsv"),
                                        ("gwcnet-gc", "state_dict_gwcnet-gc_0987074.tsv")])
def test_every_official_key_maps(reference_io: Path, layout: str, tsv: str) -> None:
    rows = read_tsv(reference_io / tsv)
    state = {k: torch.zeros(s) for k, s in rows}
    convert = convert_gwcnet_g if layout == "gwcnet-g" else convert_gwcnet_gc
    name, ours, dropped = convert(state)
    assert name == layout and dropped == [] and len(ours) == len(rows)
    assert ours["disparity_head.classif3.2.weight"].shape == (1, 32, 3, 3, 3)


@pytest.fixture(scope="module")
def official_g(reference_io: Path) -> dict[str, torch.Tensor]:
    return dict(official_state_dict(reference_io, "gwcnet-g"))


def test_conversion_reports_missing_key(official_g: dict[str, torch.Tensor]) -> None:
    state = dict(official_g)
    del state["dres2.conv3.0.1.weight"]
    with pytest.raises(CheckpointError, match=r"missing \(1\): disparity_head\.dres2\.conv3\.0\.1\.weight"):
        convert_gwcnet_g(state)


def test_conversion_reports_extra_key(official_g: dict[str, torch.Tensor]) -> None:
    state = dict(official_g)
    state["feature_extraction.lastconv.2.weight"] = torch.zeros(12, 128, 1, 1)  # a gc key offered to g
    with pytest.raises(CheckpointError, match=r"not recognised.*feature_extraction\.lastconv\.2\.weight"):
        convert_gwcnet_g(state)


def test_conversion_reports_wrong_shape(official_g: dict[str, torch.Tensor]) -> None:
    state = dict(official_g)
    state["dres0.0.0.weight"] = torch.zeros(32, 64, 3, 3, 3)  # gc's dres0 offered to g
    with pytest.raises(CheckpointError, match=r"disparity_head\.dres0\.0\.0\.weight: model \(32, 40, 3, 3, 3\)"):
        convert_gwcnet_g(state)


def test_module_prefix_and_roundtrip(official_g: dict[str, torch.Tensor], tmp_path: Path) -> None:
    model = from_official_state_dict({"module." + k: v for k, v in official_g.items()}, "gwcnet-g")
    torch.testing.assert_close(model.disparity_head.classif3[2].weight, official_g["classif3.2.weight"])
    save_model(model, tmp_path / "g")
    again = load_model(tmp_path / "g")
    assert again.config.architecture == "gwcnet-g"
    for k, v in model.state_dict().items():
        assert torch.equal(again.state_dict()[k], v), k


@pytest.fixture(scope="module")
def small_gc() -> torch.nn.Module:
    torch.manual_seed(0)
    return create_model("gwcnet-gc", max_disp=32).eval()


@pytest.mark.parametrize("mode", ["replicate", "zeros"])
def test_any_size_is_padded_bottom_right_and_cropped(mode: str) -> None:
    torch.manual_seed(0)
    model = create_model("gwcnet-g", max_disp=32, pad_mode=mode).eval()
    left, right = torch.randn(1, 3, 21, 37), torch.randn(1, 3, 21, 37)
    pad = {"mode": "replicate"} if mode == "replicate" else {"mode": "constant", "value": 0.0}
    with torch.no_grad():
        out = model(left, right)
        # by hand: pad to 32 x 48 at the bottom and right, run, keep the top-left 21 x 37
        full = model(F.pad(left, (0, 11, 0, 11), **pad), F.pad(right, (0, 11, 0, 11), **pad))
    assert out.shape == (1, 21, 37)
    torch.testing.assert_close(out, full[:, :21, :37], rtol=0, atol=1e-5)


def test_train_mode_returns_four_cropped_maps(small_gc: torch.nn.Module) -> None:
    small_gc.train()
    try:
        maps = small_gc(torch.randn(2, 3, 20, 30), torch.randn(2, 3, 20, 30))
    finally:
        small_gc.eval()
    assert len(maps) == 4 and all(m.shape == (2, 20, 30) for m in maps)
    assert all(bool(((m >= 0) & (m <= 31)).all()) for m in maps)


def test_input_errors(small_gc: torch.nn.Module) -> None:
    x = torch.zeros(1, 3, 16, 16)
    with pytest.raises(ValueError, match=r"left image must be B x 3 x H x W, got \(1, 1, 16, 16\)"):
        small_gc(torch.zeros(1, 1, 16, 16), x)
    with pytest.raises(ValueError, match="differ in shape"):
        small_gc(x, torch.zeros(1, 3, 16, 32))
    bad = x.clone()
    bad[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="right image contains NaN"):
        small_gc(x, bad)
    with pytest.raises(ValueError, match="floating point"):
        small_gc(x.to(torch.uint8), x.to(torch.uint8))


def test_config_errors() -> None:
    with pytest.raises(ValueError, match="multiple of 16"):
        create_model("gwcnet-g", max_disp=100)
    with pytest.raises(ValueError, match="concat_channels must be 0"):
        create_model("gwcnet-g", concat_channels=12)
    with pytest.raises(ValueError, match="pad_mode"):
        create_model("gwcnet-gc", pad_mode="reflect")
    with pytest.raises(ValueError, match="divide the 320"):
        create_model("gwcnet-g", num_groups=48)


def test_train_step_gives_finite_gradients_everywhere() -> None:
    from stereomamba.models.loss import disparity_loss

    torch.manual_seed(0)
    model = create_model("gwcnet-gc", max_disp=32).train()
    left, right = torch.randn(1, 3, 16, 32), torch.randn(1, 3, 16, 32)
    gt = torch.full((1, 16, 32), 5.0)
    loss = disparity_loss(model(left, right), gt, 32)
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert missing == []
    # the deepest classifier and the first tower conv both receive signal
    assert model.disparity_head.classif3[2].weight.grad.abs().sum() > 0
    assert model.feature_extraction.firstconv[0][0].weight.grad.abs().sum() > 0
