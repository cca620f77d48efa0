"""Numerical parity with the authors' StereoMamba code (shared/spec/reference_io).

The official state dict is rebuilt with the README's weight recipe, its calibrated BatchNorm
statistics loaded, converted with our converters and run on the stored inputs. Every stored
array must match within the README section 7 float32 thresholds: disparities within 0.01 px,
intermediates and logits within 1e-3 * max|x|.

Per model, one eval pass (every intermediate captured with hooks) and one train pass. The train
pass also re-derives the calibrated BN statistics (reset, cumulative momentum) and compares them
with the stored ones: that checks that BatchNorm sees each view separately, as theirs does.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn as nn

import stereomamba
from reference_recipe import fixture_meta, load_fixture, official_state_dict, with_calibrated_bn
from stereomamba.models import aggregation

DISP_TOL_PX = 1e-2
REL_TOL = 1e-3
LAYOUT = {"A": "paper", "B": "release", "B0": "release"}


def _inputs(reference_io: Path, fixture: dict, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    name = fixture_meta(fixture)["input"]  # stored without the ".npz" suffix
    inputs = load_fixture(reference_io / (name if name.endswith(".npz") else name + ".npz"))
    return (torch.from_numpy(inputs["input_left"]).to(dtype), torch.from_numpy(inputs["input_right"]).to(dtype))


def assert_matches(name: str, ours: torch.Tensor, fixture: dict, disp_tol: float = DISP_TOL_PX,
                   rel_tol: float = REL_TOL) -> None:
    ref = fixture[name]
    got = ours.detach().cpu().double().numpy()
    assert got.shape == ref.shape, f"{name}: shape {got.shape} vs reference {ref.shape}"
    err = float(np.abs(got - ref).max())
    tol = disp_tol if name.startswith("disp_") else rel_tol * float(np.abs(ref).max())
    assert err <= tol, f"{name}: max |ours - official| = {err:.3g} > {tol:.3g}"


class Capture:
    """Records what the model computes on the way: module outputs and the cost-volume call."""

    def __init__(self, model: nn.Module, monkeypatch: pytest.MonkeyPatch) -> None:
        self.calls: dict[str, list] = {}
        names = ["backbone", "fusion", "head.dres0", "head.classif3"]
        if model.cross is not None:
            names += ["cross.mamba"] + (["cross.patch_embed"] if model.cross.patch_embed is not None else [])
        for name in names:
            model.get_submodule(name).register_forward_hook(self._hook(name))
        original = aggregation.build_gwc_volume

        def volume(left, right, levels, groups):  # type: ignore[no-untyped-def]
            out = original(left, right, levels, groups)
            self.calls.setdefault("volume", []).append((left, right, out))
            return out

        monkeypatch.setattr(aggregation, "build_gwc_volume", volume)

    def _hook(self, name: str):  # type: ignore[no-untyped-def]
        def record(_module, _inputs, output):  # type: ignore[no-untyped-def]
            self.calls.setdefault(name, []).append(output)
        return record

    def clear(self) -> None:
        self.calls.clear()

    def view_pair(self, name: str) -> tuple[torch.Tensor, torch.Tensor]:
        """(left, right) outputs of a module called once on both views batched, or once per view."""
        calls = self.calls[name]
        if len(calls) == 2:
            return calls[0], calls[1]
        (out,) = calls
        return out[:1], out[1:]


def _build(reference_io: Path, version: str, size: str, dtype: torch.dtype = torch.float32):
    fixture = load_fixture(reference_io / f"stereomamba_{version}_{size}.npz")
    state = with_calibrated_bn(official_state_dict(reference_io, version), fixture)
    model = stereomamba.from_official_state_dict(state, LAYOUT[version], drop_path_rate=0.0).to(dtype).eval()
    left, right = _inputs(reference_io, fixture, dtype)
    return model, fixture, left, right


def _reset_bn_for_calibration(model: nn.Module) -> None:
    for m in model.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.reset_running_stats()
            m.momentum = None  # cumulative average: a module called per view keeps the mean of both


def _official_to_ours(version: str):  # type: ignore[no-untyped-def]
    from stereomamba.models import stereomamba as sm

    rules = {"A": sm._PAPER_RULES, "B": sm._RELEASE_RULES_SHARED, "B0": sm._RELEASE_RULES_SEPARATE}[version]
    return sm._renamer(rules)


def check_eval(model, fixture, left, right, capture: Capture, full: bool) -> None:  # type: ignore[no-untyped-def]
    capture.clear()
    with torch.no_grad():
        disp = model(left, right)
    assert_matches("disp_eval", disp, fixture)
    assert_matches("cost3_eval", capture.calls["head.classif3"][0], fixture)
    back_l, back_r = capture.calls["backbone"][0], None
    b = left.shape[0]
    back_r = [f[b:] for f in back_l]
    back_l = [f[:b] for f in back_l]
    for i, f in enumerate(back_l):
        if f"backbone_left_{i}" in fixture:
            assert_matches(f"backbone_left_{i}", f, fixture)
    if not full:
        return
    for i, f in enumerate(back_r):
        assert_matches(f"backbone_right_{i}", f, fixture)
    assert_matches("mff_left", capture.view_pair("fusion")[0], fixture)
    if "f0_left" in fixture:
        assert_matches("f0_left", capture.view_pair("cross.patch_embed")[0], fixture)
    (attn_l, attn_r), = capture.calls["cross.mamba"]
    h, w = fixture["mff_left"].shape[1:3]
    assert_matches("xattn_mamba_left", attn_l.view(b, h, w, -1), fixture)
    assert_matches("xattn_mamba_right", attn_r.view(b, h, w, -1), fixture)
    (feat_l, feat_r, volume), = capture.calls["volume"]
    assert_matches("xattn_left", feat_l, fixture)
    assert_matches("xattn_right", feat_r, fixture)
    assert_matches("gwc_volume", volume, fixture)
    assert_matches("dres0", capture.calls["head.dres0"][0], fixture)


def check_train_and_bn_stats(model, fixture, left, right, capture: Capture, version: str) -> None:  # type: ignore[no-untyped-def]
    capture.clear()
    _reset_bn_for_calibration(model)
    model.train()
    try:
        with torch.no_grad():
            maps = model(left, right)
    finally:
        model.eval()
    assert isinstance(maps, list) and len(maps) == 4
    for i, m in enumerate(maps):
        assert_matches(f"disp_train_{i}", m, fixture)
    assert_matches("cost3_train", capture.calls["head.classif3"][0], fixture)
    # the statistics this single train pass accumulated are the fixture's calibrated ones
    rename = _official_to_ours(version)
    ours = model.state_dict()
    names = [k for k in fixture if k.startswith("bnstat.")]
    assert names
    for name in names:
        key = rename(name[len("bnstat."):])
        assert key is not None, name
        assert_matches(name, ours[key], fixture)


@pytest.fixture(scope="module")
def models_64(reference_io):  # type: ignore[no-untyped-def]
    return {}


def _cached(cache: dict, reference_io: Path, version: str, size: str):  # type: ignore[no-untyped-def]
    """One converted model per version for the whole module, reset to its converted weights
    (tests change BN statistics and the train/eval flag) before each use."""
    if (version, size) not in cache:
        model, fixture, left, right = _build(reference_io, version, size)
        cache[(version, size)] = (model, {k: v.clone() for k, v in model.state_dict().items()}, fixture, left, right)
    model, state, fixture, left, right = cache[(version, size)]
    model.load_state_dict(state)
    for m in model.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.momentum = 0.1
    return model.eval(), fixture, left, right


@pytest.mark.parametrize("version", ["A", "B"])
def test_eval_all_intermediates_64x128(version, reference_io, models_64, monkeypatch):
    model, fixture, left, right = _cached(models_64, reference_io, version, "64x128")
    check_eval(model, fixture, left, right, Capture(model, monkeypatch), full=True)


@pytest.mark.parametrize("version", ["A", "B", "B0"])
def test_train_maps_and_bn_calibration_64x128(version, reference_io, models_64, monkeypatch):
    model, fixture, left, right = _cached(models_64, reference_io, version, "64x128")
    check_train_and_bn_stats(model, fixture, left, right, Capture(model, monkeypatch), version)


def test_eval_b0_64x128(reference_io, models_64, monkeypatch):
    model, fixture, left, right = _cached(models_64, reference_io, "B0", "64x128")
    assert model.config.fusion_shared_upsample is False
    check_eval(model, fixture, left, right, Capture(model, monkeypatch), full=False)


@pytest.mark.parametrize("version", ["A", "B", "B0"])
def test_eval_with_recipe_bn_statistics(version, reference_io, models_64):
    """``disp_eval_recipestats``: running mean 0 / var 1 as the recipe sets them."""
    model, fixture, left, right = _cached(models_64, reference_io, version, "64x128")
    for m in model.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.reset_running_stats()  # exactly the recipe's values
    with torch.no_grad():
        assert_matches("disp_eval_recipestats", model(left, right), fixture)


@pytest.mark.parametrize("version", ["A", "B"])
def test_96x160_finals_and_backbone(version, reference_io, monkeypatch):
    """Odd grids (3x5 at H/32 for A) and a partial last SSD chunk (960 tokens)."""
    model, fixture, left, right = _build(reference_io, version, "96x160")
    capture = Capture(model, monkeypatch)
    check_eval(model, fixture, left, right, capture, full=False)
    check_train_and_bn_stats(model, fixture, left, right, capture, version)


@pytest.mark.slow
@pytest.mark.parametrize("version", ["A", "B"])
def test_float64_within_reference_rounding(version, reference_io, monkeypatch):
    """In float64 every array agrees to the README's float64 thresholds (1e-4 px, 1e-5 relative)."""
    model, fixture, left, right = _build(reference_io, version, "64x128", torch.float64)
    capture = Capture(model, monkeypatch)
    with torch.no_grad():
        disp = model(left, right)
    assert_matches("disp_eval", disp, fixture, disp_tol=1e-4, rel_tol=1e-5)
    assert_matches("cost3_eval", capture.calls["head.classif3"][0], fixture, rel_tol=1e-5)
    (feat_l, feat_r, volume), = capture.calls["volume"]
    assert_matches("xattn_left", feat_l, fixture, rel_tol=1e-5)
    assert_matches("xattn_right", feat_r, fixture, rel_tol=1e-5)
    assert_matches("gwc_volume", volume, fixture, rel_tol=1e-5)


