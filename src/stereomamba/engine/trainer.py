"""The training loop: AdamW + OneCycle, weighted multi-output smooth-L1, DDP, exact resume.

Run layout (rank 0 writes everything)::

    RUN/config.yaml          resolved ExperimentConfig (every field)
    RUN/version.json         package version, git commit, torch, world size (+ one entry per resume)
    RUN/metrics.jsonl        one JSON object per log / validation step
    RUN/tensorboard/         events, when tensorboard is installed
    RUN/val/step_XXXXXX_<i>.png
    RUN/checkpoints/step_XXXXXX/{weights.safetensors, config.json, state.pt}
    RUN/checkpoints/latest, RUN/checkpoints/best   (text files naming a step folder)
"""

from __future__ import annotations

import dataclasses
import math
import os
import random
import signal
import sys
import time
import warnings
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn as nn
from tqdm.auto import tqdm

from ..checkpoint import read_config, read_weights
from ..config import ConfigError, ExperimentConfig, load_yaml, save_yaml, to_dict
from . import distributed as dist_utils
from .data import EpochOrder, TrainView, build_datasets, make_loader
from .experiment import build_model, load_experiment
from .optim import build_optimizer, build_scheduler, total_steps
from .records import MetricsLog, write_version
from .state import capture_rng, load_state, prune, read_pointer, restore_rng, save_checkpoint, step_dir_name
from .state import write_pointer as _write_pointer
from .visualize import write_validation_png

# settings that only shape one invocation; a resumed run may change them without breaking exactness
SESSION_KEYS = frozenset({"train.time_budget_s", "train.stop_after_steps", "train.progress", "data.num_workers",
                          "train.keep_checkpoints", "train.device"})


def _stored_config(cfg: ExperimentConfig) -> ExperimentConfig:
    """What RUN/config.yaml keeps: ``stop_after_steps`` counts the steps of one invocation, so a
    plain --resume (or a replay of the file) must not stop again after as many steps."""
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, stop_after_steps=0))


class RunExistsError(ValueError):
    """A new run was pointed at a directory that already holds something."""


class NonFiniteLossError(RuntimeError):
    """The loss became NaN or infinite and ``train.on_nonfinite`` is ``stop``."""


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_differences(a: ExperimentConfig, b: ExperimentConfig) -> list[str]:
    fa, fb = _flatten(to_dict(a)), _flatten(to_dict(b))
    # over both configs' keys: a key only one has (a new data.dataset_options entry) is a difference
    return sorted(k for k in fa.keys() | fb.keys() if fa.get(k, _MISSING) != fb.get(k, _MISSING))


_MISSING = object()


def _unwrap(model: nn.Module) -> nn.Module:
    return model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _set_deterministic(enabled: bool) -> None:
    if enabled:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        # warn_only: a few CUDA kernels (e.g. 3D-conv backward) have no deterministic variant
        torch.use_deterministic_algorithms(True, warn_only=True)
        torch.backends.cudnn.benchmark = False
        torch.backends.cudnn.deterministic = True


def _check_amp(amp: str, device: torch.device) -> None:
    if amp not in ("none", "bf16", "fp16"):
        raise ValueError(f"train.amp must be 'none', 'bf16' or 'fp16', got {amp!r}")
    if amp == "fp16" and device.type != "cuda":
        raise ValueError("train.amp=fp16 needs CUDA; use bf16 on CPU")
    if amp == "bf16" and device.type == "cpu":
        # the recipes' GPU precision: on a CPU it checks bf16 paths, but each step is several times slower
        warnings.warn("train.amp=bf16 on the CPU: each step runs several times slower than float32 here (the "
                      "recipes' bf16 is for GPUs); --set train.amp=none to train in float32", stacklevel=2)
    if amp == "bf16" and device.type == "cuda" and not torch.cuda.is_bf16_supported(including_emulation=False):
        # pre-Ampere GPUs emulate bf16 slowly: fp16 with the grad scaler is their mixed precision
        raise ValueError(f"train.amp=bf16: {torch.cuda.get_device_name(device)} has no native bfloat16; "
                         "use --set train.amp=fp16 (with a grad scaler) or none")


