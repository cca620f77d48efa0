"""GwcNet-g / -gc against the official outputs of shared/spec/reference_io (README sections 4 and 7).

The official state dict is rebuilt with the weight recipe, its BatchNorm statistics replaced by the
calibrated ones of the fixture, converted with our converter and loaded strictly. Eval mode is
compared on ``disp_eval`` / ``cost3_eval`` (running statistics); train mode on ``disp_train_0..3`` /
``cost3_train`` (batch statistics, each view normalised on its own).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from reference_recipe import fixture_meta, load_fixture, official_state_dict, with_calibrated_bn
from stereomamba.models.aggregation import build_gwc_volume
from stereomamba.models.convert import from_official_state_dict

# README section 7: float64 within 1e-5 max|x| (disparity 1e-4 px); float32 1e-2 px and 1e-3 max|x|
TOLERANCE = {
    torch.float64: {"disp": 1e-4, "logits_rel": 1e-5},
    torch.float32: {"disp": 1e-2, "logits_rel": 1e-3},
}
SIZES = ("64x128", "96x160")
# float64 3D convs are slow on CPU (5-15 s a case on the shared 2 cores): by default one float64
# case (g, 64x128) and float32 cases that cover both models and both sizes; --runslow runs all 8
DEFAULT_CASES = {("gwcnet-g", "64x128", "f64"), ("gwcnet-g", "64x128", "f32"),
                 ("gwcnet-gc", "64x128", "f32"), ("gwcnet-gc", "96x160", "f32")}
CASES = [
    pytest.param(layout, size, dtype, id=f"{layout}-{size}-{tag}",
                 marks=[] if (layout, size, tag) in DEFAULT_CASES else [pytest.mark.slow])
    for layout in ("gwcnet-g", "gwcnet-gc") for size in SIZES
    for dtype, tag in ((torch.float64, "f64"), (torch.float32, "f32"))
]


def _inputs(reference_io: Path, fixture: dict, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    # meta["input"] names the inputs file without its ".npz" suffix
    name = fixture_meta(fixture)["input"]
    inputs = load_fixture(reference_io / (name if name.endswith(".npz") else name + ".npz"))
    return (torch.from_numpy(inputs["input_left"]).to(dtype), torch.from_numpy(inputs["input_right"]).to(dtype))


def _run(model: torch.nn.Module, left: torch.Tensor, right: torch.Tensor):  # type: ignore[no-untyped-def]
    captured: list[torch.Tensor] = []
    hook = model.disparity_head.classif3.register_forward_hook(lambda m, i, o: captured.append(o.detach()))
    try:
        with torch.no_grad():
            out = model(left, right)
    finally:
        hook.remove()
    return out, captured[-1]


def _max_abs(a: torch.Tensor, ref: np.ndarray) -> float:
    return float((a.double() - torch.from_numpy(ref).double()).abs().max())


def _check(name: str, got: torch.Tensor, ref: np.ndarray, tol: float) -> None:
    assert tuple(got.shape) == ref.shape, f"{name}: shape {tuple(got.shape)} vs official {ref.shape}"
    err = _max_abs(got, ref)
    assert err <= tol, f"{name}: max |ours - official| = {err:.3g} > {tol:.3g}"


def _model_for(reference_io: Path, layout: str, fixture: dict, dtype: torch.dtype) -> torch.nn.Module:
    state = with_calibrated_bn(official_state_dict(reference_io, layout), fixture)
    return from_official_state_dict(state, layout).to(dtype)


@pytest.mark.parametrize("layout,size,dtype", CASES)
def test_gwcnet_matches_official(reference_io: Path, layout: str, size: str, dtype: torch.dtype) -> None:
    fixture = load_fixture(reference_io / f"{layout.replace('-', '_')}_{size}.npz")
    left, right = _inputs(reference_io, fixture, dtype)
    model = _model_for(reference_io, layout, fixture, dtype)
    tol = TOLERANCE[dtype]

    model.eval()
    disp, cost3 = _run(model, left, right)
    _check("disp_eval", disp, fixture["disp_eval"], tol["disp"])
    _check("cost3_eval", cost3, fixture["cost3_eval"], tol["logits_rel"] * np.abs(fixture["cost3_eval"]).max())

    model.train()
    maps, cost3 = _run(model, left, right)
    assert len(maps) == 4
    for i, m in enumerate(maps):
        _check(f"disp_train_{i}", m, fixture[f"disp_train_{i}"], tol["disp"])
    _check("cost3_train", cost3, fixture["cost3_train"], tol["logits_rel"] * np.abs(fixture["cost3_train"]).max())


def test_train_mode_bn_is_per_view(reference_io: Path) -> None:
    # the fixture is sensitive to the per-view BN: batching both views through the tower breaks it
    fixture = load_fixture(reference_io / "gwcnet_g_64x128.npz")
    left, right = _inputs(reference_io, fixture, torch.float64)
    model = _model_for(reference_io, "gwcnet-g", fixture, torch.float64).train()
    with torch.no_grad():
        both, _ = model.feature_extraction(torch.cat((left, right)))
        batched = build_gwc_volume(both[:1], both[1:], 48, 40)
        per_view = model.cost_volume(left, right)
    assert float((batched - per_view).abs().max()) > 1e-3 * float(per_view.abs().max())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("layout", ["gwcnet-g", "gwcnet-gc"])
def test_gwcnet_matches_official_on_cuda(reference_io: Path, layout: str, no_tf32: None) -> None:
    fixture = load_fixture(reference_io / f"{layout.replace('-', '_')}_64x128.npz")
    left, right = (t.cuda() for t in _inputs(reference_io, fixture, torch.float32))
    model = _model_for(reference_io, layout, fixture, torch.float32).cuda().eval()
    disp, cost3 = _run(model, left, right)
    _check("disp_eval (cuda)", disp.cpu(), fixture["disp_eval"], TOLERANCE[torch.float32]["disp"])
    _check("cost3_eval (cuda)", cost3.cpu(), fixture["cost3_eval"], 1e-3 * np.abs(fixture["cost3_eval"]).max())
    model.train()
    maps, _ = _run(model, left, right)
    for i, m in enumerate(maps):
        _check(f"disp_train_{i} (cuda)", m.cpu(), fixture[f"disp_train_{i}"], TOLERANCE[torch.float32]["disp"])