def check_on_device(reference_io: Path, version: str, device: torch.device, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """Every eval intermediate and the train pass, with the model and inputs on ``device``."""
    model, fixture, left, right = _build(reference_io, version, "64x128")
    model, left, right = model.to(device), left.to(device), right.to(device)
    capture = Capture(model, monkeypatch)
    check_eval(model, fixture, left, right, capture, full=True)
    check_train_and_bn_stats(model, fixture, left, right, capture, version)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("version", ["A", "B"])
def test_matches_official_on_cuda(version, reference_io, monkeypatch, no_tf32):
    """The same thresholds on the CUDA scan backends (chunked PyTorch, or mamba_ssm where importable)."""
    check_on_device(reference_io, version, torch.device("cuda"), monkeypatch)


def test_symmetric_cross_branch_misses_the_official_outputs(reference_io, models_64):
    """Sanity of the fixture and of the switch: without the right-view quirk the maps are far off."""
    model, fixture, left, right = _cached(models_64, reference_io, "A", "64x128")
    model.cross.mamba.right_view_skips_conv = False
    try:
        with torch.no_grad():
            disp = model(left, right)
    finally:
        model.cross.mamba.right_view_skips_conv = True
    assert float(np.abs(disp.numpy() - fixture["disp_eval"]).max()) > 1.0
