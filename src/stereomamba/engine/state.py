"""Checkpoints of a run: ``RUN/checkpoints/step_XXXXXX/{weights.safetensors, config.json, state.pt}``.

A checkpoint is assembled in a hidden temporary folder and renamed into place, and the ``latest`` /
``best`` pointer files are replaced atomically afterwards, so a kill at any moment leaves the previous
checkpoint and pointers intact. ``state.pt`` holds everything else needed to continue exactly:
optimiser, scheduler, grad scaler, step, epoch, best validation EPE and the RNG states of every rank.
"""

from __future__ import annotations

import io
import os
import random
import re
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn as nn

from ..checkpoint import CheckpointError, atomic_write_bytes, save_model

STATE_NAME = "state.pt"
STEP_DIR = re.compile(r"^step_(\d{6,})$")


def step_dir_name(step: int) -> str:
    return f"step_{step:06d}"


def capture_rng() -> dict[str, Any]:
    """This process's RNG states in types that ``torch.load(weights_only=True)`` accepts."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {"kind": kind, "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached": float(cached)},
        "python": random.getstate(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def write_pointer(checkpoints: Path, name: str, target: str) -> None:
    atomic_write_bytes(checkpoints / name, (target + "\n").encode())


def resolve_model_dir(path: str | Path) -> Path:
    """A model folder as given, or a run's pointer file (``checkpoints/best``, ``latest``) resolved
    by :func:`read_pointer` to the checkpoint folder it names."""
    path = Path(path)
    if path.is_file() and path.name in ("best", "latest"):
        target = read_pointer(path.parent, path.name)
        if target is not None:
            return target
    return path


def existing_model_dir(path: str | Path, flag: str = "--weights") -> Path:
    """:func:`resolve_model_dir`, refusing what is no model folder with the reason: a run's
    ``best`` that does not exist yet (marked at scheduled validations only) names ``latest``."""
    directory = resolve_model_dir(path)
    if not directory.is_dir():
        if directory.name == "best" and (directory.parent / "latest").is_file():
            raise FileNotFoundError(f"{flag} {directory}: this run has no best checkpoint yet (best is marked at "
                                    f"scheduled validations); use {directory.parent / 'latest'}")
        raise FileNotFoundError(f"{flag} {directory}: not a directory (expected weights.safetensors + config.json)")
    return directory


def read_pointer(checkpoints: Path, name: str) -> Path | None:
    path = checkpoints / name
    if not path.is_file():
        return None
    target = path.read_text().strip()
    if not STEP_DIR.match(target):
        raise CheckpointError(f"{path}: does not name a checkpoint folder (got {target!r})")
    full = checkpoints / target
    if not (full / STATE_NAME).is_file():
        raise CheckpointError(f"{path} points at {full}, which has no {STATE_NAME}")
    return full


def save_checkpoint(checkpoints: Path, step: int, model: nn.Module, state: dict[str, Any],
                    extra: dict[str, Any] | None = None) -> Path:
    """Write the checkpoint of ``step`` atomically and return its folder (pointers are not touched)."""
    final = checkpoints / step_dir_name(step)
    tmp = checkpoints / f".{final.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        save_model(model, tmp, extra=extra)
        buf = io.BytesIO()
        torch.save(state, buf)
        atomic_write_bytes(tmp / STATE_NAME, buf.getvalue())
        if final.exists():
            # only when a resumed run saves the step it resumed from again; the content is equal
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def load_state(folder: Path) -> dict[str, Any]:
    path = folder / STATE_NAME
    if not path.is_file():
        raise CheckpointError(f"{folder}: no {STATE_NAME}; not a training checkpoint")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure means the same thing to the user
        raise CheckpointError(f"{path}: corrupt training state ({e})") from None


def prune(checkpoints: Path, keep: int) -> list[Path]:
    """Delete all but the newest ``keep`` step folders, never the ones ``latest``/``best`` name."""
    if keep <= 0:
        return []
    steps = sorted((p for p in checkpoints.iterdir() if p.is_dir() and STEP_DIR.match(p.name)),
                   key=lambda p: int(STEP_DIR.match(p.name).group(1)))  # type: ignore[union-attr]
    protected = {p for p in (read_pointer(checkpoints, "latest"), read_pointer(checkpoints, "best")) if p}
    removed = []
    for p in steps[:-keep]:
        if p not in protected:
            shutil.rmtree(p)
            removed.append(p)
    return removed
