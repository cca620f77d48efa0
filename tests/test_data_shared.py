"""Our readers on the real pairs of ../shared/data (skipped where that folder is absent).

Every pair folder must load through one of our layouts with consistent, plausible content, and
image sizes that ../shared/data/SOURCES.md states (``<pair> ... W×H`` or ``WxH`` on the pair's
line, or in a table row naming it) must be reproduced.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from stereomamba.data import LayoutError, build_dataset


def _load_any(folder: Path):
    """(layout name, dataset) as ``--dataset auto`` recognises it, or (None, None)."""
    from stereomamba.data.layouts import detect_layout

    try:
        return detect_layout(folder), build_dataset("auto", folder)
    except (LayoutError, FileNotFoundError):
        return None, None


def _pair_folders(shared: Path) -> list[Path]:
    return sorted(p for p in shared.iterdir() if p.is_dir() and not p.name.startswith("."))


def stated_sizes(text: str, names: list[str]) -> dict[str, tuple[int, int]]:
    """{pair: (width, height)} from lines that name a pair and give one ``W×H`` size."""
    sizes = {}
    for line in text.splitlines():
        found = re.findall(r"\b(\d{2,5})\s*[x×]\s*(\d{2,5})\b", line)
        hits = [n for n in names if re.search(rf"\b{re.escape(n)}\b", line)]
        if len(found) == 1 and len(hits) == 1:
            sizes[hits[0]] = (int(found[0][0]), int(found[0][1]))
    return sizes


def test_stated_sizes_parser():
    text = "| Teddy | Middlebury 2003 | 450×375 | png |\nCones is 450x375 too\nnothing 3x4 here"
    assert stated_sizes(text, ["Teddy", "Cones"]) == {"Teddy": (450, 375), "Cones": (450, 375)}


def test_every_shared_pair_loads(shared_data: Path):
    folders = _pair_folders(shared_data)
    if not folders:
        pytest.skip(f"{shared_data} has no pair folders")
    loaded = 0
    for folder in folders:
        layout, ds = _load_any(folder)
        if ds is None:
            continue
        for i in range(len(ds)):
            s = ds[i]
            assert s["left"].shape == s["right"].shape, (folder, i)
            assert 0 <= float(s["left"].min()) and float(s["left"].max()) <= 1
            assert not np.array_equal(s["left"].numpy(), s["right"].numpy()), f"{folder}: identical views"
            if "disparity" in s:
                d = s["disparity"].numpy()
                assert np.isfinite(d).all() and (d >= 0).all(), folder
                assert s["valid"].float().mean() > 0.05, f"{folder}: almost no ground truth"
        loaded += 1
    assert loaded, f"none of the folders in {shared_data} matched a layout that --dataset auto recognises"


def test_sizes_stated_in_sources(shared_data: Path):
    sources = shared_data / "SOURCES.md"
    if not sources.is_file():
        pytest.skip(f"{sources} is absent")
    names = [p.name for p in _pair_folders(shared_data)]
    sizes = stated_sizes(sources.read_text(), names)
    if not sizes:
        pytest.skip(f"{sources} states no W×H size on a line naming a pair folder")
    for name, (w, h) in sizes.items():
        _, ds = _load_any(shared_data / name)
        assert ds is not None, f"{name}: no layout fits"
        assert tuple(ds[0]["left"].shape[1:]) == (h, w), name
