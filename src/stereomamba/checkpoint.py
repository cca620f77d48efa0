"""Our on-disk model format: ``weights.safetensors`` + ``config.json`` in one directory.

``config.json`` holds the architecture (a :class:`ModelConfig`, normalisation statistics
included) so that :func:`load_model` can rebuild the network without any other input.
Loading is strict: every missing, unexpected or mis-shaped tensor is reported at once.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn

from .config import ConfigError, ModelConfig, from_dict, to_dict

WEIGHTS_NAME = "weights.safetensors"
CONFIG_NAME = "config.json"
FORMAT_VERSION = 1
# fields that change what the weights compute without changing any tensor's shape: the strict
# load cannot catch an override of them, so load_model refuses one that changes them
WEIGHT_BOUND_FIELDS = ("mean", "std", "right_view_skips_conv")
# ModelConfig fields added after files of format 1 were written (the bundled weights among them):
# such files may lack them and get the defaults, which the networks' weights do not depend on
# (they configure the OpenCV baseline); every other field must be present
FIELDS_ADDED_SINCE_FORMAT_1 = ("sgbm_fill", "sgbm_color")


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, corrupt or does not match the model."""


SHOWN_KEYS = 10  # per kind of mismatch: a wrong model would otherwise print hundreds of keys


def _shared_prefix_hint(missing: list[str], unexpected: list[str]) -> str:
    """If the unexpected keys are the missing ones under one extra prefix (``model.``, ``_orig_mod.``,
    ``backbone.``...), say which: that is a wrapper to strip, not another architecture."""
    if not missing or not unexpected:
        return ""
    first = unexpected[0]
    for key in missing:
        if first.endswith("." + key):
            prefix = first[: len(first) - len(key)]
            if all(k.startswith(prefix) for k in unexpected) and {k[len(prefix):] for k in unexpected} >= set(missing):
                return f"  hint: the checkpoint's keys carry the extra prefix {prefix!r}; strip it"
            break
    return ""


def listed_keys(items: list[str]) -> str:
    """The first SHOWN_KEYS of ``items`` and how many more: a key list a person can read."""
    shown = "; ".join(items[:SHOWN_KEYS])
    return shown + (f"; ... and {len(items) - SHOWN_KEYS} more" if len(items) > SHOWN_KEYS else "")


def check_state_dict(model: nn.Module, state: Mapping[str, torch.Tensor], source: str = "checkpoint") -> None:
    """Raise :class:`CheckpointError` counting every missing, unexpected and mis-shaped key (the first
    few of each named)."""
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    mismatched = sorted(
        f"{k}: model {tuple(own[k].shape)} vs {source} {tuple(state[k].shape)}"
        for k in set(own) & set(state)
        if tuple(own[k].shape) != tuple(state[k].shape)
    )
    # loading casts silently: integer (or boolean) values for a float weight are truncated weights
    # (an integer buffer such as BatchNorm's step count stored as floats converts harmlessly)
    wrong_type = sorted(
        f"{k}: model {own[k].dtype} vs {source} {state[k].dtype}"
        for k in set(own) & set(state)
        if own[k].dtype.is_floating_point and not state[k].dtype.is_floating_point
    )
    if missing or unexpected or mismatched or wrong_type:
        lines = [f"{source} does not match the model ({len(own)} tensors in the model, {len(state)} in the file):"]
        for title, items in (("missing", missing), ("unexpected", unexpected), ("shape mismatch", mismatched),
                             ("type mismatch", wrong_type)):
            if items:
                lines.append(f"  {title} ({len(items)}): " + listed_keys(items))
        hint = _shared_prefix_hint(missing, unexpected)
        raise CheckpointError("\n".join(lines + ([hint] if hint else [])))


