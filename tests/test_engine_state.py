"""Checkpoint folders, pointers, RNG capture and atomicity of the training state."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest
import torch

from stereomamba import create_model, load_model
from stereomamba.checkpoint import CheckpointError
from stereomamba.engine import state as st


def test_rng_states_round_trip_through_a_weights_only_load(tmp_path: Path) -> None:
    torch.manual_seed(1)
    np.random.seed(2)
    random.seed(3)
    saved = st.capture_rng()
    torch.save(saved, tmp_path / "rng.pt")
    expected = (torch.rand(3), np.random.rand(3), random.random())
    torch.rand(5), np.random.rand(7), random.random()  # move every stream on
    st.restore_rng(torch.load(tmp_path / "rng.pt", weights_only=True))
    again = (torch.rand(3), np.random.rand(3), random.random())
    assert torch.equal(expected[0], again[0]) and np.array_equal(expected[1], again[1])
    assert expected[2] == again[2]


@pytest.fixture
def model() -> torch.nn.Module:
    return create_model("gwcnet-g", max_disp=16, agg_channels=4, num_hourglasses=1)


def test_checkpoint_folder_is_loadable_and_pointers_name_it(tmp_path: Path, model: torch.nn.Module) -> None:
    folder = st.save_checkpoint(tmp_path, 12, model, {"step": 12})
    assert folder.name == "step_000012"
    st.write_pointer(tmp_path, "latest", folder.name)
    assert st.read_pointer(tmp_path, "latest") == folder
    assert st.load_state(folder)["step"] == 12
    loaded = load_model(folder)
    for k, v in model.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k])


def test_a_kill_while_saving_leaves_the_previous_checkpoint_intact(tmp_path: Path, model: torch.nn.Module,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    good = st.save_checkpoint(tmp_path, 1, model, {"step": 1})
    st.write_pointer(tmp_path, "latest", good.name)

    def killed(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt  # what a kill mid-write looks like from inside the process

    monkeypatch.setattr(st.torch, "save", killed)
    with pytest.raises(KeyboardInterrupt):
        st.save_checkpoint(tmp_path, 2, model, {"step": 2})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["latest", "step_000001"]
    assert st.read_pointer(tmp_path, "latest") == good
    assert st.load_state(good)["step"] == 1


def test_pointer_to_a_missing_checkpoint_is_reported(tmp_path: Path) -> None:
    st.write_pointer(tmp_path, "latest", "step_000009")
    with pytest.raises(CheckpointError, match="step_000009"):
        st.read_pointer(tmp_path, "latest")
    (tmp_path / "best").write_text("../../etc\n")
    with pytest.raises(CheckpointError, match="does not name a checkpoint"):
        st.read_pointer(tmp_path, "best")


def test_prune_keeps_the_newest_and_the_pointed_checkpoints(tmp_path: Path, model: torch.nn.Module) -> None:
    for step in (1, 2, 3, 4, 5):
        st.save_checkpoint(tmp_path, step, model, {"step": step})
    st.write_pointer(tmp_path, "best", "step_000002")
    st.write_pointer(tmp_path, "latest", "step_000005")
    removed = st.prune(tmp_path, keep=2)
    assert sorted(p.name for p in removed) == ["step_000001", "step_000003"]
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_dir()) == ["step_000002", "step_000004",
                                                                         "step_000005"]


def test_corrupt_state_file_is_named(tmp_path: Path, model: torch.nn.Module) -> None:
    folder = st.save_checkpoint(tmp_path, 3, model, {"step": 3})
    (folder / "state.pt").write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError, match="state.pt: corrupt"):
        st.load_state(folder)


def test_a_torn_last_metrics_line_is_dropped_and_other_bad_lines_named(tmp_path: Path) -> None:
    import json

    from stereomamba.engine.records import MetricsLog

    log = MetricsLog(tmp_path, tensorboard=False)
    for step in (1, 2, 3):
        log.write({"step": step, "loss": 1.0})
    with (tmp_path / "metrics.jsonl").open("a") as f:
        f.write('{"step": 4, "epoch": 0, "lo')  # killed mid-append
    with pytest.warns(UserWarning, match="dropping its unreadable last line"):
        log.truncate_after(2)
    assert [json.loads(line)["step"] for line in (tmp_path / "metrics.jsonl").read_text().splitlines()] == [1, 2]
    (tmp_path / "metrics.jsonl").write_text('{"step": 1}\nnot json\n{"step": 2}\n')
    with pytest.raises(ValueError, match=r"metrics.jsonl, line 2: not a metrics record"):
        log.truncate_after(2)


def test_code_version_ignores_a_repository_that_does_not_track_the_package(tmp_path: Path) -> None:
    import json
    import shutil
    import subprocess
    import sys

    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    import stereomamba

    project = tmp_path / "project"
    site = project / "venv" / "site"
    shutil.copytree(Path(stereomamba.__file__).parent, site / "stereomamba",
                    ignore=shutil.ignore_patterns("weights", "__pycache__", "*.so"))
    (project / ".gitignore").write_text("venv/\n")
    env = {"GIT_AUTHOR_NAME": "a", "GIT_AUTHOR_EMAIL": "a@b", "GIT_COMMITTER_NAME": "a",
           "GIT_COMMITTER_EMAIL": "a@b", "PATH": "/usr/bin:/bin"}
    for args in (["init", "-q"], ["add", ".gitignore"], ["commit", "-qm", "x"]):
        subprocess.run(["git", *args], cwd=project, check=True, env=env)
    code = "import json; from stereomamba.engine.records import code_version; print(json.dumps(code_version()))"
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                          env={"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin"}, timeout=300)
    assert done.returncode == 0, done.stderr
    version = json.loads(done.stdout.strip().splitlines()[-1])
    assert version["git_commit"] is None and version["git_dirty"] is None
