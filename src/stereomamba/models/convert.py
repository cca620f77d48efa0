"""Converters from the authors' state dicts to our models.

``from_official_state_dict(state_dict, layout, **overrides)`` builds our model for ``layout``
and loads the converted weights strictly. Each layout module supplies a function
``convert_<layout>(state_dict) -> (model_name, our_state_dict, dropped_keys)``; the mapping of
every official key is explicit, and :func:`strict_map` fails naming every key that is left
unmapped, missing or mis-shaped.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn as nn

from ..checkpoint import CheckpointError, listed_keys, load_state_dict_strict

# layout name -> "module:function"; the function returns (registry name, converted state, dropped keys)
LAYOUTS: dict[str, str] = {
    "paper": "stereomamba.models.stereomamba:convert_paper",
    "release": "stereomamba.models.stereomamba:convert_release",
    "gwcnet-g": "stereomamba.models.gwcnet:convert_gwcnet_g",
    "gwcnet-gc": "stereomamba.models.gwcnet:convert_gwcnet_gc",
}


def strip_prefixes(state: Mapping[str, torch.Tensor],
                   prefixes: tuple[str, ...] = ("module.", "_orig_mod.")) -> dict[str, torch.Tensor]:
    """Remove DataParallel (``module.``) and torch.compile (``_orig_mod.``) prefixes, in any nesting."""
    out = {}
    for k, v in state.items():
        if not isinstance(k, str):
            raise CheckpointError(f"not a state dict: the key {k!r} ({type(k).__name__}) is not a tensor name")
        stripped = True
        while stripped:
            stripped = False
            for p in prefixes:
                if k.startswith(p):
                    k, stripped = k[len(p):], True
        out[k] = v
    return out


def unwrap_checkpoint(obj: object) -> dict[str, torch.Tensor]:
    """Accept a bare state dict or the usual ``{"model": ...}`` / ``{"state_dict": ...}`` wrappers."""
    if isinstance(obj, Mapping):
        for key in ("model", "state_dict", "model_state_dict", "net"):
            inner = obj.get(key)
            if isinstance(inner, Mapping) and inner and all(isinstance(v, torch.Tensor) for v in inner.values()):
                return dict(inner)
        if obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
            return dict(obj)  # type: ignore[arg-type]
        keys = list(obj)
        tensors = [k for k in keys if isinstance(obj[k], torch.Tensor)]
        others = [f"{k!r} ({type(obj[k]).__name__})" for k in keys if not isinstance(obj[k], torch.Tensor)]
        found = (f"top-level keys {', '.join(map(repr, keys[:8]))}{' ...' if len(keys) > 8 else ''}; "
                 f"{len(tensors)} tensor(s), non-tensor entries: {', '.join(others[:5]) or 'none'}") if keys else "an empty mapping"
        raise CheckpointError("not a state dict: expected a mapping of tensor names to tensors (optionally under "
                              f"'model', 'state_dict', 'model_state_dict' or 'net'); found {found}")
    raise CheckpointError(f"not a state dict: expected a mapping of tensor names to tensors, found a "
                          f"{type(obj).__name__}")


def strict_map(
    official: Mapping[str, torch.Tensor],
    rename: Callable[[str], str | None],
    dropped: Callable[[str], bool] = lambda k: False,
) -> tuple[dict[str, torch.Tensor], list[str]]:
    """Rename every official key with ``rename`` (None = not recognised) unless ``dropped`` says so.

    Returns our state dict and the list of keys deliberately dropped. Unrecognised keys raise.
    """
    ours: dict[str, torch.Tensor] = {}
    dropped_keys: list[str] = []
    unknown: list[str] = []
    for key, value in official.items():
        if dropped(key):
            dropped_keys.append(key)
            continue
        new = rename(key)
        if new is None:
            unknown.append(key)
            continue
        if new in ours:
            raise CheckpointError(f"official keys map twice onto {new!r} (second: {key!r})")
        ours[new] = value
    if unknown:
        raise CheckpointError(f"{len(unknown)} of {len(official)} official key(s) not recognised by this layout: "
                              f"{listed_keys(unknown)}{wrapper_prefix_hint(unknown, rename)}")
    return ours, dropped_keys


def wrapper_prefix_hint(keys: list[str], rename: Callable[[str], str | None] | None = None) -> str:
    """A hint when every key carries one extra leading component (Lightning's ``model.``, a
    wrapper's ``net.``) under which they would be recognised; "" otherwise."""
    first = {k.split(".", 1)[0] for k in keys}
    if len(keys) < 2 or len(first) != 1 or not all("." in k for k in keys):
        return ""
    prefix = next(iter(first)) + "."
    if rename is not None and not any(rename(k[len(prefix):]) is not None for k in keys):
        return ""
    return f"; every key starts with {prefix!r}: a wrapper's prefix? strip it from the keys and convert again"


def _converter(layout: str):  # type: ignore[no-untyped-def]
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; choose one of: {', '.join(LAYOUTS)}")
    module, func = LAYOUTS[layout].split(":")
    return getattr(importlib.import_module(module), func)


@dataclass
class Converted:
    """An official checkpoint as our model: the registry name, the official keys that have no
    counterpart (dead code of the authors'), and the config values the layout implies."""

    model: nn.Module
    name: str
    dropped: list[str]
    layout_settings: dict[str, Any]


def convert_official(state_dict: Mapping[str, torch.Tensor], layout: str, source: str = "",
                     **overrides: Any) -> Converted:
    """Our model for ``layout`` with the official weights loaded strictly, in eval mode;
    ``overrides`` go to its config (over what the layout implies). ``source`` names the file in
    errors."""
    from ..registry import create_model

    where = source or "the official state dict"
    try:
        state = strip_prefixes(unwrap_checkpoint(state_dict))
        name, ours, dropped, *implied = _converter(layout)(state)
    except CheckpointError as e:  # say which file
        raise CheckpointError(f"{where}: {e}") from None
    # a converter may return a 4th element: config values its layout implies (e.g. a quirk
    # switch); the caller's overrides win
    layout_settings = dict(implied[0]) if implied else {}
    model = create_model(name, **{**layout_settings, **overrides})
    load_state_dict_strict(model, ours, source=f"{source} converted as '{layout}'" if source
                           else f"converted official '{layout}' state dict")
    return Converted(model.eval(), name, list(dropped), layout_settings)


def from_official_state_dict(state_dict: Mapping[str, torch.Tensor], layout: str, **overrides) -> nn.Module:  # type: ignore[no-untyped-def]
    """Our model for ``layout`` with the official weights loaded strictly, in eval mode like every
    loader here (``model.train()`` to fine-tune); ``overrides`` go to its config."""
    return convert_official(state_dict, layout, **overrides).model
