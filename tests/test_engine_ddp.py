"""DistributedDataParallel: 2 CPU processes (gloo, started by torchrun) match one process.

What makes the comparison exact: the global batch of every step is the same samples with the same
augmentation (the order and the jitter depend only on seed, epoch and index); the procedural pairs
have ground truth below max_disp everywhere, so each rank's mean loss over its half weighs the pixels
exactly like the single process's mean; BatchNorm is frozen (``train.freeze_bn``) because
unsynchronised BatchNorm normalises each rank's half on its own statistics (SyncBatchNorm has no CPU
kernel); the tiny model has no drop-path. What remains is float summation order in the gradient
all-reduce (which Adam can amplify
for near-zero gradients up to the learning rate), hence a bound of 1 % of the weights' movement.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from stereomamba.checkpoint import read_weights
from stereomamba.engine import build_model, resolve_experiment, train
from stereomamba.engine.records import read_metrics

CONFIG = {
    "model_name": "stereomamba-tiny",
    "data": {"crop_size": [64, 96], "batch_size": 2, "synthetic_train_size": 8, "synthetic_val_size": 2,
             "synthetic_max_disp": 24.0, "val_size": [64, 96]},
    "optim": {"lr": 1e-3},
    "schedule": {"max_steps": 3},
    "train": {"freeze_bn": True, "log_every": 1, "val_every": 3, "save_every": 3, "val_at_start": False,
              "progress": False},
}


def _train_on_two_processes(config: dict, tmp_path: Path) -> Path:
    """``stereomamba train`` under torchrun with 2 CPU processes; the run folder."""
    cfg_path = tmp_path / "ddp.yaml"
    cfg_path.write_text(yaml.safe_dump(config))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    for key in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(key, None)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "stereomamba", "train", str(cfg_path), "--out", str(tmp_path / "ddp")]
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return tmp_path / "ddp"


def test_two_processes_equal_one_process_with_the_same_global_batch(tmp_path: Path) -> None:
    _train_on_two_processes(CONFIG, tmp_path)

    train(resolve_experiment(CONFIG), tmp_path / "single")
    a = read_weights(tmp_path / "ddp" / "checkpoints" / "step_000003" / "weights.safetensors")
    b = read_weights(tmp_path / "single" / "checkpoints" / "step_000003" / "weights.safetensors")
    assert a.keys() == b.keys()
    torch.manual_seed(resolve_experiment(CONFIG).train.seed)
    init = build_model(resolve_experiment(CONFIG)).state_dict()
    worst = max(float((a[k].double() - b[k].double()).abs().max()) for k in a)
    moved = max(float((b[k].double() - init[k].double()).abs().max()) for k in a)
    # Adam turns float-order noise in near-zero gradients into updates of up to lr, so the bound is
    # relative to how far training moved the weights (a wrong batch split moves them as far as training)
    assert moved > 1e-4, "training did not move the weights; the comparison would be empty"
    print(f"DDP vs single: worst {worst:.3g}, moved {moved:.3g}")
    assert worst < 1e-2 * moved, f"DDP weights differ from the single process by {worst} (training moved {moved})"
    ddp_log, single_log = read_metrics(tmp_path / "ddp"), read_metrics(tmp_path / "single")
    assert [r["loss"] for r in ddp_log] == [approx(r["loss"]) for r in single_log]
    assert ddp_log[-1]["val_epe"] == approx(single_log[-1]["val_epe"])
    version = yaml.safe_load((tmp_path / "ddp" / "version.json").read_text())
    assert version["world_size"] == 2


def approx(value: float):  # type: ignore[no-untyped-def]
    return pytest.approx(value, rel=1e-5, abs=1e-6)


def test_ddp_validation_scores_the_checkpoint_rank_0_saves(tmp_path: Path) -> None:
    # without freeze_bn each rank's BatchNorm statistics follow its own half of the batch; the
    # recorded validation must still be that of the saved model, not a mix of the two ranks'
    config = {**CONFIG, "schedule": {"max_steps": 2},
              "train": {**CONFIG["train"], "freeze_bn": False, "val_every": 2, "save_every": 2}}
    _train_on_two_processes(config, tmp_path)
    from stereomamba.engine import Trainer

    saved = tmp_path / "ddp" / "checkpoints" / "step_000002"
    alone = Trainer.new(resolve_experiment(config, [f"train.init_weights={saved}"]), tmp_path / "alone")
    recorded = read_metrics(tmp_path / "ddp")[-1]["val_epe"]
    assert recorded == pytest.approx(alone.validate()["val_epe"], rel=2e-6)
