"""Typed configuration that reaches every module.

Every setting lives in a dataclass; YAML files and ``--set a.b=c`` overrides are
applied onto those dataclasses strictly: an unknown key raises :class:`ConfigError`
naming it (the authors' code silently ignored most of its config; ours never does).
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import yaml

T = TypeVar("T")

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# the authors' per-dataset statistics (RGB, images in [0, 1]): ``model.mean: scared`` and
# ``model.std: scared`` name them; like any statistics, they are stored with the weights
NORMALIZATION_STATISTICS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "imagenet": (IMAGENET_MEAN, IMAGENET_STD),
    "sceneflow": (IMAGENET_MEAN, IMAGENET_STD),
    "scared": ((0.5339, 0.3666, 0.4537), (0.2006, 0.1978, 0.2128)),
    "ris2017": ((0.4899, 0.3078, 0.3474), (0.1800, 0.1592, 0.1763)),
    "stereomis": ((0.2516, 0.3255, 0.5639), (0.2002, 0.2060, 0.2205)),
}


class ConfigError(ValueError):
    """A configuration key or value that does not fit the schema."""


@dataclass
class ModelConfig:
    """Architecture hyper-parameters. ``architecture`` selects the builder; the rest are its knobs.

    Fields that an architecture does not use are ignored by it but still validated here, so a
    typo is always caught.
    """

    architecture: str = "stereomamba"
    max_disp: int = 192
    # normalisation statistics belong to the weights (RGB, images in [0, 1])
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD
    # VMamba backbone
    patch_size: int = 4
    depths: tuple[int, ...] = (2, 2, 9, 2)
    dims: tuple[int, ...] = (96, 192, 384, 768)
    d_state: int = 16
    ssm_ratio: float = 2.0
    mlp_ratio: float = 4.0
    drop_path_rate: float = 0.1
    # feature fusion: "mff" (paper), "mff-release" (2026 code), "proj" (ablation without MFF)
    fusion: str = "mff"
    fusion_channels: int = 384
    # "mff-release": width of each upsampled branch, and whether f[1] and f[2] share ONE
    # transposed conv (authors' layout B) or have their own (their earlier layout B0)
    fusion_branch_channels: int = 128
    fusion_shared_upsample: bool = True
    # BatchNorm after the fusion conv and the cross-branch conv (2026 code); applied per view
    feature_batchnorm: bool = False
    # cross-attention branch (Mamba-2 style)
    cross_attention: bool = True
    cross_d_model: int = 128
    cross_d_state: int = 64
    cross_headdim: int = 16
    cross_expand: int = 2
    cross_d_conv: int = 4
    cross_chunk_size: int = 256
    # > 0: cross-branch tokens from a Conv(3 -> cross_d_model, k=p, s=p) of the image (paper);
    # 0: the fused features themselves are the tokens (2026 code; cross_d_model == fusion_channels)
    cross_patch_size: int = 4
    # reproduces the released code's bug: the right view skips the causal conv1d + SiLU
    right_view_skips_conv: bool = False
    # cost volume / aggregation
    num_groups: int = 48
    concat_channels: int = 0
    agg_channels: int = 32
    num_hourglasses: int = 3
    # how the model pads inputs to its size multiple: "replicate" or "zeros"
    pad_mode: str = "replicate"
    # "sgbm" baseline (OpenCV StereoSGBM; set these to ../shared/data/SOURCES.md's values to reproduce
    # its figures). P1/P2 of 0 mean the usual 8*3*bs^2 / 32*3*bs^2; numDisparities = max_disp (x16).
    sgbm_mode: str = "sgbm_3way"  # "sgbm", "sgbm_3way", "hh" or "hh4"
    sgbm_block_size: int = 5
    sgbm_min_disparity: int = 0
    sgbm_p1: int = 0
    sgbm_p2: int = 0
    sgbm_uniqueness_ratio: int = 10
    sgbm_speckle_window_size: int = 100
    sgbm_speckle_range: int = 2
    sgbm_disp12_max_diff: int = 1
    sgbm_pre_filter_cap: int = 63
    # "none": holes stay 0 (counted as errors); "background": each hole takes the smaller (farther)
    # of its nearest valid neighbours, along rows then columns (KITTI devkit style; the model
    # "sgbm-filled")
    sgbm_fill: str = "none"
    # match the 3-channel colour images (as OpenCV's samples do) instead of their grayscale
    sgbm_color: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.mean, str) or isinstance(self.std, str):  # ModelConfig(mean="scared", std="scared")
            self.mean, self.std = resolve_statistics(self.mean, self.std)
        # values that would otherwise fail deep inside a builder (ZeroDivisionError, empty layers)
        positive = ("max_disp", "patch_size", "d_state", "fusion_channels", "cross_d_model", "cross_d_state",
                    "cross_headdim", "cross_expand", "cross_d_conv", "cross_chunk_size", "num_groups",
                    "agg_channels", "sgbm_block_size")
        bad = [f"{name}={getattr(self, name)}" for name in positive if getattr(self, name) < 1]
        bad += [f"std={tuple(self.std)}"] if any(v <= 0 for v in self.std) else []
        bad += [f"dims={tuple(self.dims)}"] if any(v < 1 for v in self.dims) else []
        bad += [f"depths={tuple(self.depths)}"] if any(v < 0 for v in self.depths) else []
        bad += [f"{name}={getattr(self, name)}" for name in ("ssm_ratio", "mlp_ratio") if getattr(self, name) <= 0]
        if not 0 <= self.drop_path_rate < 1:
            bad.append(f"drop_path_rate={self.drop_path_rate}")
        if bad:
            raise ConfigError(f"model config: {', '.join(bad)} out of range (sizes >= 1, depths >= 0, "
                              "std > 0, ratios > 0, 0 <= drop_path_rate < 1)")
        self._check_sgbm()

    def _check_sgbm(self) -> None:
        """OpenCV's StereoSGBM crashes the process (or asks for exabytes) on some values: refuse them."""
        bad = []
        if not (1 <= self.sgbm_block_size <= 255 and self.sgbm_block_size % 2):
            bad.append(f"sgbm_block_size={self.sgbm_block_size} (an odd number from 1 to 255)")
        if self.sgbm_min_disparity < 0:
            # also no meaning here: a disparity <= 0 is this package's "no match"
            bad.append(f"sgbm_min_disparity={self.sgbm_min_disparity} (>= 0)")
        for name in ("sgbm_p1", "sgbm_p2", "sgbm_uniqueness_ratio", "sgbm_speckle_window_size", "sgbm_speckle_range",
                     "sgbm_pre_filter_cap"):
            if getattr(self, name) < 0:
                bad.append(f"{name}={getattr(self, name)} (>= 0)")
        if self.sgbm_p1 and self.sgbm_p2 and self.sgbm_p2 <= self.sgbm_p1:
            bad.append(f"sgbm_p2={self.sgbm_p2} (greater than sgbm_p1={self.sgbm_p1}, as OpenCV requires)")
        if bad:
            raise ConfigError(f"model config: {', '.join(bad)}")


