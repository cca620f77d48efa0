"""Loading an experiment config and building its model.

A YAML may name a registry entry with ``model_name``; its ``model:`` section (and ``--set model.*``
overrides) then change fields of that entry's default :class:`ModelConfig`. Without ``model_name`` the
``model:`` section is applied onto the plain :class:`ModelConfig` defaults and the model is built by
architecture. Either way every key is validated strictly and the resolved config (every field
written out) reproduces the same model when loaded again.
"""

from __future__ import annotations

import copy
import sys
from pathlib import Path
from typing import Any

import torch.nn as nn

from ..config import (
    ConfigError,
    ExperimentConfig,
    drop_legacy_sections,
    from_dict,
    parse_override,
    read_yaml_mapping,
    to_dict,
)
from ..registry import build_from_config, get_entry


def _set_dotted(data: dict[str, Any], key: str, value: Any) -> None:
    # only the nesting is built here; from_dict below rejects any unknown key
    node = data
    parts = key.split(".")
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"override {key}: {part} is not a section")
        node = child
    node[parts[-1]] = value


def _deep_merge(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in top.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        elif v is None and isinstance(out.get(k), dict):
            # a section whose every line is commented out keeps what it merges onto (the named
            # model's own config), not the bare dataclass defaults
            continue
        else:
            out[k] = v
    return out


def resolve_experiment(data: dict[str, Any], overrides: list[str] | None = None) -> ExperimentConfig:
    """Resolve a raw config mapping plus ``key=value`` overrides into a full ExperimentConfig."""
    data = drop_legacy_sections(copy.deepcopy(data))  # overrides must not change the caller's mapping
    for key, value in map(parse_override, overrides or []):
        _set_dotted(data, key, value)
    name = data.get("model_name", "")
    if not isinstance(name, str):
        raise ConfigError(f"model_name: expected a string, got {name!r}")
    base = ExperimentConfig()
    if name:
        try:
            entry = get_entry(name)
        except KeyError as e:
            raise ConfigError(f"model_name: {e.args[0]}") from None
        base.model = entry.default_config
    return from_dict(ExperimentConfig, _deep_merge(to_dict(base), data))


def packaged_configs() -> Path:
    """The configs shipped inside the package (the repository's ``configs/`` links to them)."""
    from importlib import resources

    return Path(str(resources.files("stereomamba") / "configs"))


def resolve_config_path(path: str | Path) -> Path:
    """``path`` itself, or, where no such file exists, the packaged config of that name: so the
    documented ``configs/tiny-synthetic.yaml`` (or just ``tiny-synthetic``) works from any folder
    with an installed package, not only in a checkout of the repository."""
    path = Path(path)
    if path.is_file() or path.is_absolute() or path.parent.name not in ("", "configs"):
        return path
    name = path.name if path.suffix in (".yaml", ".yml") else f"{path.name}.yaml"
    packaged = packaged_configs() / name
    if packaged.is_file():
        print(f"note: {path} is not here; using the packaged {packaged}", file=sys.stderr)
        return packaged
    return path


def load_experiment(path: str | Path, overrides: list[str] | None = None) -> ExperimentConfig:
    path = resolve_config_path(path)
    data = read_yaml_mapping(path)  # names the file in its own errors
    try:
        return resolve_experiment(data, overrides)
    except ConfigError as e:
        error = e
    # say whose mistake it is: the file's where it fails alone the same way; both where the file's
    # own error survives the overrides that are fine by themselves; else the command line's
    given = list(overrides or [])
    try:
        resolve_experiment(data)
    except ConfigError as alone:
        if str(alone) == str(error):
            raise ConfigError(f"{path}: {error}") from None
        if not _resolves(data, [o for o in given if _resolves({}, [o])]):
            raise ConfigError(f"{path}: {alone}; --set {' '.join(given)}: {error}") from None
    raise ConfigError(f"--set {' '.join(given)}: {error}") from None


def _resolves(data: dict[str, Any], overrides: list[str]) -> bool:
    """Whether ``data`` with ``overrides`` makes a valid config."""
    try:
        resolve_experiment(data, overrides)
        return True
    except ConfigError:
        return False


def build_model(cfg: ExperimentConfig) -> nn.Module:
    """The network of ``cfg`` with fresh weights (``model.config`` set to ``cfg.model``)."""
    if cfg.model_name:
        entry = get_entry(cfg.model_name)
        model = entry.builder(cfg.model)
        model.config = cfg.model  # type: ignore[assignment]
        return model
    return build_from_config(cfg.model)
