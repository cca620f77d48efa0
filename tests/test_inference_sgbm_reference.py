"""Reproduce the SGBM figures of ../shared/data/SOURCES.md with `stereomamba evaluate`.

SOURCES.md is not part of the repository; where it is absent (or ../shared/data is) the test
skips. Where it is present, the SGBM parameters are read from it (``name = value`` / ``name:
value`` with OpenCV's parameter names) and so are the figures: a Markdown table whose header has
``EPE`` and/or ``Bad`` columns and whose rows name a pair (a folder under ../shared/data) and
mention SGBM. Each pair is evaluated with ``--model sgbm --dataset auto`` and those parameters,
over every ground-truth pixel, and every figure must match to the precision it is printed with.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from stereomamba.cli.main import main

# OpenCV parameter name -> our ModelConfig field
PARAMETERS = {"blocksize": "sgbm_block_size", "p1": "sgbm_p1", "p2": "sgbm_p2",
              "uniquenessratio": "sgbm_uniqueness_ratio", "specklewindowsize": "sgbm_speckle_window_size",
              "specklerange": "sgbm_speckle_range", "disp12maxdiff": "sgbm_disp12_max_diff",
              "prefiltercap": "sgbm_pre_filter_cap", "mindisparity": "sgbm_min_disparity",
              "numdisparities": "max_disp"}
METRIC_COLUMNS = {"epe": "epe", "bad1": "bad1", "bad2": "bad2", "bad3": "bad3", "bad5": "bad5", "d1": "d1"}


PRODUCT = r"-?\d+(?:\s*(?:\*\*|[*^×])\s*\d+)*"  # 600, 8*3*5*5, 8 * 3 * 5^2, 8·3·5**2, 8·3·5² -> integer


def _integer(expr: str) -> int:
    value = 1
    for factor in re.split(r"\s*[*×]\s*(?![*])", re.sub(r"\s*(\^|\*\*)\s*", "^", expr)):
        base, _, power = factor.partition("^")
        value *= int(base) ** int(power or 1)
    return value


def parse_parameters(text: str) -> dict[str, object]:
    """ModelConfig overrides from SOURCES.md: OpenCV's parameter names with integer values or
    products of integers, the mode (``StereoSGBM_MODE_SGBM_3WAY``, ``mode = HH`` or "3-way"), and
    colour input where a line about SGBM says it matched colour rather than grey images."""
    found: dict[str, object] = {}
    for name, expr in re.findall(rf"\b([A-Za-z][A-Za-z0-9_]*)\s*[=:]\s*({PRODUCT})(?![\d.])", text.replace("·", "*").replace("²", "^2")):
        key = name.lower().replace("_", "")
        if key in PARAMETERS:
            found[PARAMETERS[key]] = _integer(expr)
    mode = re.search(r"MODE_(SGBM_3WAY|HH4|HH|SGBM)\b", text) or re.search(r"\bmode\s*[=:]\s*(SGBM_3WAY|HH4|HH|SGBM)\b",
                                                                          text, re.IGNORECASE)
    if mode:
        found["sgbm_mode"] = mode.group(1).lower()
    elif re.search(r"\b3[- ]?way\b", text, re.IGNORECASE):
        found["sgbm_mode"] = "sgbm_3way"
    about_sgbm = " ".join(line for line in text.splitlines() if "sgbm" in line.lower()).lower()
    if re.search(r"\b(colou?r|bgr|3[- ]channel)\b", about_sgbm) and not re.search(r"\b(gr[ae]y(scale)?)\b", about_sgbm):
        found["sgbm_color"] = True
    return found


def parse_figures(text: str) -> dict[str, dict[str, tuple[float, int]]]:
    """{pair: {metric: (value, decimals)}} from SGBM rows of Markdown tables with metric columns."""
    figures: dict[str, dict[str, tuple[float, int]]] = {}
    header: list[str] | None = None
    for line in text.splitlines():
        if not line.strip().startswith("|"):
            header = None
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        keys = [re.sub(r"[^a-z0-9]", "", c.lower()) for c in cells]
        if any(k in METRIC_COLUMNS for k in keys):
            header = keys
            continue
        if header is None or set("".join(cells)) <= set("-: ") or "sgbm" not in line.lower():
            continue
        pair = next((c for c, k in zip(cells, header) if k in ("pair", "scene", "image", "name", "dataset")), cells[0])
        for cell, key in zip(cells, header):
            number = re.fullmatch(r"(-?\d+(?:\.(\d+))?)\s*%?", cell)
            if key in METRIC_COLUMNS and number:
                figures.setdefault(pair, {})[METRIC_COLUMNS[key]] = (float(number.group(1)),
                                                                      len(number.group(2) or ""))
    return figures


def test_parsers_on_a_made_up_sources_text():
    text = ("SGBM: blockSize = 5, P1 = 600, P2=2400, uniquenessRatio: 10\n\n"
            "| pair | method | EPE | Bad2 |\n|---|---|---|---|\n| Teddy | SGBM | 2.31 | 12.5 % |\n"
            "| Teddy | ours | 1.0 | 3.0 |\n")
    assert parse_parameters(text) == {"sgbm_block_size": 5, "sgbm_p1": 600, "sgbm_p2": 2400,
                                      "sgbm_uniqueness_ratio": 10}
    assert parse_figures(text) == {"Teddy": {"epe": (2.31, 2), "bad2": (12.5, 1)}}
    opencv_style = ("cv2.StereoSGBM_create(minDisparity=0, numDisparities=128, blockSize=3, P1=8*3*3**2,\n"
                    "    P2 = 32 * 3 * 3^2, speckle_range=2, mode=cv2.STEREO_SGBM_MODE_HH) on the colour images")
    assert parse_parameters(opencv_style) == {"sgbm_min_disparity": 0, "max_disp": 128, "sgbm_block_size": 3,
                                              "sgbm_p1": 216, "sgbm_p2": 864, "sgbm_speckle_range": 2,
                                              "sgbm_mode": "hh", "sgbm_color": True}
    assert parse_parameters("OpenCV SGBM (3-way), P1 = 8·3·5²") == {"sgbm_mode": "sgbm_3way", "sgbm_p1": 600}
    assert "sgbm_color" not in parse_parameters("SGBM on grayscale versions of the colour images")


def test_evaluate_reproduces_the_sgbm_figures_of_sources_md(shared_data: Path, tmp_path: Path):
    sources = shared_data / "SOURCES.md"
    if not sources.is_file():
        pytest.skip(f"{sources} is absent")
    text = sources.read_text()
    figures = parse_figures(text)
    if not figures:
        pytest.fail(f"{sources} exists but no SGBM figures could be read from it: adapt parse_figures")
    params = parse_parameters(text)
    for pair, expected in figures.items():
        root = shared_data / pair
        assert root.is_dir(), f"SOURCES.md names pair {pair!r} but {root} does not exist"
        out = tmp_path / pair
        argv = ["evaluate", "--model", "sgbm", "--device", "cpu", "--dataset", "auto", "--root", str(root),
                "--out", str(out), "--gt-max-disp", "1e9"]  # every ground-truth pixel, whatever its disparity
        argv += [a for k, v in params.items() for a in ("--model-set", f"{k}={str(v).lower()}")]
        assert main(argv) == 0
        overall = json.loads((out / "summary.json").read_text())["overall"]
        for metric, (value, decimals) in expected.items():
            assert round(overall[metric], decimals) == pytest.approx(value, abs=10**-decimals), (pair, metric)
