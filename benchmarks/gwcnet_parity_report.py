"""Print the max deviation of our GwcNet-g/-gc from the official reference outputs.

Uses the helpers of ``tests/test_gwcnet_parity.py`` (recipe weights, calibrated BN statistics,
strict conversion). Usage: ``OMP_NUM_THREADS=1 python benchmarks/gwcnet_parity_report.py [reference_io_dir]``
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from reference_recipe import load_fixture  # noqa: E402
from test_gwcnet_parity import _inputs, _max_abs, _model_for, _run  # noqa: E402


def report(reference_io: Path, layout: str, size: str, dtype: torch.dtype) -> str:
    fixture = load_fixture(reference_io / f"{layout.replace('-', '_')}_{size}.npz")
    left, right = _inputs(reference_io, fixture, dtype)
    model = _model_for(reference_io, layout, fixture, dtype).eval()
    disp, cost3 = _run(model, left, right)
    rows = {"disp_eval_px": _max_abs(disp, fixture["disp_eval"]),
            "cost3_eval_rel": _max_abs(cost3, fixture["cost3_eval"]) / np.abs(fixture["cost3_eval"]).max()}
    model.train()
    maps, cost3 = _run(model, left, right)
    rows["disp_train_px"] = max(_max_abs(m, fixture[f"disp_train_{i}"]) for i, m in enumerate(maps))
    rows["cost3_train_rel"] = _max_abs(cost3, fixture["cost3_train"]) / np.abs(fixture["cost3_train"]).max()
    return f"{layout:9s} {size} {str(dtype)[6:]:7s} " + " ".join(f"{k}={v:.2e}" for k, v in rows.items())


def main() -> int:
    reference_io = Path(sys.argv[1]) if len(sys.argv) > 1 else REPO.parent / "shared" / "spec" / "reference_io"
    if not reference_io.is_dir():
        print(f"reference fixtures not found: {reference_io}", file=sys.stderr)
        return 1
    cases = [(m, s, d) for m in ("gwcnet-g", "gwcnet-gc") for s in ("64x128", "96x160")
             for d in (torch.float64, torch.float32)]
    for case in tqdm(cases, desc="parity"):
        tqdm.write(report(reference_io, *case))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