@dataclass
class DataConfig:
    dataset: str = "synthetic"
    root: str = ""
    train_split: str = "train"
    val_split: str = "val"
    crop_size: tuple[int, int] = (256, 512)
    batch_size: int = 2
    val_batch_size: int = 1
    num_workers: int = 0
    color_augment: bool = True
    asymmetric_augment: bool = True
    # procedural data: how many pairs make an epoch / the validation set
    synthetic_train_size: int = 2000
    synthetic_val_size: int = 16
    synthetic_max_disp: float = 96.0
    val_size: tuple[int, int] = (256, 512)
    # the validation pairs stay the same whatever train.seed is, so runs stay comparable
    synthetic_val_seed: int = 1000003
    val_max_pairs: int = 0  # > 0 validates on only the first N pairs (long real-data val sets)
    # layout options for build_dataset, both splits (e.g. {disparity_scale: 256} for PNG ground truth)
    dataset_options: dict[str, Any] = field(default_factory=dict)
    # more training data, mixed in (validation stays on `dataset`): one mapping per dataset with
    # keys dataset, root, split (default train_split; null for a folder layout without split
    # sub-folders), options (layout options) and repeat (how many times it is listed per epoch,
    # to weight a small set up); see engine.data.MIX_KEYS
    mix: tuple[dict[str, Any], ...] = ()


@dataclass
class OptimConfig:
    name: str = "adamw"
    lr: float = 2e-4
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 1e-4
    grad_clip: float = 0.0


@dataclass
class ScheduleConfig:
    name: str = "onecycle"  # "onecycle" or "constant"
    epochs: int = 40
    max_steps: int = 0  # > 0 overrides epochs
    pct_start: float = 0.3


@dataclass
class LossConfig:
    weights: tuple[float, ...] = (0.5, 0.5, 0.7, 1.0)


@dataclass
class TrainConfig:
    seed: int = 0
    amp: str = "none"  # "none", "bf16" or "fp16" (CUDA autocast; bf16 also on CPU)
    log_every: int = 10
    val_every: int = 500
    save_every: int = 500
    deterministic: bool = True
    on_nonfinite: str = "stop"  # "stop" or "skip"
    init_weights: str = ""  # our checkpoint dir or converted official weights, loaded strictly; "default": bundled
    init_weights_sha256: str = ""  # recorded by a new run (with init_weights made absolute); a replay must match
    device: str = "auto"  # "auto" (CUDA when present), "cpu", "cuda"
    time_budget_s: float = 0.0  # > 0: stop cleanly (checkpoint saved) after this much wall time
    stop_after_steps: int = 0  # > 0: stop (checkpoint saved) after this many steps in this invocation
    keep_checkpoints: int = 0  # > 0: keep only the newest N step checkpoints (latest/best are kept)
    freeze_bn: bool = False  # BatchNorm in eval mode while training (per-sample independent)
    sync_bn: bool = False  # convert BatchNorm to SyncBatchNorm under DDP (CUDA only)
    val_at_start: bool = True  # validate before the first step (the learning curve's origin)
    val_images: int = 1  # validation PNGs written per validation
    progress: bool = True  # tqdm progress bar on rank 0


