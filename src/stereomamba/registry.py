"""Model registry in the style of timm: ``create_model(name, **overrides)`` and ``list_models()``.

Each entry carries its default :class:`~stereomamba.config.ModelConfig` (which holds the
normalisation statistics that belong to the weights) and a builder taking that config.
Models register themselves from :mod:`stereomamba.models` at import time.
"""

from __future__ import annotations

import fnmatch
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch.nn as nn

from .config import ConfigError, ModelConfig, apply_overrides

Builder = Callable[[ModelConfig], nn.Module]


@dataclass(frozen=True)
class ModelEntry:
    name: str
    builder: Builder
    default_config: ModelConfig
    description: str = ""
    # H and W of the input the network itself sees must be multiples of this (the model pads)
    size_multiple: int = 32
    # directory in our format (weights.safetensors + config.json) used by pretrained=True
    pretrained_dir: Path | None = None
    tags: tuple[str, ...] = field(default_factory=tuple)

    @property
    def mean(self) -> tuple[float, float, float]:
        return self.default_config.mean

    @property
    def std(self) -> tuple[float, float, float]:
        return self.default_config.std


_REGISTRY: dict[str, ModelEntry] = {}


def register_model(entry: ModelEntry) -> ModelEntry:
    if entry.name in _REGISTRY:
        raise ValueError(f"model {entry.name!r} is registered twice")
    _REGISTRY[entry.name] = entry
    return entry


def _ensure_loaded() -> None:
    # importing the package registers every model; done lazily to keep `import stereomamba` light
    from . import models  # noqa: F401


def list_models(pattern: str = "*") -> list[str]:
    """Names of registered models matching a glob ``pattern``, sorted."""
    _ensure_loaded()
    return sorted(n for n in _REGISTRY if fnmatch.fnmatch(n, pattern))


def get_entry(name: str) -> ModelEntry:
    _ensure_loaded()
    if name not in _REGISTRY:
        known = ", ".join(sorted(_REGISTRY)) or "none yet"
        raise KeyError(f"unknown model {name!r}; registered models: {known}")
    return _REGISTRY[name]


def model_config(name: str, **overrides: Any) -> ModelConfig:
    """The default config of ``name`` with ``overrides`` applied strictly."""
    return apply_overrides(get_entry(name).default_config, overrides)


def build_from_config(cfg: ModelConfig) -> nn.Module:
    """Build the architecture a config names (used when loading our own checkpoints)."""
    _ensure_loaded()
    for entry in _REGISTRY.values():
        if entry.default_config.architecture == cfg.architecture:
            model = entry.builder(cfg)
            model.config = cfg  # type: ignore[assignment]
            return model
    raise ConfigError(f"no registered builder for architecture {cfg.architecture!r}")


def create_model(name: str, pretrained: bool = False, **overrides: Any) -> nn.Module:
    """Build model ``name``; keyword ``overrides`` change fields of its :class:`ModelConfig`.

    ``pretrained=True`` loads the weights bundled with the package (only entries that have them),
    in eval mode like every loader; ``overrides`` may then change what the weights do not depend on
    (``max_disp``, ``pad_mode``), and one that changes a tensor's shape fails the strict load,
    naming it. Without weights the model is freshly initialised, in train mode.
    """
    entry = get_entry(name)
    if pretrained:
        if entry.pretrained_dir is None:
            raise ValueError(f"model {name!r} has no bundled weights; models with weights: "
                             + ", ".join(n for n, e in sorted(_REGISTRY.items()) if e.pretrained_dir))
        from .checkpoint import WEIGHTS_NAME, load_model

        if not (entry.pretrained_dir / WEIGHTS_NAME).is_file():
            raise FileNotFoundError(f"the bundled weights of {name!r} are missing from {entry.pretrained_dir} "
                                    "(an incomplete install: reinstall stereomamba)")
        return load_model(entry.pretrained_dir, overrides=overrides)
    if entry.pretrained_dir is not None:
        # timm's convention (weights only on request), but this name is known for its weights
        warnings.warn(f"create_model({name!r}) builds randomly initialised weights; "
                      f"create_model({name!r}, pretrained=True) loads the bundled ones", stacklevel=2)
    cfg = model_config(name, **overrides)
    model = entry.builder(cfg)
    model.config = cfg  # type: ignore[assignment]
    return model
