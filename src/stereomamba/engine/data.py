"""Training data in a form that makes runs exactly reproducible.

Two decisions carry the guarantees of the engine:

* The order of samples is a function of ``(seed, epoch)`` only, and the global batch of step ``s`` is
  the ``s``-th slice of that order. Resuming at step ``s`` therefore needs no saved iterator, and under
  DDP rank ``r`` takes the ``r``-th part of the same global batch a single process would take.
* Every random augmentation of a sample draws from a generator seeded by ``(seed, epoch, index)``,
  so it does not depend on the worker, the rank or what ran before it.
"""

from __future__ import annotations

import os
import signal
import warnings
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from torch.utils.data import ConcatDataset, DataLoader, Dataset, Sampler

from ..config import ExperimentConfig
from ..data.transforms import jitter_views, random_crop


class EpochOrder:
    """The shuffled sample order of each epoch, and how a global batch is split over ranks."""

    def __init__(self, num_samples: int, global_batch: int, world_size: int, seed: int) -> None:
        if global_batch < 1:
            raise ValueError(f"data.batch_size must be >= 1, got {global_batch}")
        if global_batch % world_size:
            raise ValueError(f"data.batch_size {global_batch} (the global batch) is not divisible by the "
                             f"{world_size} processes")
        if num_samples < global_batch:
            raise ValueError(f"the training set has {num_samples} samples, fewer than one global batch "
                             f"(data.batch_size {global_batch})")
        self.num_samples = num_samples
        self.global_batch = global_batch
        self.local_batch = global_batch // world_size
        self.world_size = world_size
        self.seed = seed

    @property
    def steps_per_epoch(self) -> int:
        # incomplete last batches are dropped: every step sees a full global batch
        return self.num_samples // self.global_batch

    def permutation(self, epoch: int) -> np.ndarray:
        return np.random.default_rng([self.seed, epoch]).permutation(self.num_samples)

    def local_batches(self, epoch: int, rank: int, start_step: int = 0) -> list[list[int]]:
        """Sample indices of this rank for each step of ``epoch`` from ``start_step`` on."""
        order = self.permutation(epoch)
        out = []
        for k in range(start_step, self.steps_per_epoch):
            glob = order[k * self.global_batch:(k + 1) * self.global_batch]
            out.append(glob[rank * self.local_batch:(rank + 1) * self.local_batch].tolist())
        return out


class _FixedBatches(Sampler[list[tuple[int, int]]]):
    def __init__(self, batches: list[list[int]], epoch: int) -> None:
        self.batches = batches
        self.epoch = epoch

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        for b in self.batches:
            yield [(i, self.epoch) for i in b]

    def __len__(self) -> int:
        return len(self.batches)


class TrainView(Dataset):
    """Crops, augments and normalises samples of a stereo dataset, reproducibly per (epoch, index)."""

    def __init__(self, dataset: Dataset, cfg: ExperimentConfig, seed: int, augment: bool = True) -> None:
        self.dataset = dataset
        self.crop_size = tuple(cfg.data.crop_size)
        self.color_augment = cfg.data.color_augment and augment
        self.asymmetric = cfg.data.asymmetric_augment
        self.crop = augment
        self.mean = torch.tensor(cfg.model.mean, dtype=torch.float32).view(3, 1, 1)
        self.std = torch.tensor(cfg.model.std, dtype=torch.float32).view(3, 1, 1)
        self.seed = seed

    def __len__(self) -> int:
        return len(self.dataset)  # type: ignore[arg-type]

    def __getitem__(self, key: tuple[int, int] | int) -> dict[str, Any]:
        index, epoch = key if isinstance(key, tuple) else (key, 0)
        sample = self.dataset[index]
        if "disparity" not in sample:
            raise ValueError(f"training sample {sample.get('name', index)!r} has no ground-truth disparity "
                             "(training needs it for every pair)")
        key = (self.seed, epoch, index)
        if self.crop:
            sample = random_crop(sample, self.crop_size, np.random.default_rng(key), pad=False)  # type: ignore[arg-type]
        shown = sample
        if self.color_augment:
            sample = jitter_views(sample, key, asymmetric=self.asymmetric)
        left = torch.as_tensor(sample["left"], dtype=torch.float32)
        right = torch.as_tensor(sample["right"], dtype=torch.float32)
        disparity = torch.as_tensor(sample["disparity"], dtype=torch.float32)
        valid = torch.as_tensor(sample["valid"], dtype=torch.bool)
        return {
            "left": (left - self.mean) / self.std,
            "right": (right - self.mean) / self.std,
            # invalid pixels become 0, which the loss and the metrics ignore
            "disparity": torch.where(valid, disparity, torch.zeros_like(disparity)),
            "raw_left": torch.as_tensor(shown["left"], dtype=torch.float32),  # cropped, not jittered
            "name": str(sample.get("name", index)),
        }