def _check_choices(cfg: ExperimentConfig) -> None:
    from ..inference.predictor import MIN_NETWORK_SIDE

    for name in ("crop_size", "val_size"):
        size = getattr(cfg.data, name)
        if min(size) < MIN_NETWORK_SIDE:
            raise ValueError(f"data.{name}={list(size)}: the network needs at least {MIN_NETWORK_SIDE} px a side")
    t = cfg.train
    if t.on_nonfinite not in ("stop", "skip"):
        raise ValueError(f"train.on_nonfinite must be 'stop' or 'skip', got {t.on_nonfinite!r}")
    for name in ("log_every", "val_every", "save_every"):
        if getattr(t, name) < 0:
            raise ValueError(f"train.{name} must be >= 0 (0 = only at the end), got {getattr(t, name)}")
    if cfg.optim.grad_clip < 0:
        raise ValueError(f"optim.grad_clip must be >= 0 (0 = off), got {cfg.optim.grad_clip}")
    # values that would otherwise be silently read as "off" or crash deep inside a step
    from ..data.synthetic import MAX_SEED

    if not 0 <= t.seed < MAX_SEED:
        raise ValueError(f"train.seed must be in 0..{MAX_SEED - 1}, got {t.seed}")
    if cfg.data.val_batch_size < 1:
        raise ValueError(f"data.val_batch_size must be >= 1, got {cfg.data.val_batch_size}")
    for name, meaning in (("keep_checkpoints", "keep all"), ("time_budget_s", "no limit"),
                          ("stop_after_steps", "no limit"), ("val_images", "none")):
        if getattr(t, name) < 0:
            raise ValueError(f"train.{name} must be >= 0 (0 = {meaning}), got {getattr(t, name)}")


def init_weights_folder(directory: str) -> Path:
    """The folder ``train.init_weights`` names: ``default`` (the bundled weights), a folder in our
    format, or a run's ``checkpoints/best`` / ``latest`` pointer, as an absolute path."""
    from .state import resolve_model_dir

    if directory == "default":
        from ..models.pretrained import DEFAULT_WEIGHTS_DIR

        return DEFAULT_WEIGHTS_DIR
    folder = resolve_model_dir(directory)  # also a run's checkpoints/best or latest
    if not folder.is_dir():
        raise FileNotFoundError(f"train.init_weights: {folder} is not a folder; expected our format "
                                "(weights.safetensors + config.json, e.g. from `stereomamba convert`), a run's "
                                "checkpoints/best or latest, or 'default' for the bundled weights")
    return folder.resolve()


def pin_init_weights(cfg: ExperimentConfig) -> ExperimentConfig:
    """``cfg`` with ``train.init_weights`` as the absolute folder it names now and
    ``train.init_weights_sha256`` as its weights' hash: what a new run records, so that a replay of
    its config starts from these weights or refuses (a ``latest`` pointer moves on, files change).
    A hash already given must match."""
    if not cfg.train.init_weights:
        return cfg
    folder = init_weights_folder(cfg.train.init_weights)
    digest = _sha256(folder / "weights.safetensors")
    wanted = cfg.train.init_weights_sha256
    if wanted and wanted != digest:
        raise ValueError(f"train.init_weights: {folder}/weights.safetensors has sha256 {digest[:16]}..., but the "
                         f"config asks for {wanted[:16]}...: these are not the weights the run was started from "
                         "(set train.init_weights_sha256='' to start from them anyway)")
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, init_weights=str(folder),
                                                              init_weights_sha256=digest))


def pin_data_roots(cfg: ExperimentConfig) -> ExperimentConfig:
    """``cfg`` with ``data.root`` and the ``data.mix`` roots as absolute paths: what a new run
    records, so that ``stereomamba train RUN/config.yaml`` repeats it from any folder."""
    d = cfg.data

    def absolute(root: Any) -> Any:
        return str(Path(root).expanduser().resolve()) if isinstance(root, (str, Path)) and str(root) else root

    mix = tuple(dict(entry, root=absolute(entry["root"])) if isinstance(entry, dict) and "root" in entry else entry
                for entry in d.mix)
    return dataclasses.replace(cfg, data=dataclasses.replace(d, root=absolute(d.root), mix=mix))


