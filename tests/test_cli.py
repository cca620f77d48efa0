from __future__ import annotations

import subprocess
import sys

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
    if not __import__("torch").cuda.is_available():
        assert "logical cores" in out  # the CPU model, not platform.processor()'s empty string
    # a backend setting that cannot work fails doctor, so a CI step notices
    monkeypatch.setenv("STEREOMAMBA_SCAN_BACKEND", "nonsense")
    assert main(["doctor"]) == 1
    assert "is not one of" in capsys.readouterr().out