def _ignore_stop_signals(_worker_id: int) -> None:
    """A DataLoader worker leaves the stop signals to the training process. torchrun (and a
    shell's Ctrl-C, or ``kill -- -PGID``) signal the whole process group: a worker in it would die
    of SIGTERM, and the loader would raise before the trainer could stop with a checkpoint, or
    run the trainer's inherited Ctrl-C handler once more. So the worker leaves the group, and
    keeps SIGTERM's default otherwise: multiprocessing ends leftover workers with it at exit (a
    worker that ignored it would hang the exit after an error), and torch's own handling of its
    workers (they exit when the trainer dies) is unchanged."""
    try:
        os.setpgid(0, 0)
    except OSError:  # not permitted here (e.g. a session leader): stay, and at least ignore Ctrl-C
        pass
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def make_loader(view: TrainView, batches: list[list[int]], epoch: int, num_workers: int,
                pin_memory: bool = False) -> DataLoader:
    # a private generator: creating the loader must not consume the global RNG (exact resume)
    return DataLoader(view, batch_sampler=_FixedBatches(batches, epoch), num_workers=num_workers,
                      pin_memory=pin_memory, generator=torch.Generator().manual_seed(view.seed),
                      worker_init_fn=_ignore_stop_signals if num_workers > 0 else None)


def build_datasets(cfg: ExperimentConfig) -> tuple[Dataset, Dataset]:
    """(train, validation) datasets of the configured kind, in the ``stereomamba.data`` dict format."""
    d = cfg.data
    train: Dataset
    if d.dataset == "synthetic":
        train, val = _synthetic_sets(cfg)
    else:
        from ..data import build_dataset, dataset_names

        if d.dataset not in dataset_names():  # the name first: a typo is not a missing folder
            raise ValueError(f"unknown dataset {d.dataset!r}; known: {', '.join(dataset_names())}")
        if not d.root:
            raise ValueError(f"data.root is empty; dataset {d.dataset!r} needs the folder that holds it")
        train = build_dataset(d.dataset, d.root, split=d.train_split, **d.dataset_options)
        val = build_dataset(d.dataset, d.root, split=d.val_split, **d.dataset_options)
    mixed = [_mixed_in(spec, i, cfg) for i, spec in enumerate(d.mix)]
    _check_synthetic_sets([("the training set", train)] + [(f"data.mix[{i}]", parts[0]) for i, parts in enumerate(mixed)]
                          + [("the validation set", val)], cfg.model.max_disp)
    if mixed:
        train = ConcatDataset([train] + [part for parts in mixed for part in parts])
    return train, val


# what data.dataset_options may not set for data.dataset=synthetic: other config keys say these
_SYNTHETIC_FROM_CONFIG = {"height": "data.crop_size", "width": "data.crop_size", "length": "data.synthetic_train_size",
                          "seed": "train.seed", "max_disp": "data.synthetic_max_disp"}


