"""AdamW and the learning-rate schedules of the paper's recipes."""

from __future__ import annotations

import torch
import torch.nn as nn

from ..config import ExperimentConfig


def build_optimizer(model: nn.Module, cfg: ExperimentConfig) -> torch.optim.Optimizer:
    o = cfg.optim
    if o.name != "adamw":
        raise ValueError(f"optim.name must be 'adamw', got {o.name!r}")
    params = [p for p in model.parameters() if p.requires_grad]
    if not params:
        raise ValueError(f"model {cfg.model_name or cfg.model.architecture!r} has no trainable parameters")
    return torch.optim.AdamW(params, lr=o.lr, betas=o.betas, weight_decay=o.weight_decay)


def build_scheduler(optimizer: torch.optim.Optimizer, cfg: ExperimentConfig,
                    total_steps: int) -> torch.optim.lr_scheduler.LRScheduler:
    s = cfg.schedule
    if s.name == "onecycle":
        # max lr = optim.lr; everything else PyTorch's defaults, as the paper's recipe says
        return torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=cfg.optim.lr, total_steps=total_steps,
                                                   pct_start=s.pct_start)
    if s.name == "constant":
        return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0)
    raise ValueError(f"schedule.name must be 'onecycle' or 'constant', got {s.name!r}")


def total_steps(cfg: ExperimentConfig, steps_per_epoch: int) -> int:
    s = cfg.schedule
    if s.max_steps < 0 or s.epochs < 0:
        raise ValueError("schedule.max_steps and schedule.epochs must be >= 0")
    n = s.max_steps if s.max_steps > 0 else s.epochs * steps_per_epoch
    if n < 1:
        raise ValueError("the run has no steps: set schedule.epochs or schedule.max_steps > 0")
    return n