def load_state_dict_strict(model: nn.Module, state: Mapping[str, torch.Tensor], source: str = "checkpoint") -> None:
    check_state_dict(model, state, source)
    model.load_state_dict(dict(state), strict=True)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write via a temporary file in the same folder, then rename: a kill never leaves half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        # mkstemp creates 0600 files; give the result the permissions a plain open() would
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_model(model: nn.Module, directory: str | Path, extra: dict[str, Any] | None = None) -> Path:
    """Write ``model`` (which must carry ``.config``) in our format to ``directory``."""
    from safetensors.torch import save

    cfg = getattr(model, "config", None)
    if not isinstance(cfg, ModelConfig):
        raise CheckpointError("model has no ModelConfig in .config; build it with create_model()")
    reserved = sorted(set(extra or {}) & {"format_version", "model", "written_by"})
    if reserved:
        raise CheckpointError(f"save_model: extra may not replace {', '.join(reserved)} (written by save_model)")
    directory = Path(directory)
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    atomic_write_bytes(directory / WEIGHTS_NAME, save(tensors))
    from . import __version__

    meta = {"format_version": FORMAT_VERSION, "model": to_dict(cfg),
            "written_by": {"stereomamba": __version__, "torch": torch.__version__}, **(extra or {})}
    atomic_write_bytes(directory / CONFIG_NAME, (json.dumps(meta, indent=2) + "\n").encode())
    return directory


def read_config(directory: str | Path) -> tuple[ModelConfig, dict[str, Any]]:
    directory = Path(directory)
    path = directory / CONFIG_NAME
    if not path.is_file():
        hint = ""
        if (directory / "checkpoints" / "best").is_file():  # a training run's folder
            hint = f" (a training run: give {directory / 'checkpoints' / 'best'} or .../latest)"
        raise CheckpointError(f"{directory}: no {CONFIG_NAME}; expected a directory written by "
                              f"`stereomamba convert` or training (weights.safetensors + config.json){hint}")
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path}: not a JSON file ({e})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("model"), dict):
        raise CheckpointError(f"{path}: not a stereomamba config (expected a JSON object with a 'model' mapping)")
    version = meta.get("format_version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise CheckpointError(f"{path}: no integer format_version; not written by stereomamba's save_model")
    if version > FORMAT_VERSION:
        raise CheckpointError(f"{path}: format_version {version} is newer than this stereomamba reads "
                              f"({FORMAT_VERSION}): upgrade stereomamba")
    if version < 1:
        raise CheckpointError(f"{path}: format_version {version} is not one stereomamba ever wrote (1..{FORMAT_VERSION})")
    try:
        cfg = from_dict(ModelConfig, meta["model"])
    except ConfigError as e:
        raise CheckpointError(f"{path}: not a valid stereomamba config ({e})") from None
    # save_model writes every field: one that is missing would silently take a default that the
    # weights were not trained with (max_disp, the normalisation, a layout quirk)
    missing = [f.name for f in dataclasses.fields(ModelConfig)
               if f.name not in meta["model"] and f.name not in FIELDS_ADDED_SINCE_FORMAT_1]
    if missing:
        raise CheckpointError(f"{path}: the 'model' config lacks {', '.join(missing)}; a config.json written by "
                              "save_model has every field (edited by hand, or written by another tool?)")
    return cfg, meta


def read_weights(path: str | Path) -> dict[str, torch.Tensor]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"weights file not found: {path}")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"{path}: corrupt or not a safetensors file ({e})") from None


def load_model(directory: str | Path, map_location: str | torch.device = "cpu",
               overrides: Mapping[str, Any] | None = None) -> nn.Module:
    """Rebuild a model saved by :func:`save_model` and load its weights strictly.

    ``overrides`` change config fields the weights do not depend on (``max_disp``, ``pad_mode``);
    one that changes a tensor's shape fails the strict load, naming it, and one of
    :data:`WEIGHT_BOUND_FIELDS` (the normalisation, the authors' right-view quirk) is refused.
    """
    from .config import apply_overrides
    from .registry import build_from_config

    directory = Path(directory)
    cfg, _ = read_config(directory)
    if overrides:
        changed = apply_overrides(cfg, dict(overrides))
        bound = [k for k in WEIGHT_BOUND_FIELDS if getattr(changed, k) != getattr(cfg, k)]
        if bound:
            raise CheckpointError(f"{directory}: {', '.join(bound)} belong to these weights (they were trained or "
                                  "converted with them) and cannot be changed when loading them")
        cfg = changed
    model = build_from_config(cfg)
    state = read_weights(directory / WEIGHTS_NAME)
    floating = {t.dtype for t in state.values() if t.dtype.is_floating_point}
    if len(floating) == 1 and (dtype := next(iter(floating))) != torch.float32:
        model = model.to(dtype)  # a float64 / bfloat16 model comes back as it was saved, not cast to float32
    load_state_dict_strict(model, state, source=str(directory / WEIGHTS_NAME))
    return model.to(map_location).eval()
