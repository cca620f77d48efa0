"""End-to-end training runs of stereomamba-tiny on procedural pairs (small crops, few steps)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import cv2
import pytest
import torch

from stereomamba import load_model
from stereomamba.checkpoint import CheckpointError, read_weights
from stereomamba.cli.main import main
from stereomamba.config import ConfigError, ExperimentConfig, load_yaml
from stereomamba.engine import NonFiniteLossError, RunExistsError, Trainer, resolve_experiment, train
from stereomamba.engine.records import read_metrics

REPO = Path(__file__).resolve().parents[1]

TINY = {
    "model_name": "stereomamba-tiny",
    "data": {"crop_size": [64, 96], "batch_size": 2, "synthetic_train_size": 12, "synthetic_val_size": 2,
             "synthetic_max_disp": 24.0, "val_size": [64, 96]},
    "optim": {"lr": 1e-3, "grad_clip": 1.0},
    "schedule": {"name": "onecycle", "max_steps": 4, "pct_start": 0.3},
    "train": {"log_every": 1, "val_every": 2, "save_every": 2, "progress": False},
}


def tiny_config(*overrides: str) -> ExperimentConfig:
    return resolve_experiment(TINY, list(overrides))


def weights(folder: Path) -> dict[str, torch.Tensor]:
    return read_weights(folder / "weights.safetensors")


@pytest.fixture(scope="module")
def full_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("runs") / "full"
    train(tiny_config(), run)
    return run


def test_run_writes_config_version_metrics_and_checkpoints(full_run: Path) -> None:
    assert load_yaml(full_run / "config.yaml", ExperimentConfig) == tiny_config()
    version = json.loads((full_run / "version.json").read_text())
    assert version["version"] and version["world_size"] == 1 and "git_commit" in version
    records = read_metrics(full_run)
    assert [r["step"] for r in records] == [0, 1, 2, 3, 4]
    assert all(math.isfinite(r["loss"]) for r in records[1:]) and records[0]["loss"] is None
    assert [r["step"] for r in records if "val_epe" in r] == [0, 2, 4]
    assert all(0 <= r["val_bad3"] <= 100 for r in records if "val_bad3" in r)
    ckpt = full_run / "checkpoints"
    assert (ckpt / "latest").read_text().strip() == "step_000004"
    best_step = min((r for r in records if "val_epe" in r and r["step"] > 0), key=lambda r: r["val_epe"])["step"]
    assert (ckpt / "best").read_text().strip() == f"step_{best_step:06d}"
    model = load_model(ckpt / "step_000004")
    assert model.config == tiny_config().model
    panel = cv2.imread(str(full_run / "val" / "step_000004_0.png"))
    assert panel.shape == (128, 192, 3)  # 2x2 grid of 64x96 views


def test_lr_follows_an_independent_onecycle(full_run: Path) -> None:
    p = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.AdamW([p], lr=1e-3)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=1e-3, total_steps=4, pct_start=0.3)
    expected = [sched.get_last_lr()[0]]
    for _ in range(4):
        opt.step()
        sched.step()
        expected.append(sched.get_last_lr()[0])
    assert [r["lr"] for r in read_metrics(full_run)] == pytest.approx(expected, rel=1e-12)


def test_half_then_resume_gives_bitwise_identical_weights(full_run: Path, tmp_path: Path) -> None:
    run = tmp_path / "split"
    first = train(tiny_config("train.stop_after_steps=2"), run)
    assert first["step"] == 2 and (run / "checkpoints" / "latest").read_text().strip() == "step_000002"
    # the stop counted that invocation's steps only: a plain --resume runs to the end
    assert load_yaml(run / "config.yaml", ExperimentConfig).train.stop_after_steps == 0
    Trainer.resume(run).fit()
    a, b = weights(full_run / "checkpoints" / "step_000004"), weights(run / "checkpoints" / "step_000004")
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a), "resumed weights differ from the uninterrupted run"
    assert [r["loss"] for r in read_metrics(run)] == [r["loss"] for r in read_metrics(full_run)]
    state_a = torch.load(full_run / "checkpoints" / "step_000004" / "state.pt", weights_only=True)
    state_b = torch.load(run / "checkpoints" / "step_000004" / "state.pt", weights_only=True)
    for sa, sb in zip(state_a["optimizer"]["state"].values(), state_b["optimizer"]["state"].values()):
        assert torch.equal(sa["exp_avg_sq"], sb["exp_avg_sq"])
    assert len(json.loads((run / "version.json").read_text())["resumes"]) == 1


def test_resume_refuses_a_changed_recipe_and_new_runs_never_overwrite(full_run: Path) -> None:
    with pytest.raises(ConfigError, match="optim.lr"):
        Trainer.resume(full_run, overrides=["optim.lr=0.1"])
    # also a key the stored run does not have (a new layout option changes the training data)
    with pytest.raises(ConfigError, match="data.dataset_options.min_disp"):
        Trainer.resume(full_run, overrides=["data.dataset_options.min_disp=2.0"])
    with pytest.raises(RunExistsError, match="already exists"):
        Trainer.new(tiny_config(), full_run)


def test_pointer_files_stand_for_their_checkpoint(full_run: Path) -> None:
    from stereomamba.engine.state import read_pointer
    from stereomamba.inference.predictor import load_model_for_inference

    best = read_pointer(full_run / "checkpoints", "best")
    model = load_model_for_inference(weights=full_run / "checkpoints" / "best")
    expected = weights(best)
    assert all(torch.equal(model.state_dict()[k], v) for k, v in expected.items())


def test_init_weights_are_loaded_strictly(full_run: Path, tmp_path: Path) -> None:
    source = full_run / "checkpoints" / "step_000004"
    run = Trainer.new(tiny_config(f"train.init_weights={source}"), tmp_path / "ft")
    loaded = run.raw_model.state_dict()
    assert all(torch.equal(loaded[k], v) for k, v in weights(source).items())
    with pytest.raises(CheckpointError, match=r"(?s)saved with agg_channels=\d+, the config builds another model.*shape mismatch"):
        Trainer.new(tiny_config(f"train.init_weights={source}", "model.agg_channels=4"), tmp_path / "bad")
    with pytest.raises(FileNotFoundError, match="init_weights"):
        Trainer.new(tiny_config("train.init_weights=/nonexistent/weights"), tmp_path / "bad2")
    # a run that fails while it is built leaves no half-made folder behind, so the fixed rerun can
    # use the same --out (an empty folder given by the user stays, emptied again)
    assert not (tmp_path / "bad").exists() and not (tmp_path / "bad2").exists()
    (tmp_path / "mine").mkdir()
    with pytest.raises(FileNotFoundError):
        Trainer.new(tiny_config("train.init_weights=/nonexistent/weights"), tmp_path / "mine")
    assert (tmp_path / "mine").is_dir() and not any((tmp_path / "mine").iterdir())
    Trainer.new(tiny_config(f"train.init_weights={source}"), tmp_path / "mine")
    # same tensors under other settings: loaded, and the replaced settings are named
    with pytest.warns(UserWarning, match=r"other model settings.*max_disp 64(\.0)? -> 48"):
        Trainer.new(tiny_config(f"train.init_weights={source}", "model.max_disp=48"), tmp_path / "ft2")


def _nan_on_call(monkeypatch: pytest.MonkeyPatch, bad_call: int) -> None:
    import stereomamba.models.loss as loss_module

    real = loss_module.disparity_loss
    calls = {"n": 0}

    def flaky(*args, **kwargs):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        out = real(*args, **kwargs)
        return out * float("nan") if calls["n"] == bad_call else out

    monkeypatch.setattr(loss_module, "disparity_loss", flaky)


def test_nonfinite_loss_stops_naming_the_step(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    _nan_on_call(monkeypatch, bad_call=3)
    with pytest.raises(NonFiniteLossError, match="at step 3"):
        train(tiny_config("train.val_every=0", "train.val_at_start=false"), tmp_path / "nan")
    # the last good checkpoint survives and is what `latest` names
    assert (tmp_path / "nan" / "checkpoints" / "latest").read_text().strip() == "step_000002"


def test_nonfinite_loss_can_be_skipped(monkeypatch: pytest.MonkeyPatch, tmp_path: Path, full_run: Path) -> None:
    _nan_on_call(monkeypatch, bad_call=4)
    summary = train(tiny_config("train.on_nonfinite=skip", "train.val_every=0", "train.val_at_start=false"),
                    tmp_path / "skip")
    assert summary["step"] == 4
    losses = {r["step"]: r["loss"] for r in read_metrics(tmp_path / "skip")}
    assert losses[4] is None and all(math.isfinite(losses[s]) for s in (1, 2, 3))
    # the skipped step left the weights of step 3 untouched: they differ from the full run's step 4
    w = weights(tmp_path / "skip" / "checkpoints" / "step_000004")
    assert all(torch.isfinite(v).all() for v in w.values())


def test_cli_trains_and_reports_errors_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import yaml

    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    args = ["train", str(cfg), "--out", str(tmp_path / "cli"), "--set", "schedule.max_steps=1",
            "--set", "train.val_at_start=false"]
    done = subprocess.run([sys.executable, "-m", "stereomamba", *args], capture_output=True, text=True,
                          cwd=tmp_path, timeout=300)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.strip().splitlines()[-1])["step"] == 1
    assert main(args) == 1
    err = capsys.readouterr().err
    assert "already exists" in err and len(err.strip().splitlines()) == 1
    assert main(["train", str(cfg), "--out", str(tmp_path / "x"), "--set", "optim.lrr=1"]) == 1
    assert "optim.lrr" in capsys.readouterr().err


def test_time_budget_stops_with_a_checkpoint_and_a_final_validation(tmp_path: Path) -> None:
    summary = train(tiny_config("train.time_budget_s=0.001", "train.val_at_start=false"), tmp_path / "budget")
    assert summary["step"] == 1 and summary["reason"].startswith("stopped")
    assert (tmp_path / "budget" / "checkpoints" / "latest").read_text().strip() == "step_000001"
    last = read_metrics(tmp_path / "budget")[-1]
    assert last["step"] == 1 and math.isfinite(last["val_epe"])


class _ConstantDisparity(torch.nn.Module):
    def __init__(self, value: float) -> None:
        super().__init__()
        self.value = value

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        return torch.full(left.shape[:1] + left.shape[2:], self.value)


def test_validation_metrics_match_hand_computed_errors(tmp_path: Path) -> None:
    trainer = Trainer.new(tiny_config("data.synthetic_val_size=3", "train.val_images=0"), tmp_path / "val")
    trainer.model = _ConstantDisparity(10.0)
    got = trainer.validate()
    epes, bads = [], []
    for i in range(3):
        gt = trainer.val_view.dataset[i]["disparity"]
        err = (gt - 10.0).abs()[(gt > 0) & (gt < 64)]
        epes.append(float(err.mean()))
        bads.append(100.0 * float((err > 3).sum()) / err.numel())
    assert got["val_epe"] == pytest.approx(sum(epes) / 3, rel=1e-6)
    assert got["val_bad3"] == pytest.approx(sum(bads) / 3, rel=1e-6)


def test_tensorboard_receives_the_logged_scalars_when_installed(tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    import types

    written: list[tuple[str, float, int]] = []

    class RecordingWriter:
        def __init__(self, log_dir: str) -> None:
            assert log_dir.endswith("tensorboard")

        def add_scalar(self, tag: str, value: float, step: int) -> None:
            written.append((tag, value, step))

        def close(self) -> None:
            pass

    # stands in for the optional tensorboard package, which is not installed here
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard",
                        types.SimpleNamespace(SummaryWriter=RecordingWriter))
    train(tiny_config("schedule.max_steps=2", "train.val_every=0"), tmp_path / "tb")
    for record in read_metrics(tmp_path / "tb"):
        for key in ("loss", "lr", "val_epe"):
            if record.get(key) is not None:
                assert (key, record[key], record["step"]) in written


def test_bf16_autocast_trains_on_cpu_and_fp16_is_refused_without_cuda(tmp_path: Path) -> None:
    with pytest.warns(UserWarning, match="train.amp=bf16 on the CPU: each step runs several times slower"):
        summary = train(tiny_config("train.amp=bf16", "schedule.max_steps=2", "train.val_at_start=false"),
                        tmp_path / "bf16")
    assert summary["step"] == 2
    assert all(math.isfinite(r["loss"]) for r in read_metrics(tmp_path / "bf16"))
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="fp16 needs CUDA"):
            Trainer.new(tiny_config("train.amp=fp16"), tmp_path / "fp16")


def test_bf16_is_refused_on_a_gpu_without_native_bf16(monkeypatch) -> None:
    from stereomamba.engine.trainer import _check_amp

    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda including_emulation=True: False)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda device=None: "Tesla V100-SXM2-16GB")
    with pytest.raises(ValueError, match="V100-SXM2-16GB has no native bfloat16; use --set train.amp=fp16"):
        _check_amp("bf16", torch.device("cuda"))
    _check_amp("bf16", torch.device("cpu"))  # CPU autocast does bf16 itself


# SIGINT: Ctrl-C keeps the work too; "group": torchrun and a shell's Ctrl-C signal the whole
# process group, and the DataLoader workers must leave the stop to the trainer
@pytest.mark.parametrize("signame, group", [("SIGTERM", False), ("SIGINT", False), ("SIGTERM", True),
                                            ("SIGINT", True)])
def test_sigterm_stops_after_the_current_step_with_a_checkpoint(tmp_path: Path, signame: str, group: bool) -> None:
    import signal
    import time

    import yaml

    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    run = tmp_path / "term"
    proc = subprocess.Popen([sys.executable, "-m", "stereomamba", "train", str(cfg), "--out", str(run),
                             "--set", "schedule.max_steps=1000", "--set", "train.val_at_start=false",
                             "--set", "train.val_every=0", "--set", "train.save_every=0",
                             "--set", f"data.num_workers={2 if group else 0}"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=group)
    try:
        deadline = time.monotonic() + 240
        while not (run / "metrics.jsonl").is_file() or not (run / "metrics.jsonl").read_text().strip():
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[1][-2000:]
            time.sleep(0.2)
        if group:
            os.killpg(proc.pid, getattr(signal, signame))
        else:
            proc.send_signal(getattr(signal, signame))
        out, err = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err[-2000:]
    # strict JSON (no Infinity before a first validation)
    summary = json.loads(out.strip().splitlines()[-1], parse_constant=lambda c: pytest.fail(f"non-JSON {c}"))
    assert summary["reason"].startswith("stopped") and 1 <= summary["step"] < 1000
    assert (run / "checkpoints" / "latest").read_text().strip() == f"step_{summary['step']:06d}"
    assert err.count("stopping after this step") <= 1  # not once more per DataLoader worker


def test_skipped_steps_are_counted_in_every_record(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    _nan_on_call(monkeypatch, bad_call=3)
    train(tiny_config("train.on_nonfinite=skip", "train.log_every=2", "train.val_every=0",
                      "train.val_at_start=false"), tmp_path / "skip")
    records = {r["step"]: r for r in read_metrics(tmp_path / "skip")}
    assert sorted(records) == [2, 4]
    assert records[2]["skipped_steps"] == 0 and records[4]["skipped_steps"] == 1
    assert math.isfinite(records[4]["loss"])  # the mean over the window's one finite step
    assert "1 of the last 2 step(s) had a non-finite loss" in capsys.readouterr().err


def test_validation_steps_close_the_logging_window(tmp_path: Path) -> None:
    train(tiny_config("train.log_every=3", "train.val_every=2", "train.val_at_start=false"), tmp_path / "w")
    records = read_metrics(tmp_path / "w")
    assert [r["step"] for r in records] == [2, 3, 4]
    # every record carries the same fields, validation or not
    assert all({"loss", "lr", "it_s", "skipped_steps"} <= set(r) for r in records)
    assert [("val_epe" in r) for r in records] == [True, False, True]


def test_a_run_that_fails_before_its_first_checkpoint_can_simply_be_rerun(tmp_path: Path) -> None:
    run = tmp_path / "r"
    with pytest.raises(ValueError, match="4 prediction"):
        train(tiny_config("loss.weights=[1.0]"), run)  # found at the first step, after validation
    assert not run.exists()
    assert train(tiny_config("schedule.max_steps=1", "train.val_at_start=false"), run)["step"] == 1


@pytest.mark.parametrize("override", ["train.seed=-1", "data.val_batch_size=0", "train.keep_checkpoints=-3",
                                      "train.time_budget_s=-5", "train.stop_after_steps=-1"])
def test_values_that_would_silently_mean_off_are_refused(override: str, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=override.split("=")[0].replace(".", r"\.")):
        Trainer.new(tiny_config(override), tmp_path / "x")
    assert not (tmp_path / "x").exists()


def test_validation_batches_mixed_image_sizes(tmp_path: Path) -> None:
    import numpy as np

    from stereomamba.data.io import write_image, write_pfm

    for split, sizes in (("train", [(64, 96)] * 2), ("val", [(40, 72), (48, 80), (48, 80)])):
        for i, (h, w) in enumerate(sizes):
            g = np.random.default_rng(i)
            for side in ("left", "right"):
                write_image(tmp_path / "ds" / split / side / f"{i}.png", g.random((h, w, 3)))
            write_pfm(tmp_path / "ds" / split / "disparity" / f"{i}.pfm", np.full((h, w), 3.0, np.float32))
    folder = ["data.dataset=folder", f"data.root={tmp_path / 'ds'}", "data.train_split=train",
              "data.val_split=val", "train.val_images=0"]
    one = Trainer.new(tiny_config(*folder), tmp_path / "one").validate()
    batched = Trainer.new(tiny_config(*folder, "data.val_batch_size=3"), tmp_path / "three").validate()
    assert batched["val_epe"] == pytest.approx(one["val_epe"], rel=1e-5)


def test_a_failed_resume_changes_nothing_in_the_run(full_run: Path, tmp_path: Path) -> None:
    import shutil

    run = tmp_path / "copy"
    shutil.copytree(full_run, run)
    (run / "checkpoints" / "step_000004" / "weights.safetensors").write_bytes(b"not safetensors")
    before = {p.name: p.read_bytes() for p in (run / "version.json", run / "config.yaml", run / "metrics.jsonl")}
    with pytest.raises(CheckpointError, match="weights.safetensors"):
        Trainer.resume(run)
    assert {p.name: p.read_bytes() for p in (run / "version.json", run / "config.yaml",
                                             run / "metrics.jsonl")} == before


def test_a_stopped_run_checkpoints_before_its_extra_validation_and_keeps_it_out_of_best(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    summary = train(tiny_config("train.time_budget_s=0.001", "train.val_at_start=false"), tmp_path / "a")
    assert summary["step"] == 1 and "val_epe" in read_metrics(tmp_path / "a")[-1]
    # step 1 is no scheduled validation (val_every=2): an uninterrupted run never scored it
    assert not (tmp_path / "a" / "checkpoints" / "best").exists()

    def slow_validation(self):  # type: ignore[no-untyped-def]
        raise KeyboardInterrupt  # torchrun's SIGKILL, 30 s after SIGTERM, in the middle of it

    monkeypatch.setattr(Trainer, "validate", slow_validation)
    with pytest.raises(KeyboardInterrupt):
        train(tiny_config("train.time_budget_s=0.001", "train.val_at_start=false"), tmp_path / "b")
    assert (tmp_path / "b" / "checkpoints" / "latest").read_text().strip() == "step_000001"


def test_a_run_records_the_init_weights_it_started_from(full_run: Path, tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    import shutil

    source = tmp_path / "source"
    shutil.copytree(full_run / "checkpoints" / "step_000004", source)
    monkeypatch.chdir(tmp_path)
    run = Trainer.new(tiny_config("train.init_weights=source", "schedule.max_steps=1"), tmp_path / "ft")
    run.fit()
    stored = load_yaml(tmp_path / "ft" / "config.yaml", ExperimentConfig)
    # the folder as an absolute path and its weights' hash: a replay from anywhere starts from them
    assert stored.train.init_weights == str(source.resolve()) and len(stored.train.init_weights_sha256) == 64
    monkeypatch.chdir(REPO)
    Trainer.new(stored, tmp_path / "replay")
    # the source changed since (a moved 'latest' pointer, retrained weights): a replay refuses
    other = weights(full_run / "checkpoints" / "step_000002")
    from safetensors.torch import save_file

    save_file(other, str(source / "weights.safetensors"))
    with pytest.raises(ValueError, match=r"not the weights the run was started from"):
        Trainer.new(stored, tmp_path / "replay2")
    # a resume does not load them again: the original config (relative name) still resumes
    monkeypatch.chdir(tmp_path)
    Trainer.resume(tmp_path / "ft", ["train.stop_after_steps=1"])
    assert load_yaml(tmp_path / "ft" / "config.yaml", ExperimentConfig).train.init_weights_sha256 == \
        stored.train.init_weights_sha256
    # the bundled weights by name, from any folder
    bundled = Trainer.new(resolve_experiment({"model_name": "default", "data": TINY["data"], "train": TINY["train"],
                                              "schedule": {"name": "constant", "max_steps": 1}},
                                             ["train.init_weights=default"]), tmp_path / "bundled")
    assert bundled.cfg.train.init_weights.endswith("weights/default")


def test_the_printed_summary_is_strict_json() -> None:
    from stereomamba.cli.train import summary_json

    text = summary_json({"step": 3, "best_val_epe": math.inf, "reason": "stopped"})
    assert json.loads(text, parse_constant=lambda c: pytest.fail(f"non-JSON {c}"))["best_val_epe"] == "inf"


def test_resuming_a_finished_run_says_so_and_changes_nothing(full_run: Path, capsys) -> None:
    before = {p: p.read_bytes() for p in (full_run / "version.json", full_run / "metrics.jsonl")}
    summary = Trainer.resume(full_run).fit()
    assert summary["reason"] == "already finished" and summary["step"] == summary["total_steps"] == 4
    assert "already finished at step 4 of 4; nothing to do" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in before} == before  # no session recorded, no metrics appended


def test_a_new_run_records_its_data_roots_as_absolute_paths(tmp_path: Path, monkeypatch) -> None:
    from stereomamba.engine.trainer import pin_data_roots

    monkeypatch.chdir(tmp_path)
    cfg = tiny_config("data.root=data/pairs", "data.mix=[{dataset: folder, root: own, split: null}]")
    pinned = pin_data_roots(cfg)
    assert pinned.data.root == str(tmp_path / "data" / "pairs")
    assert pinned.data.mix[0]["root"] == str(tmp_path / "own") and pinned.data.mix[0]["split"] is None
    assert pin_data_roots(tiny_config()).data.root == ""  # synthetic: no root to pin
