"""stereomamba.data: readers/writers, datasets by layout name, procedural pairs, augmentation.

``build_dataset(name, root, split=None, transform=None, **options)`` returns a torch Dataset of
sample dicts ``{left, right: float 3×H×W in [0, 1]; disparity: float H×W (0 invalid); valid:
bool H×W; name: str; calib (where known)}``. :data:`DATASETS` lists the layout names.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from torch.utils.data import ConcatDataset, Dataset

from . import io, transforms
from .datasets import LayoutError, PairEntry, StereoDataset, check_entries, folder_layout, load_entry
from .synthetic import SyntheticStereo, make_pair

Layout = Callable[..., list[PairEntry]]
_LAYOUTS: dict[str, Layout] = {"folder": folder_layout}


def register_layout(name: str, layout: Layout) -> None:
    _LAYOUTS[name] = layout


def _load_layouts() -> None:
    from . import layouts  # noqa: F401  (registers the named dataset layouts)


def dataset_names() -> list[str]:
    _load_layouts()
    return sorted([*_LAYOUTS, "synthetic", "auto"])


def build_dataset(name: str, root: str | Path | None = None, split: str | None = None,
                  transform: Callable[[dict], dict] | None = None, **options: Any) -> Dataset:
    """The dataset ``name`` (see :func:`dataset_names`) found under ``root``.

    ``auto`` recognises the layout from the root's content (:func:`~stereomamba.data.layouts.detect_layout`).
    ``synthetic`` needs no root; its options are those of :class:`SyntheticStereo` (``height``,
    ``width``, ``length``, ``seed``, ``max_disp``, ...). Other layouts raise :class:`LayoutError`
    naming what they expected where when ``root`` does not match.
    """
    _load_layouts()
    if name == "synthetic":
        if root is not None and str(root) != "":
            raise ValueError(f"dataset 'synthetic' is generated, it reads no folder: drop --root {root} (or name "
                             "the layout of the pairs there, e.g. --dataset folder)")
        _check_options(SyntheticStereo.__init__, options, "synthetic", exclude={"self", "transform"})
        try:
            return SyntheticStereo(transform=transform, **options)
        except TypeError as e:  # a value of the wrong type, e.g. length=abc
            raise ValueError(f"dataset 'synthetic': bad option value ({e})") from None
    if name not in _LAYOUTS and name != "auto":
        raise ValueError(f"unknown dataset {name!r}; known: {', '.join(dataset_names())}")
    if root is None or str(root) == "":
        raise ValueError(f"dataset {name!r} needs a root folder (--root DIR)")
    root = Path(root)
    if not root.is_dir():
        raise LayoutError(f"dataset {name!r}: root {root} is not a folder")
    if name == "auto":
        from .layouts import detect_layout, gt_folder_beside

        name = detect_layout(root, split)
        if name == "middlebury" and ("gt_root" in options or gt_folder_beside(root / split if split else root)):
            name = "eth3d"  # the same scene folders; ETH3D's ground truth lives in a tree of its own
        label = f"{name} (recognised by 'auto')"
    else:
        label = name
    _check_options(_LAYOUTS[name], options, name)
    entries = _LAYOUTS[name](root, split, **options)
    description = f"{label} at {root}" + (f" ({split})" if split else "")
    check_entries(entries, description)
    return StereoDataset(entries, transform=transform, description=description)


def _option_names(function: Callable[..., Any], exclude: set[str]) -> set[str] | None:
    """The keyword options ``function`` takes (None: it takes any, a user's ``**kwargs`` layout)."""
    params = inspect.signature(function).parameters.values()
    names = {p.name for p in params if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)} - exclude
    forwarded = getattr(function, "forwards_options_to", None)  # e.g. stereomis -> the folder layout
    if forwarded is not None:
        more = _option_names(forwarded, exclude)
        return None if more is None else names | more
    swallows = [p.name for p in params if p.kind == p.VAR_KEYWORD]
    return None if swallows and swallows[0] != "_" else names


def _check_options(function: Callable[..., Any], options: dict[str, Any], name: str,
                   exclude: set[str] | None = None) -> None:
    """An option the layout does not know is a typo (``nonoc=true``), never silently dropped."""
    known = _option_names(function, exclude if exclude is not None else {"root", "split"})
    unknown = sorted(set(options) - known) if known is not None else []
    if unknown:
        raise ValueError(f"dataset {name!r} has no option {', '.join(unknown)}; its options are "
                         f"{', '.join(sorted(known)) or 'none'}")  # type: ignore[arg-type]


def concat_datasets(datasets: Sequence[Dataset]) -> ConcatDataset:
    """Concatenate datasets for mixed training (samples keep their own format and names)."""
    if not datasets:
        raise ValueError("concat_datasets: no datasets given")
    return ConcatDataset(list(datasets))


__all__ = [
    "LayoutError",
    "PairEntry",
    "StereoDataset",
    "SyntheticStereo",
    "build_dataset",
    "concat_datasets",
    "dataset_names",
    "io",
    "load_entry",
    "make_pair",
    "register_layout",
    "transforms",
]