@dataclass
class ExperimentConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    # registry entry whose default ModelConfig the YAML's `model:` section overrides ("" = use
    # `model:` as a complete config; see stereomamba.engine.experiment)
    model_name: str = ""


# ---------------------------------------------------------------------------------------------
# conversion between dataclasses and plain data


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain nested dict (tuples become lists) suitable for YAML / JSON."""

    def plain(v: Any) -> Any:
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):  # a copy: callers edit the result (apply_overrides), never the config
            return {k: plain(x) for k, x in v.items()}
        return v

    return plain(cfg)


def _coerce(value: Any, annotation: Any, where: str) -> Any:
    """Check/convert ``value`` to the field's annotated type, failing with the key's path."""
    origin = typing.get_origin(annotation)
    if dataclasses.is_dataclass(annotation):
        if value is None:  # a section whose every line is commented out: its defaults
            value = {}
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {type(value).__name__}")
        return from_dict(annotation, value, prefix=where + ".")
    if origin in (typing.Union, types.UnionType):
        errors = []
        for arg in typing.get_args(annotation):
            if arg is type(None) and value is None:
                return None
            try:
                return _coerce(value, arg, where)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(f"{where}: {value!r} fits none of {annotation}")
    if origin is dict:
        if value is None:
            return {}
        if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
            raise ConfigError(f"{where}: expected a mapping of names to values, got {value!r}")
        return dict(value)
    if origin is tuple:
        args = typing.get_args(annotation)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, a, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if annotation is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected true/false, got {value!r}")
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if annotation is float:
        if isinstance(value, str):
            # YAML 1.1 reads "1e-3" (no dot) as a string; accept any float literal
            try:
                number = float(value)
            except ValueError:
                raise ConfigError(f"{where}: expected a number, got {value!r}") from None
        elif isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        else:
            number = float(value)
        if not math.isfinite(number):
            raise ConfigError(f"{where}: expected a finite number, got {value!r}")
        return number
    if annotation is str:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: expected a string, got {value!r} (YAML reads yes/no/on/off/true/false "
                              "as booleans: quote the value)")
        if isinstance(value, (int, float)):  # `--set data.root=2024`: YAML made a number of a name
            return str(value)
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def from_dict(cls: type[T], data: dict[str, Any], prefix: str = "") -> T:
    """Build dataclass ``cls`` from ``data``; unknown keys raise, naming the full dotted key."""
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix or 'config'}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(
            f"unknown config key(s): {', '.join(prefix + k for k in unknown)} "
            f"(valid under '{prefix.rstrip('.') or '<root>'}': {', '.join(sorted(names))})"
        )
    if cls is ModelConfig and any(isinstance(data.get(k), str) for k in ("mean", "std")):
        data = dict(data)
        data["mean"], data["std"] = resolve_statistics(data.get("mean", IMAGENET_MEAN), data.get("std", IMAGENET_STD),
                                                       prefix)
    kwargs = {k: _coerce(v, hints[k], prefix + k) for k, v in data.items()}
    return cls(**kwargs)


def resolve_statistics(mean: Any, std: Any, prefix: str = "model.") -> tuple[Any, Any]:
    """``mean`` / ``std`` with names of :data:`NORMALIZATION_STATISTICS` (``"scared"``) replaced
    by their numbers. A name on one side needs the same statistics on the other: a mean of one
    dataset with the std of another normalises for neither."""
    named = {k: v for k, v in (("mean", mean), ("std", std)) if isinstance(v, str)}
    if not named:
        return mean, std
    keys = {k: v.strip().lower() for k, v in named.items()}
    for k, name in keys.items():
        if name not in NORMALIZATION_STATISTICS:
            raise ConfigError(f"{prefix}{k}: {named[k]!r} names no statistics; named ones: "
                              f"{', '.join(NORMALIZATION_STATISTICS)} (or give three numbers)")
    if len(set(keys.values())) > 1:
        raise ConfigError(f"{prefix}mean names {named['mean']!r} but {prefix}std names {named['std']!r}: "
                          "the two statistics belong to one dataset")
    name = next(iter(keys.values()))
    want_mean, want_std = NORMALIZATION_STATISTICS[name]
    for k, value, want in (("mean", mean, want_mean), ("std", std, want_std)):
        if k not in named and not _same_numbers(value, want):
            given = next(iter(named))
            raise ConfigError(f"{prefix}{given} names {name!r} but {prefix}{k} is {list(value)}, not {name!r}'s "
                              f"{list(want)}: give {prefix}{k}: {name} too (the two statistics belong to one dataset)")
    return want_mean, want_std


def _same_numbers(value: Any, want: tuple[float, ...]) -> bool:
    try:
        return len(value) == len(want) and all(math.isclose(float(a), b, rel_tol=0, abs_tol=1e-12)
                                                for a, b in zip(value, want))
    except (TypeError, ValueError):
        return False


def replace(cfg: T, **changes: Any) -> T:
    """``dataclasses.replace`` with the same strict validation as YAML loading."""
    merged = to_dict(cfg)
    merged.update(changes)
    return from_dict(type(cfg), merged)


# ---------------------------------------------------------------------------------------------
# YAML and dotted overrides


def yaml_error_text(error: BaseException) -> str:
    """PyYAML's error as one line: the problem and its file line (PyYAML's own text spans
    several lines with a caret drawing, which a one-line CLI error cannot carry)."""
    problem = getattr(error, "problem", None)
    if not problem:  # a ReaderError (e.g. a control character) says why in its own words
        first = str(error).strip().splitlines()[:1]
        return first[0] if first else type(error).__name__
    mark = getattr(error, "problem_mark", None)
    where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    context = getattr(error, "context", None)
    return f"{problem}{where}" + (f", {context}" if context else "")


def parse_override(text: str) -> tuple[str, Any]:
    """``"model.max_disp=96"`` -> ``("model.max_disp", 96)``; the value is parsed as YAML."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} is not of the form key=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key:
        raise ConfigError(f"override {text!r} has an empty key")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as e:
        raise ConfigError(f"override {text!r}: value is not valid YAML ({yaml_error_text(e)})") from None
    return key, value


