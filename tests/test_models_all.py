"""Every registered model honours the forward contract; exact parameter counts of the spec."""

from __future__ import annotations

import pytest
import torch

from stereomamba.cli.main import main
from stereomamba.registry import create_model, get_entry, list_models

# spec sections 1.7 and 2 (release: the official 30,623,104 minus the 262,400 of their dead conv)
EXACT_PARAMETERS = {
    "stereomamba": 62_506_448,
    "stereomamba-release": 30_360_704,
    "gwcnet-g": 6_518_560,
    "gwcnet-gc": 6_909_728,
    # our own definitions (docs/models.md), held so the documented counts cannot drift
    "stereomamba-base": 5_983_568,
    "stereomamba-tiny": 1_030_764,
    "default": 1_030_764,
}
# spec section 1.7, the paper model part by part
PAPER_PARTS = {
    "backbone.patch_embed": 4_896,
    "backbone.stages.0": 433_920,
    "backbone.stages.1": 1_568_256,
    "backbone.stages.2": 22_584_960,
    "backbone.stages.3": 18_359_808,
    "fusion": 14_083_968,
    "cross": 1_895_088,
    "head": 3_575_552,
}
# odd sizes: every model has to pad to its multiple and crop back
H, W = 37, 75
# the classical matchers (sgbm, sgbm-filled) have nothing to learn
LEARNED = [n for n in list_models() if "classical" not in get_entry(n).tags]


def n_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


@pytest.fixture(scope="module")
def built() -> dict:
    return {}


def _model(cache: dict, name: str) -> torch.nn.Module:
    if name not in cache:
        torch.manual_seed(0)
        cache[name] = create_model(name)
    return cache[name]


def _pair(batch: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    return torch.randn(batch, 3, H, W, generator=g), torch.randn(batch, 3, H, W, generator=g)


def test_the_expected_models_are_registered():
    names = set(list_models())
    assert {"stereomamba", "stereomamba-base", "stereomamba-release", "stereomamba-tiny"} <= names
    for name in names:
        cfg = get_entry(name).default_config
        assert len(cfg.mean) == 3 and len(cfg.std) == 3 and cfg.max_disp > 0


@pytest.mark.parametrize("name", sorted(EXACT_PARAMETERS))
def test_exact_parameter_counts(name, built):
    if name not in list_models():
        pytest.skip(f"{name} is not registered in this checkout")
    assert n_params(_model(built, name)) == EXACT_PARAMETERS[name]


def test_release_with_the_earlier_separate_upsamplers_b0():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        model = create_model("stereomamba-release", fusion_shared_upsample=False)
    assert n_params(model) == 31_147_264  # docs/models.md: the B0 layout


def test_paper_parameter_breakdown(built):
    model = _model(built, "stereomamba")
    assert {part: n_params(model.get_submodule(part)) for part in PAPER_PARTS} == PAPER_PARTS


@pytest.mark.parametrize("name", LEARNED)
def test_train_forward_backward_reaches_every_parameter(name, built):
    model = _model(built, name).train()
    left, right = _pair()
    maps = model(left, right)
    assert isinstance(maps, list) and len(maps) == model.config.num_hourglasses + 1
    for m in maps:
        assert m.shape == (1, H, W) and bool(torch.isfinite(m).all())
    model.zero_grad(set_to_none=True)
    sum(m.mean() for m in maps).backward()
    no_grad = [n for n, p in model.named_parameters() if p.grad is None]
    assert not no_grad, f"{name}: parameters without gradient: {no_grad[:5]}"
    bad = [n for n, p in model.named_parameters() if not bool(torch.isfinite(p.grad).all())]
    assert not bad, f"{name}: non-finite gradients in {bad[:5]}"


@pytest.mark.parametrize("name", LEARNED)
def test_eval_returns_one_map_in_range(name, built):
    model = _model(built, name).eval()
    left, right = _pair(batch=2)
    with torch.no_grad():
        disp = model(left, right)
    assert isinstance(disp, torch.Tensor) and disp.shape == (2, H, W)
    assert bool(torch.isfinite(disp).all())
    assert float(disp.min()) >= 0.0 and float(disp.max()) <= model.config.max_disp - 1


@pytest.mark.parametrize("name", LEARNED)
def test_bad_inputs_raise_clear_errors(name, built):
    model = _model(built, name).eval()
    left, right = _pair()
    # the message names the offending shapes
    with pytest.raises(ValueError, match=r"\(1, 3, 37, 75\).*\(1, 3, 37, 74\)"):
        model(left, right[..., :-1])
    with pytest.raises(ValueError, match=r"3 x H x W.*\(1, 1, 37, 75\)"):
        model(left[:, :1], right[:, :1])
    # wide enough for every model's own size limits (sgbm needs W > its disparity range)
    nan, finite = torch.zeros(1, 3, 32, 256), torch.zeros(1, 3, 32, 256)
    nan[0, 1, 3, 4] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        model(nan, finite)
    with pytest.raises(ValueError, match=r"share dtype and device"):
        model(finite, finite.double())
    with pytest.raises(ValueError, match=r"empty input \(0, 3, 32, 256\)"):
        model(finite[:0], finite[:0])


def test_sgbm_is_parameter_free_and_rejects_bad_shapes():
    if "sgbm" not in list_models():
        pytest.skip("sgbm is not registered in this checkout")
    model = create_model("sgbm").eval()
    assert n_params(model) == 0
    left, right = torch.zeros(1, 3, 32, 256), torch.zeros(1, 3, 32, 256)
    with pytest.raises(ValueError, match=r"\(1, 3, 32, 256\).*\(1, 3, 32, 255\)"):
        model(left, right[..., :-1])
    with pytest.raises(ValueError, match=r"\(1, 1, 32, 256\)"):
        model(left[:, :1], right[:, :1])
    nan = left.clone()
    nan[0, 2, 5, 7] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        model(nan, right)


def test_models_command_lists_every_model(capsys):
    assert main(["models"]) == 0
    out = capsys.readouterr().out
    for name in list_models():
        assert name in out
    assert "62,506,448" in out and "30,360,704" in out
    assert "padded to x32" in out and "padded to x16" in out


def test_the_base_ablation_keeps_the_papers_drop_path_rates():
    base = create_model("stereomamba-base")
    rates = [m.rate for m in base.modules() if type(m).__name__ == "DropPath"]
    assert rates and max(rates) == pytest.approx(0.1 / 14)  # §1's second of 15 blocks, not 0.1
