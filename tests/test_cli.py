from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from stereomamba.cli.main import COMMANDS, main


def test_help_lists_every_subcommand(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert name in out


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_subcommand_help_has_example(name, capsys):
    with pytest.raises(SystemExit) as e:
        main([name, "--help"])
    assert e.value.code == 0
    assert "example:" in capsys.readouterr().out


def test_wrong_arguments_exit_nonzero_with_one_line():
    r = subprocess.run([sys.executable, "-m", "stereomamba", "doctor", "--no-such-flag"],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "--no-such-flag" in r.stderr


def test_doctor_reports_backend(capsys, monkeypatch):
    monkeypatch.delenv("STEREOMAMBA_SCAN_BACKEND", raising=False)
    assert main(["doctor"]) == 0
    out = capsys.readouterr().out
    assert "torch" in out and "scan_backend" in out
    from importlib.metadata import PackageNotFoundError, version

    # the optional ONNX packages, as installed here (the dev install has both)
    for package, distributions in (("onnx", ("onnx",)), ("onnxruntime", ("onnxruntime", "onnxruntime-gpu"))):
        installed = []
        for name in distributions:
            try:
                installed.append(version(name))
            except PackageNotFoundError:
                pass
        line = next(x for x in out.splitlines() if x.startswith(f"{package} "))
        assert (installed[0] in line) if installed else ("not installed" in line)
    if not __import__("torch").cuda.is_available():
        assert "logical cores" in out  # the CPU model, not platform.processor()'s empty string
    # a backend setting that cannot work fails doctor, so a CI step notices
    monkeypatch.setenv("STEREOMAMBA_SCAN_BACKEND", "nonsense")
    assert main(["doctor"]) == 1
    assert "is not one of" in capsys.readouterr().out


def test_what_would_fail_after_long_work_is_refused_first(tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    evaluate = ["evaluate", "--model", "sgbm", "--dataset", "synthetic", "--dataset-option", "length=1"]
    for extra, message in ((["--out", str(tmp_path / "afile")], "is a file; it must be a folder"),
                           (["--out", str(tmp_path / "e"), "--gt-max-disp", "0"], "--gt-max-disp must be > 0"),
                           (["--out", str(tmp_path / "e"), "--quantize-even"], "photometric-paper protocol only")):
        assert main(evaluate + extra) == 1
        assert message in capsys.readouterr().err
    (tmp_path / "dir.onnx").mkdir()
    assert main(["export", "--model", "default", "--size", "64x96", "-o", str(tmp_path / "dir.onnx")]) == 1
    assert "is a folder" in capsys.readouterr().err
    assert main(["benchmark", "--model", "sgbm", "--size", "64x96", "--runs", "0"]) == 1
    assert "--runs must be >= 1" in capsys.readouterr().err
    assert main(["benchmark", "--model", "sgbm", "--size", "64x96", "--json", str(tmp_path / "afile" / "x.json")]) == 1
    assert "cannot write a file there" in capsys.readouterr().err
    # an unknown model is refused before the others are timed (and no JSON of a partial run is written)
    assert main(["benchmark", "--model", "sgbm", "--model", "nope", "--max-disp", "32", "--size", "64x96",
                 "--runs", "1", "--warmup", "0", "--json", str(tmp_path / "b.json")]) == 1
    assert "nope: unknown model" in capsys.readouterr().err and not (tmp_path / "b.json").exists()


def test_warnings_are_one_line_naming_the_command(tmp_path):
    done = subprocess.run([sys.executable, "-m", "stereomamba", "data", "inspect", "--dataset", "synthetic",
                           "--dataset-option", "length=1", "--dataset-option", "height=64",
                           "--dataset-option", "width=96", "--dataset-option", "max_disp=40"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    import warnings

    from stereomamba.cli.main import _one_line_warnings

    with _one_line_warnings("predict"):
        line = warnings.formatwarning("the message", UserWarning, "/x/y.py", 3)
    assert line == "stereomamba predict: warning: the message\n"
    assert warnings.formatwarning("m", UserWarning, "/x/y.py", 3) != line  # restored afterwards


def test_messages_name_what_was_given_wrong(tmp_path, capsys):
    from stereomamba.checkpoint import CheckpointError, read_config

    (tmp_path / "afile").write_text("x")
    (tmp_path / "pairs").mkdir()
    assert main(["predict", str(tmp_path / "pairs"), str(tmp_path / "afile"), "--model", "sgbm",
                 "--out", str(tmp_path / "o")]) == 1
    assert "pairs: a folder, not an image (folders of pairs: --left-dir/--right-dir)" in capsys.readouterr().err
    assert main(["predict", str(tmp_path / "afile"), str(tmp_path / "afile"), "--model", "sgbm",
                 "--out", str(tmp_path / "afile")]) == 1
    assert "--out" in capsys.readouterr().err
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "best").write_text("step_000004\n")
    with pytest.raises(CheckpointError, match=r"a training run: give .*checkpoints/best"):
        read_config(run)


def test_an_interrupted_benchmark_reports_what_it_measured(tmp_path, monkeypatch, capsys):
    import json

    from stereomamba.inference import benchmark as bench

    real, calls = bench.time_model, {"n": 0}

    def second_call_interrupted(*args, **kwargs):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(bench, "time_model", second_call_interrupted)
    rc = main(["benchmark", "--model", "sgbm", "--max-disp", "32", "--size", "64x96", "--size", "64x128",
               "--runs", "1", "--warmup", "0", "--json", str(tmp_path / "b.json")])
    assert rc == 130
    entries = json.loads((tmp_path / "b.json").read_text())
    assert [e.get("width") for e in entries if "median_ms" in e] == [96]
    assert "| sgbm |" in capsys.readouterr().out


def test_values_that_would_crash_a_library_are_refused_in_one_line(tmp_path, capsys):
    from stereomamba.cli.main import main
    from stereomamba.config import ConfigError, ModelConfig
    from stereomamba.geometry import stereo_rectify
    from stereomamba.geometry.calibration import StereoCalibration

    # OpenCV's StereoSGBM segfaults on some of these, or asks for exabytes
    for field, value in (("sgbm_min_disparity", -100), ("sgbm_block_size", 1001), ("sgbm_block_size", 4),
                         ("sgbm_uniqueness_ratio", -5), ("sgbm_p2", 5)):
        with pytest.raises(ConfigError, match=field):
            ModelConfig(**{field: value, **({"sgbm_p1": 10} if field == "sgbm_p2" else {})})
    assert main(["export", "--model", "default", "--size", "16x16", "-o", str(tmp_path / "x.onnx")]) == 1
    err = capsys.readouterr().err
    assert "at least 32 px a side" in err and len(err.strip().splitlines()) == 1 and not (tmp_path / "x.onnx").exists()
    raw = StereoCalibration(fx=100.0, fy=100.0, cx=32.0, cy=24.0, baseline=4.0, width=64, height=48,
                            matrices={"K1": np.eye(3) * [100, 100, 1], "D1": np.zeros(5), "K2": np.eye(3) * [100, 100, 1],
                                      "D2": np.zeros(5), "R": np.eye(3), "T": np.array([[-4.0], [0], [0]])})
    for alpha in (float("nan"), 5.0):
        with pytest.raises(ValueError, match="alpha must be between 0 and 1"):
            stereo_rectify(raw, size=(64, 48), alpha=alpha)


def test_training_refuses_crops_below_the_networks_minimum_and_names_a_dataset_typo_first(tmp_path):
    from stereomamba.engine import Trainer, resolve_experiment

    tiny = {"model_name": "stereomamba-tiny", "schedule": {"max_steps": 1}, "train": {"progress": False}}
    with pytest.raises(ValueError, match=r"data.crop_size=\[8, 8\]: the network needs at least 32 px"):
        Trainer.new(resolve_experiment(tiny, ["data.crop_size=[8,8]"]), tmp_path / "a")
    with pytest.raises(ValueError, match="unknown dataset 'synthtic'"):
        Trainer.new(resolve_experiment(tiny, ["data.dataset=synthtic", "data.crop_size=[64,96]",
                                              "data.val_size=[64,96]"]), tmp_path / "b")