def apply_overrides(cfg: T, overrides: list[str] | dict[str, Any]) -> T:
    """Apply dotted overrides (``["model.max_disp=96", ...]`` or a dict) strictly."""
    items = overrides.items() if isinstance(overrides, dict) else map(parse_override, overrides)
    data = to_dict(cfg)
    for key, value in items:
        node = data
        parts = key.split(".")
        free_form = False  # inside a dict-typed field (data.dataset_options): any key may be set
        cls: Any = type(cfg)
        for i, part in enumerate(parts[:-1]):
            if part not in node or not isinstance(node[part], dict):
                raise ConfigError(f"unknown config key: {'.'.join(parts[: i + 1])} (in override {key})")
            node = node[part]
            hint = typing.get_type_hints(cls).get(part) if dataclasses.is_dataclass(cls) else None
            free_form = free_form or typing.get_origin(hint) is dict
            cls = hint
        if parts[-1] not in node and not free_form:
            raise ConfigError(
                f"unknown config key: {key} (valid here: {', '.join(sorted(node))})"
            )
        node[parts[-1]] = value
    return from_dict(type(cfg), data)


def read_yaml_mapping(path: str | Path) -> dict[str, Any]:
    """The top-level mapping of a YAML file, with a clear error for a missing file, bad YAML or a non-mapping."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8-sig")) or {}
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a YAML text file (not UTF-8)") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML ({yaml_error_text(e)})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    return data


# Configs written before 0.1.0's release carried an ``eval:`` section that no code read; files
# holding its untouched defaults (every run folder's config.yaml of that time) still load.
_LEGACY_EVAL_DEFAULTS = {"protocol": "disparity", "max_disp": 192.0, "min_gt_fraction": 0.1}


def drop_legacy_sections(data: dict[str, Any]) -> dict[str, Any]:
    """``data`` without the retired ``eval:`` section; one that sets anything is refused, since
    its values never had an effect (evaluation options are ``stereomamba evaluate``'s flags)."""
    if "eval" not in data:
        return data
    section = data["eval"] or {}
    if not isinstance(section, dict) or any(_LEGACY_EVAL_DEFAULTS.get(k, object()) != v for k, v in section.items()):
        raise ConfigError("eval: this section never reached any code and is gone; evaluation options are "
                          "`stereomamba evaluate`'s flags (--protocol, --gt-max-disp, --min-gt-fraction). "
                          "Delete the section")
    return {k: v for k, v in data.items() if k != "eval"}


def load_yaml(path: str | Path, cls: type[T] = ExperimentConfig) -> T:  # type: ignore[assignment]
    path = Path(path)
    data = read_yaml_mapping(path)
    try:
        if cls is ExperimentConfig:
            data = drop_legacy_sections(data)
        return from_dict(cls, data)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


def save_yaml(cfg: Any, path: str | Path) -> None:
    Path(path).write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