def _sha256(path: Path) -> str:
    import hashlib

    if not path.is_file():
        raise FileNotFoundError(f"train.init_weights: {path} is missing")
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def load_init_weights(model: nn.Module, directory: str) -> None:
    """Strictly load weights from a folder in our format (a checkpoint, or `stereomamba convert` output)."""
    folder = init_weights_folder(directory)
    saved_cfg, _ = read_config(folder)
    own_cfg = model.config  # type: ignore[attr-defined]
    if saved_cfg.architecture != own_cfg.architecture:
        raise ValueError(f"train.init_weights: {folder} holds a {saved_cfg.architecture!r} model but the "
                         f"config trains {own_cfg.architecture!r}")
    from ..checkpoint import CheckpointError, load_state_dict_strict

    saved, own = asdict(saved_cfg), asdict(own_cfg)
    changed = {k: (saved[k], own[k]) for k in own if k in saved and saved[k] != own[k]}
    try:
        load_state_dict_strict(model, read_weights(folder / "weights.safetensors"), source=str(folder))
    except CheckpointError as e:
        # the settings that differ say why before the list of tensors does
        hint = "" if not changed else (
            f"the weights were saved with {', '.join(f'{k}={a!r}' for k, (a, _) in changed.items())}, the config "
            "builds another model; give the weights' model (e.g. --set model_name=stereomamba-tiny for the bundled "
            "default weights). ")
        raise CheckpointError(f"train.init_weights: {hint}{e}") from None
    # same tensors, but other settings (normalisation, range, padding...) change what they mean:
    # the run keeps its own config, so say which of the weights' settings it replaces
    if changed:
        warnings.warn(f"train.init_weights: {folder} was saved with other model settings; the run uses its "
                      "own: " + ", ".join(f"{k} {a!r} -> {b!r}" for k, (a, b) in changed.items()), stacklevel=2)


