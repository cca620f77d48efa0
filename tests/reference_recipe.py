"""The deterministic weight recipe of ``shared/spec/reference_io/README.md`` (section 2).

Builds the authors' state dict (their key names and shapes, from the TSVs) with values drawn
per key, and loads the calibrated BatchNorm statistics stored in a fixture. Tests convert
that state dict with our converters and compare our outputs with the stored official ones.
"""

from __future__ import annotations

import ast
import json
import math
import zlib
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch

TSV = {
    "A": "state_dict_A_a39a3ee.tsv",
    "B": "state_dict_B_09493f6.tsv",
    "B0": "state_dict_B0_55ddd4a.tsv",
    "gwcnet-g": "state_dict_gwcnet-g_0987074.tsv",
    "gwcnet-gc": "state_dict_gwcnet-gc_0987074.tsv",
}


def read_tsv(path: Path) -> list[tuple[str, tuple[int, ...]]]:
    rows = []
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        key, shape = line.split("\t")
        rows.append((key, tuple(ast.literal_eval(shape))))
    return rows


def recipe_value(key: str, shape: tuple[int, ...]) -> np.ndarray:
    last = key.split(".")[-1]
    if last == "num_batches_tracked":
        return np.zeros(shape, dtype=np.int64)
    if last == "running_mean":
        return np.zeros(shape, dtype=np.float32)
    if last == "running_var":
        return np.ones(shape, dtype=np.float32)
    rng = np.random.default_rng(zlib.crc32(key.encode("utf-8")))
    if last in ("A_log", "A_logs"):
        value = np.log(1 + 15 * rng.uniform(size=shape))
    elif last in ("D", "Ds"):
        value = np.ones(shape)
    else:
        z = rng.standard_normal(shape)
        if last in ("dt_bias", "dt_projs_bias"):
            value = 0.1 * z
        elif len(shape) == 1 and last == "weight":
            value = 1 + 0.1 * z
        elif len(shape) == 1:
            value = 0.1 * z
        else:
            value = z / math.sqrt(int(np.prod(shape[1:])))
    return value.astype(np.float32)


def official_state_dict(reference_dir: Path, version: str) -> OrderedDict[str, torch.Tensor]:
    """The official state dict of ``version`` (A, B, B0, gwcnet-g, gwcnet-gc) under the recipe."""
    rows = read_tsv(reference_dir / TSV[version])
    return OrderedDict((k, torch.from_numpy(recipe_value(k, s))) for k, s in rows)


def load_fixture(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


def fixture_meta(fixture: dict[str, np.ndarray]) -> dict:
    return json.loads(str(fixture["meta"]))


def with_calibrated_bn(state: OrderedDict[str, torch.Tensor], fixture: dict[str, np.ndarray],
                       prefix: str = "") -> OrderedDict[str, torch.Tensor]:
    """Replace running_mean / running_var by the fixture's ``bnstat.*`` arrays (every one must be used)."""
    out = OrderedDict(state)
    used = 0
    for name, arr in fixture.items():
        if not name.startswith("bnstat."):
            continue
        key = prefix + name[len("bnstat."):]
        if key not in out:
            raise KeyError(f"fixture BN statistic {name} has no state-dict entry {key}")
        out[key] = torch.from_numpy(arr.astype(np.float32))
        used += 1
    if used == 0:
        raise KeyError("fixture holds no bnstat.* arrays")
    return out


def load_inputs(reference_dir: Path, fixture: dict[str, np.ndarray]) -> tuple[torch.Tensor, torch.Tensor]:
    meta = fixture_meta(fixture)
    name = meta["input"] if meta["input"].endswith(".npz") else meta["input"] + ".npz"
    inputs = load_fixture(reference_dir / name)
    return torch.from_numpy(inputs["input_left"]), torch.from_numpy(inputs["input_right"])