def _synthetic_sets(cfg: ExperimentConfig) -> tuple[Dataset, Dataset]:
    """data.dataset=synthetic: the training and validation sets, with data.dataset_options
    (distribution, min_disp, photometric, layers) applied to both."""
    from ..data import build_dataset

    d = cfg.data
    taken = sorted(set(d.dataset_options) & set(_SYNTHETIC_FROM_CONFIG))
    if taken:
        raise ValueError(f"data.dataset_options: {', '.join(taken)} of the synthetic set come from "
                         f"{', '.join(sorted({_SYNTHETIC_FROM_CONFIG[k] for k in taken}))}; set those instead")
    options = dict(d.dataset_options)
    train = build_dataset("synthetic", height=d.crop_size[0], width=d.crop_size[1], length=d.synthetic_train_size,
                          seed=cfg.train.seed, max_disp=d.synthetic_max_disp, **options)
    val = build_dataset("synthetic", height=d.val_size[0], width=d.val_size[1], length=d.synthetic_val_size,
                        seed=d.synthetic_val_seed, max_disp=d.synthetic_max_disp, **options)
    return train, val


def _check_synthetic_sets(named: list[tuple[str, Dataset]], model_max_disp: float) -> None:
    """The synthetic sets of a run should fit the model's range (the loss leaves out ground truth
    at or above model.max_disp: one warning naming them) and must have seeds of their own: two
    sets with one seed draw the same scenes (sample i is a function of (seed, i); size, range and
    distribution only reshape them), so a mixed-in set would repeat the training set, or the
    validation set would be trained on."""
    from ..data.synthetic import SyntheticStereo

    seen: dict[int, str] = {}
    too_far: list[str] = []
    for where, part in named:
        if not isinstance(part, SyntheticStereo):
            continue
        if part.max_disp >= model_max_disp:  # the loss keeps 0 < gt < max_disp
            too_far.append(f"{where} (up to {part.max_disp:g} px)")
        first = seen.setdefault(part.seed, where)
        if first != where:
            raise ValueError(f"{first} and {where} are synthetic sets with the same seed {part.seed}: they would "
                             "show the same scenes; give one of them another seed (options: {seed: N} in a "
                             "data.mix entry, train.seed or data.synthetic_val_seed)")
    if too_far:
        warnings.warn(f"synthetic disparities of {', '.join(too_far)} reach model.max_disp {model_max_disp:g}, and "
                      "the loss leaves out what lies there and beyond; lower data.synthetic_max_disp (or a data.mix entry's "
                      "max_disp) or raise model.max_disp", stacklevel=3)


MIX_KEYS = {"dataset", "root", "split", "options", "repeat"}


def _mixed_in(spec: dict[str, Any], index: int, cfg: ExperimentConfig) -> list[Dataset]:
    """One ``data.mix`` entry: its training dataset, listed ``repeat`` times."""
    from ..data import build_dataset

    d = cfg.data
    where = f"data.mix[{index}]"
    unknown = sorted(set(spec) - MIX_KEYS)
    if unknown or "dataset" not in spec:
        raise ValueError(f"{where}: expected keys {', '.join(sorted(MIX_KEYS))} (dataset required), got "
                         f"{', '.join(sorted(spec)) or 'none'}")
    repeat = spec.get("repeat", 1)
    if not isinstance(repeat, int) or isinstance(repeat, bool) or repeat < 1:
        raise ValueError(f"{where}.repeat must be an integer >= 1, got {repeat!r}")
    options = spec.get("options") or {}
    if not isinstance(options, dict):
        raise ValueError(f"{where}.options must be a mapping of layout options, got {options!r}")
    name = str(spec["dataset"])
    if name == "synthetic":  # through build_dataset too, for its option checks
        options = {"height": d.crop_size[0], "width": d.crop_size[1], "max_disp": d.synthetic_max_disp,
                   "length": d.synthetic_train_size, "seed": cfg.train.seed} | options
        dataset: Dataset = build_dataset("synthetic", **options)
    else:
        if not spec.get("root"):
            raise ValueError(f"{where}: dataset {name!r} needs a root")
        dataset = build_dataset(name, spec["root"], split=spec.get("split", d.train_split), **options)
    return [dataset] * repeat