class Trainer:
    """One training run in ``run_dir``; build with :meth:`new` or :meth:`resume`, then call :meth:`fit`."""

    def __init__(self, cfg: ExperimentConfig, run_dir: Path, resume_from: Path | None = None) -> None:
        _check_choices(cfg)
        # a new run records the init weights it starts from (resolved folder and hash)
        self.cfg = pin_data_roots(pin_init_weights(cfg)) if resume_from is None else cfg
        self.run_dir = Path(run_dir)
        self.checkpoints = self.run_dir / "checkpoints"
        self.ctx = dist_utils.setup(cfg.train.device)
        self._existed = self.run_dir.exists()
        self._fresh = resume_from is None
        prepared = False
        try:
            if resume_from is None:
                self._on_main(self._create_run_dir)
            prepared = True
            self._build(resume_from)
            # only once the checkpoint has loaded (a failed resume changes nothing), and not for a
            # run that has already finished (fit has nothing to do: no session to record)
            if resume_from is not None and self.step < self.total_steps:
                self._on_main(lambda: self._write_session_files(resume_from))
        except BaseException:
            if prepared:
                self._forget_failed_run()
            dist_utils.teardown(self.ctx)
            raise

    def _forget_failed_run(self) -> None:
        """A new run that failed before its first checkpoint leaves its folder as it found it (empty
        or absent): otherwise the corrected rerun meets "already exists" with nothing to resume."""
        if self._fresh and self.ctx.is_main and read_pointer(self.checkpoints, "latest") is None:
            self._clear_run_dir(remove_folder=not self._existed)

    def _clear_run_dir(self, remove_folder: bool) -> None:
        import shutil

        if remove_folder:
            shutil.rmtree(self.run_dir, ignore_errors=True)
            return
        for child in self.run_dir.iterdir():
            if child.is_dir() and not child.is_symlink():
                shutil.rmtree(child, ignore_errors=True)
            else:
                child.unlink(missing_ok=True)

    # -- construction -------------------------------------------------------------------------------------

    @classmethod
    def new(cls, cfg: ExperimentConfig, run_dir: str | Path) -> Trainer:
        return cls(cfg, Path(run_dir))

    @classmethod
    def resume(cls, run_dir: str | Path, overrides: list[str] | None = None,
               config_path: str | Path | None = None) -> Trainer:
        """Continue ``run_dir`` from its ``latest`` checkpoint with its stored config.

        ``overrides`` and a given ``config_path`` may only change :data:`SESSION_KEYS`; anything else
        would make the continuation differ from an uninterrupted run, so it is refused.
        """
        run_dir = Path(run_dir)
        stored_path = run_dir / "config.yaml"
        if not stored_path.is_file():
            raise FileNotFoundError(f"--resume {run_dir}: no config.yaml; not a run directory")
        latest = read_pointer(run_dir / "checkpoints", "latest")
        if latest is None:
            raise FileNotFoundError(f"--resume {run_dir}: no checkpoints/latest; nothing to resume from")
        stored = load_yaml(stored_path, ExperimentConfig)
        wanted = load_experiment(config_path, overrides) if config_path else None
        if wanted is None:
            from ..config import apply_overrides

            wanted = apply_overrides(stored, overrides or [])
        # the init weights only shaped step 0, which the checkpoint replaces: the stored record of
        # what the run started from stays (a config naming them by a relative path or pointer is fine)
        wanted = dataclasses.replace(wanted, train=dataclasses.replace(
            wanted.train, init_weights=stored.train.init_weights, init_weights_sha256=stored.train.init_weights_sha256))
        compared = stored
        if config_path:  # roots compared as absolute paths (runs record them so; older ones resolved from here)
            wanted, compared = pin_data_roots(wanted), pin_data_roots(stored)
        changed = [k for k in config_differences(compared, wanted) if k not in SESSION_KEYS]
        if changed:
            raise ConfigError(f"--resume {run_dir}: the config differs from the stored run in "
                              f"{', '.join(changed)}; only {', '.join(sorted(SESSION_KEYS))} may change "
                              "when resuming (start a new run, e.g. with train.init_weights, otherwise)")
        return cls(wanted, run_dir, resume_from=latest)

    def _create_run_dir(self) -> None:
        if self.run_dir.exists() and not self.run_dir.is_dir():
            raise RunExistsError(f"run directory {self.run_dir} is a file; choose another --out")
        if self.run_dir.exists() and any(self.run_dir.iterdir()):
            raise RunExistsError(
                f"run directory {self.run_dir} already exists and is not empty; choose another "
                f"--out, or continue it with --resume {self.run_dir}")
        (self.run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
        (self.run_dir / "val").mkdir(exist_ok=True)
        save_yaml(_stored_config(self.cfg), self.run_dir / "config.yaml")
        write_version(self.run_dir, self.ctx.world_size)

    def _write_session_files(self, resume_from: Path) -> None:
        save_yaml(_stored_config(self.cfg), self.run_dir / "config.yaml")  # only session keys can differ
        write_version(self.run_dir, self.ctx.world_size, resumed_from=resume_from.name)

    def _on_main(self, action: Callable[[], None]) -> None:
        """Run ``action`` on rank 0; every rank raises the same error if it failed, so that none is
        left waiting."""
        error: tuple[str, str] | None = None
        if self.ctx.is_main:
            try:
                action()
            except RunExistsError as e:
                error = ("exists", str(e))
            except OSError as e:
                error = ("os", f"cannot write the run directory {self.run_dir}: {e}")
        error = dist_utils.broadcast_object(self.ctx, error)
        if error:
            raise RunExistsError(error[1]) if error[0] == "exists" else RuntimeError(error[1])

    def _build(self, resume_from: Path | None) -> None:
        cfg, ctx = self.cfg, self.ctx
        _set_deterministic(cfg.train.deterministic)
        _check_amp(cfg.train.amp, ctx.device)
        _seed_everything(cfg.train.seed)  # same initial weights on every rank
        model = build_model(cfg)
        if cfg.train.init_weights and resume_from is None:
            load_init_weights(model, cfg.train.init_weights)
        if cfg.train.sync_bn and not ctx.distributed:
            warnings.warn("train.sync_bn has no effect in a single process (one process's BatchNorm already sees "
                          "the whole batch); it applies under torchrun", stacklevel=2)
        if cfg.train.sync_bn and ctx.distributed:
            if ctx.device.type != "cuda":
                raise ValueError("train.sync_bn needs CUDA (PyTorch's SyncBatchNorm has no CPU kernel); on CPU "
                                 "use train.freeze_bn for per-sample independent BatchNorm")
            model = nn.SyncBatchNorm.convert_sync_batchnorm(model)
        self.raw_model = model.to(ctx.device)
        self.optimizer = build_optimizer(self.raw_model, cfg)
        self.model: nn.Module = self.raw_model
        if ctx.distributed:
            ids = [ctx.local_rank] if ctx.device.type == "cuda" else None
            self.model = nn.parallel.DistributedDataParallel(self.raw_model, device_ids=ids)

        train_set, val_set = build_datasets(cfg)
        self.train_view = TrainView(train_set, cfg, seed=cfg.train.seed, augment=True)
        self.val_view = TrainView(val_set, cfg, seed=cfg.train.seed, augment=False)
        self.order = EpochOrder(len(self.train_view), cfg.data.batch_size, ctx.world_size, cfg.train.seed)
        self.total_steps = total_steps(cfg, self.order.steps_per_epoch)
        self.scheduler = build_scheduler(self.optimizer, cfg, self.total_steps)
        self.scaler = torch.amp.GradScaler("cuda", enabled=cfg.train.amp == "fp16")
        self.step = 0
        self.best_val_epe = math.inf
        self.last_saved_step = -1
        # each rank its own stream for in-model randomness (drop-path); rank 0 keeps the seed's stream
        _seed_everything(cfg.train.seed + 7919 * ctx.rank)
        if resume_from is not None:
            self._load(resume_from)
        # a run resumed after it finished opens no log (fit has nothing to add, not even an events file)
        self.log = MetricsLog(self.run_dir, tensorboard=ctx.is_main) if ctx.is_main and self.step < self.total_steps else None
        if self.log is not None and resume_from is not None:
            self.log.truncate_after(self.step)  # records past the checkpoint came from the lost steps

    def _load(self, folder: Path) -> None:
        from ..checkpoint import load_state_dict_strict

        state = load_state(folder)
        load_state_dict_strict(self.raw_model, read_weights(folder / "weights.safetensors"), source=str(folder))
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.scaler.load_state_dict(state["scaler"])
        self.step = int(state["step"])
        self.best_val_epe = float(state["best_val_epe"])
        self.last_saved_step = self.step
        rng = state["rng"]
        if len(rng) == self.ctx.world_size:
            restore_rng(rng[self.ctx.rank])
        elif self.ctx.is_main:
            tqdm.write(f"note: {folder} was written by {len(rng)} processes, this run has "
                       f"{self.ctx.world_size}; RNG streams are re-seeded (weights and data order continue)", file=sys.stderr)

    # -- one step -----------------------------------------------------------------------------------------

    def _autocast(self):  # type: ignore[no-untyped-def]
        amp = self.cfg.train.amp
        if amp == "none":
            return nullcontext()
        dtype = torch.bfloat16 if amp == "bf16" else torch.float16
        return torch.autocast(self.ctx.device.type, dtype=dtype)

    def _set_train_mode(self) -> None:
        self.model.train()
        if self.cfg.train.freeze_bn:
            for m in self.model.modules():
                if isinstance(m, nn.modules.batchnorm._BatchNorm):
                    m.eval()

    def train_step(self, batch: dict[str, Any]) -> float | None:
        """One optimiser step; returns the local loss, or None when a non-finite loss was skipped."""
        from ..models.loss import disparity_loss

        dev = self.ctx.device
        left, right = batch["left"].to(dev, non_blocking=True), batch["right"].to(dev, non_blocking=True)
        gt = batch["disparity"].to(dev, non_blocking=True)
        self._set_train_mode()
        with self._autocast():
            preds = self.model(left, right)
        if isinstance(preds, torch.Tensor):
            preds = [preds]
        loss = disparity_loss([p.float() for p in preds], gt, self.cfg.model.max_disp, list(self.cfg.loss.weights))
        nonfinite = dist_utils.any_rank(self.ctx, not bool(torch.isfinite(loss.detach())))
        if nonfinite:
            if self.cfg.train.on_nonfinite == "stop":
                raise NonFiniteLossError(
                    f"non-finite loss ({loss.item()}) at step {self.step + 1}; the last good checkpoint is "
                    f"{self.checkpoints / 'latest'}. Lower optim.lr, set optim.grad_clip, or set "
                    "train.on_nonfinite=skip")
            self.optimizer.zero_grad(set_to_none=True)
            self.scheduler.step()  # the schedule keeps its length: a skipped step is still a step
            return None
        self.scaler.scale(loss).backward()
        if self.cfg.optim.grad_clip > 0:
            self.scaler.unscale_(self.optimizer)
            nn.utils.clip_grad_norm_(self.raw_model.parameters(), self.cfg.optim.grad_clip)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.scheduler.step()
        self.optimizer.zero_grad(set_to_none=True)
        return float(loss.detach())

    # -- validation ---------------------------------------------------------------------------------------

    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        """Mean per-image EPE and bad-3 (% of valid pixels off by > 3 px) over the validation set.

        Valid pixels have ``0 < gt < model.max_disp``. Ranks split the set and sum their results.
        """
        model = _unwrap(self.model)
        # every rank scores its share with the model rank 0 saves (its BatchNorm statistics)
        dist_utils.broadcast_buffers(self.ctx, model)
        model.eval()
        n = len(self.val_view)
        if self.cfg.data.val_max_pairs > 0:
            n = min(n, self.cfg.data.val_max_pairs)
        mine = list(range(self.ctx.rank, n, self.ctx.world_size))
        epe_sum = bad_sum = images = 0.0
        bs = self.cfg.data.val_batch_size  # >= 1, checked with the config
        for start in range(0, len(mine), bs):
            items = [self.val_view[i] for i in mine[start:start + bs]]
            pred = self._predict_validation_batch(model, items)
            for j, it in enumerate(items):
                gt = it["disparity"]
                mask = (gt > 0) & (gt < self.cfg.model.max_disp)
                if not mask.any():
                    continue
                err = (pred[j] - gt).abs()[mask]
                epe_sum += float(err.mean())
                bad_sum += float((err > 3).float().mean()) * 100
                images += 1
                k = mine[start + j]
                # pairs 0 .. val_images-1 of the whole set, each drawn by the rank that validated it
                # (one file per pair), so DDP writes the same images as one process
                if k < self.cfg.train.val_images:
                    write_validation_png(self.run_dir / "val" / f"{step_dir_name(self.step)}_{k}.png",
                                         it["raw_left"], pred[j], gt)
        epe_sum, bad_sum, images = dist_utils.all_sum(self.ctx, [epe_sum, bad_sum, images])
        if images == 0:
            raise RuntimeError("validation set has no pixel with valid ground truth below model.max_disp")
        return {"val_epe": epe_sum / images, "val_bad3": bad_sum / images}

    def _predict_validation_batch(self, model: nn.Module, items: list[dict[str, Any]]) -> list[torch.Tensor]:
        """Predictions for ``items``, batched by image size (Middlebury, ETH3D and users' folders mix sizes)."""
        preds: list[torch.Tensor] = []
        start = 0
        while start < len(items):
            end = start + 1
            size = items[start]["left"].shape
            while end < len(items) and items[end]["left"].shape == size:
                end += 1
            left = torch.stack([it["left"] for it in items[start:end]]).to(self.ctx.device)
            right = torch.stack([it["right"] for it in items[start:end]]).to(self.ctx.device)
            with self._autocast():
                preds.extend(model(left, right).float().cpu())
            start = end
        return preds

    # -- checkpoints --------------------------------------------------------------------------------------

    def save(self, mark_best: bool = False) -> None:
        """Checkpoint the current step (collective: every rank must call it)."""
        rngs = dist_utils.gather_objects(self.ctx, capture_rng())
        if self.ctx.is_main:
            state = {
                "step": self.step,
                "epoch": self.step // self.order.steps_per_epoch,
                "best_val_epe": self.best_val_epe,
                "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(),
                "scaler": self.scaler.state_dict(),
                "rng": rngs,
                "world_size": self.ctx.world_size,
            }
            extra = {"step": self.step, "experiment": to_dict(self.cfg)}
            if self.last_saved_step != self.step:
                folder = save_checkpoint(self.checkpoints, self.step, self.raw_model, state, extra)
            else:
                folder = self.checkpoints / step_dir_name(self.step)
            _write_pointer(self.checkpoints, "latest", folder.name)
            if mark_best:
                _write_pointer(self.checkpoints, "best", folder.name)
            prune(self.checkpoints, self.cfg.train.keep_checkpoints)
        self.last_saved_step = self.step
        dist_utils.barrier(self.ctx)

    # -- the loop -----------------------------------------------------------------------------------------

    def _validate_and_record(self, record: dict[str, Any], counts_for_best: bool = True) -> bool:
        metrics = self.validate()
        record.update(metrics)
        # the untrained model has no checkpoint, so it never holds `best`
        improved = counts_for_best and metrics["val_epe"] < self.best_val_epe
        if improved:
            self.best_val_epe = metrics["val_epe"]
        return improved

    def _due(self, every: int) -> bool:
        return every > 0 and self.step % every == 0

    def fit(self) -> dict[str, Any]:
        """Train until the schedule ends or a budget stops it; returns a short summary."""
        from stereomamba.runtime import retain_freed_memory

        retain_freed_memory()  # each step would otherwise re-fault its activations (see stereomamba.runtime)
        t, ctx = self.cfg.train, self.ctx
        started = time.monotonic()
        if self.step >= self.total_steps:  # a resumed run that had already finished
            if ctx.is_main:
                tqdm.write(f"{self.run_dir}: already finished at step {self.step} of {self.total_steps}; nothing to do",
                           file=sys.stderr)
            dist_utils.teardown(ctx)
            return self._summary("already finished", started)
        start_step = self.step
        stop_requested = {"flag": False}
        previous_handlers: dict[int, Any] = {}

        def on_interrupt(signum: int, frame: Any) -> None:
            # Ctrl-C stops like SIGTERM, after the current step with a checkpoint; a second one aborts
            if stop_requested["flag"]:
                raise KeyboardInterrupt
            stop_requested["flag"] = True
            if ctx.is_main:
                tqdm.write("stopping after this step with a checkpoint (Ctrl-C again to abort)", file=sys.stderr)

        # every rank listens (torchrun forwards SIGTERM to all); the flag is agreed on via any_rank
        for signum, handler in ((getattr(signal, "SIGTERM", None), lambda *_: stop_requested.update(flag=True)),
                                (signal.SIGINT, on_interrupt)):
            if signum is None:
                continue
            try:
                previous_handlers[signum] = signal.signal(signum, handler)
            except ValueError:  # not the main thread: no handlers of ours
                break
        bar = tqdm(total=self.total_steps, initial=self.step, disable=not (ctx.is_main and t.progress),
                   dynamic_ncols=True, desc="train")
        last_val: float | None = None
        reason, failed = "finished", False
        try:
            if self.step == 0 and t.val_at_start:
                record = self._record(None)
                self._validate_and_record(record, counts_for_best=False)
                last_val = record["val_epe"]
                if self.log is not None:
                    self.log.write(record)
            window_loss, window_n, window_steps, window_t = 0.0, 0, 0, time.monotonic()
            window_skipped = 0
            while self.step < self.total_steps:
                epoch, within = divmod(self.step, self.order.steps_per_epoch)
                batches = self.order.local_batches(epoch, ctx.rank, start_step=within)
                loader = make_loader(self.train_view, batches, epoch, self.cfg.data.num_workers,
                                     pin_memory=ctx.device.type == "cuda")
                for batch in loader:
                    loss = self.train_step(batch)
                    self.step += 1
                    window_steps += 1
                    bar.update(1)
                    if loss is not None:
                        window_loss += loss
                        window_n += 1
                    else:  # on_nonfinite=skip; every rank skipped it (the decision is collective)
                        window_skipped += 1
                    done = self.step >= self.total_steps
                    over_budget = t.time_budget_s > 0 and time.monotonic() - started >= t.time_budget_s
                    enough = t.stop_after_steps > 0 and self.step - start_step >= t.stop_after_steps
                    stop = dist_utils.any_rank(ctx, stop_requested["flag"] or over_budget or enough)
                    record: dict[str, Any] = {}
                    validating = self._due(t.val_every) or done or stop
                    # a validation step closes the logging window too, so every record carries the
                    # same fields (loss = mean over its window, it_s, skipped_steps)
                    if self._due(t.log_every) or validating:
                        total, count = dist_utils.all_sum(ctx, [window_loss, float(window_n)])
                        now = time.monotonic()
                        record = self._record(total / count if count else None)
                        record["it_s"] = window_steps / (now - window_t) if now > window_t else None
                        record["skipped_steps"] = window_skipped
                        if window_skipped and ctx.is_main:
                            tqdm.write(f"warning: {window_skipped} of the last {window_steps} step(s) had a "
                                       f"non-finite loss and were skipped (train.on_nonfinite=skip; step {self.step})",
                                       file=sys.stderr)
                        window_loss, window_n, window_steps, window_skipped = 0.0, 0, 0, 0
                    improved = False
                    # a stopped run validates too, so its last metrics describe its last weights;
                    # that extra validation comes after the checkpoint (torchrun kills a process
                    # 30 s after SIGTERM) and stays out of `best`, which an uninterrupted run
                    # would not have seen either, so a resumed run selects its best the same way
                    if validating:
                        scheduled = self._due(t.val_every) or done
                        if not scheduled:
                            self.save(mark_best=False)
                        improved = self._validate_and_record(record, counts_for_best=scheduled)
                        last_val = record["val_epe"]
                    if record and self.log is not None:
                        self.log.write(record)
                        bar.set_postfix(loss=f"{record['loss']:.3f}" if record.get("loss") is not None else "-",
                                        epe=f"{last_val:.3f}" if last_val is not None else "-",
                                        lr=f"{record['lr']:.2e}")
                    if self._due(t.save_every) or done or stop or improved:
                        self.save(mark_best=improved)
                    if record:  # the next window's rate counts training steps only, not this validation/save
                        window_t = time.monotonic()
                    if stop and not done:
                        reason = "stopped (budget or signal)"
                        return self._summary(reason, started)
                    if done:
                        break
            return self._summary(reason, started)
        except BaseException:
            failed = True
            raise
        finally:
            bar.close()
            if self.log is not None:
                self.log.close()
            for signum, previous in previous_handlers.items():
                signal.signal(signum, previous)
            dist_utils.teardown(ctx)
            if failed:
                self._forget_failed_run()  # failed before its first checkpoint: nothing to resume

    def _record(self, loss: float | None) -> dict[str, Any]:
        return {"step": self.step, "epoch": self.step // self.order.steps_per_epoch, "loss": loss,
                "lr": self.scheduler.get_last_lr()[0]}

    def _summary(self, reason: str, started: float) -> dict[str, Any]:
        return {"run_dir": str(self.run_dir), "step": self.step, "total_steps": self.total_steps,
                "best_val_epe": self.best_val_epe, "wall_s": time.monotonic() - started, "reason": reason}


def train(cfg: ExperimentConfig, run_dir: str | Path) -> dict[str, Any]:
    """Start a new run in ``run_dir`` (which must not exist or be empty) and train it."""
    return Trainer.new(cfg, run_dir).fit()
