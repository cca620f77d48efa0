"""What a run writes besides checkpoints: metrics.jsonl, TensorBoard events, version.json."""

from __future__ import annotations

import json
import math
import platform
import subprocess
import time
import warnings
from pathlib import Path
from typing import Any

import torch

from ..checkpoint import atomic_write_bytes


def _clean(value: Any) -> Any:
    # JSON has no NaN/inf; write them as null so every line stays valid JSON
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


class MetricsLog:
    """Appends one JSON object per line to ``metrics.jsonl`` and mirrors scalars to TensorBoard."""

    def __init__(self, run_dir: Path, tensorboard: bool = True) -> None:
        self.path = run_dir / "metrics.jsonl"
        self.writer = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                self.writer = None  # tensorboard is optional; metrics.jsonl always has everything
            else:
                self.writer = SummaryWriter(log_dir=str(run_dir / "tensorboard"))

    def write(self, record: dict[str, Any]) -> None:
        record = {k: _clean(v) for k, v in record.items()}
        with self.path.open("a") as f:
            f.write(json.dumps(record) + "\n")
        if self.writer is not None:
            for k, v in record.items():
                if k != "step" and isinstance(v, (int, float)) and not isinstance(v, bool):
                    self.writer.add_scalar(k, v, record["step"])

    def truncate_after(self, step: int) -> None:
        """Drop records beyond ``step`` (written after the checkpoint a run resumes from).

        A torn last line (the process was killed mid-append) is dropped too; a bad line anywhere
        else is an error naming the file and line, since records would be lost with it.
        """
        if not self.path.is_file():
            return
        lines = [line for line in self.path.read_text().splitlines() if line.strip()]
        kept = []
        for number, line in enumerate(lines, 1):
            try:
                record = json.loads(line)
                record_step = int(record["step"])
            except (ValueError, KeyError, TypeError) as e:
                if number == len(lines):
                    warnings.warn(f"{self.path}: dropping its unreadable last line (a write cut short): "
                                  f"{line[:60]!r}", stacklevel=2)
                    break
                raise ValueError(f"{self.path}, line {number}: not a metrics record ({e})") from None
            if record_step <= step:
                kept.append(line)
        atomic_write_bytes(self.path, "".join(line + "\n" for line in kept).encode())

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def read_metrics(run_dir: str | Path) -> list[dict[str, Any]]:
    path = Path(run_dir) / "metrics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _git(args: list[str], cwd: Path) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def code_version() -> dict[str, Any]:
    """Package version and, when the package sits in a git checkout, its commit and dirty flag."""
    from .. import __version__

    here = Path(__file__).resolve().parent
    # only our own checkout counts: a package copied into someone else's repository (a venv in a
    # project folder) would otherwise record that project's commit
    tracked = _git(["ls-files", "--error-unmatch", Path(__file__).name], here)
    commit = _git(["rev-parse", "HEAD"], here) if tracked else None
    status = _git(["status", "--porcelain", "--untracked-files=no"], here) if commit else None
    return {
        "package": "stereomamba",
        "version": __version__,
        "git_commit": commit,
        "git_dirty": bool(status) if status is not None else None,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def write_version(run_dir: Path, world_size: int, resumed_from: str | None = None) -> None:
    """``version.json``: the code of the first session, plus one entry per resumed session."""
    path = run_dir / "version.json"
    entry = {**code_version(), "world_size": world_size}
    if resumed_from is None:
        data = {**entry, "resumes": []}
    else:
        data = json.loads(path.read_text()) if path.is_file() else {"resumes": []}
        data.setdefault("resumes", []).append({**entry, "resumed_from": resumed_from})
    atomic_write_bytes(path, (json.dumps(data, indent=2) + "\n").encode())
