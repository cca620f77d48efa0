"""``stereomamba data ...`` end to end."""

from __future__ import annotations

import numpy as np
import pytest

from stereomamba.cli.main import main
from stereomamba.data import build_dataset
from stereomamba.data.synthetic import make_pair


def test_synthetic_writes_folder_layout(tmp_path, capsys):
    out = tmp_path / "syn"
    assert main(["data", "synthetic", str(out), "--count", "2", "--size", "32x48", "--max-disp", "12",
                 "--seed", "4"]) == 0
    ds = build_dataset("folder", out)
    assert len(ds) == 2
    ref = make_pair(32, 48, np.random.default_rng([4, 1]), 12.0, 1.0, "mixed", photometric=True)
    np.testing.assert_array_equal(ds[1]["disparity"].numpy(), ref.disparity)  # PFM is lossless
    assert np.abs(ds[1]["left"].permute(1, 2, 0).numpy() - ref.left).max() <= 0.5 / 255 + 1e-6
    assert "wrote 2 pairs" in capsys.readouterr().out
    assert main(["data", "inspect", "--dataset", "folder", "--root", str(out)]) == 0
    assert f"folder at {out}: 2 pairs" in capsys.readouterr().out
    assert main(["data", "inspect", "--dataset", "auto", "--root", str(out)]) == 0
    assert f"folder (recognised by 'auto') at {out}: 2 pairs" in capsys.readouterr().out


def test_bad_arguments_are_one_line_errors(tmp_path, capsys):
    assert main(["data", "synthetic", str(tmp_path), "--size", "big"]) == 1
    err = capsys.readouterr().err
    assert "--size must look like HxW" in err and err.count("\n") == 1
    assert main(["data", "scared-prepare", str(tmp_path / "none"), str(tmp_path / "out")]) == 1
    assert "no such folder" in capsys.readouterr().err
    assert main(["data", "inspect", "--dataset", "kitti2015", "--root", str(tmp_path)]) == 1
    assert "image_2" in capsys.readouterr().err


def test_sceneflow_lists_command(tmp_path, capsys):
    from test_data_layouts import _sceneflow_tree

    _sceneflow_tree(tmp_path / "sf")
    assert main(["data", "sceneflow-lists", str(tmp_path / "sf"), "--out", str(tmp_path / "lists"), "--force"]) == 0
    out = capsys.readouterr().out
    assert "train: 6 pairs (the paper has 35454)" in out and "test: 2 pairs" in out
    assert (tmp_path / "lists" / "sceneflow_cleanpass_test.txt").read_text().count("\n") == 2


def test_synthetic_refuses_a_non_empty_folder_unless_forced_and_then_leaves_no_stale_pair(tmp_path, capsys):
    out = tmp_path / "syn"
    assert main(["data", "synthetic", str(out), "--count", "2", "--size", "32x48", "--max-disp", "12"]) == 0
    capsys.readouterr()
    assert main(["data", "synthetic", str(out), "--count", "1", "--size", "32x64", "--max-disp", "12"]) == 1
    assert "is not empty" in capsys.readouterr().err
    assert main(["data", "synthetic", str(out), "--count", "1", "--size", "32x64", "--max-disp", "12",
                 "--force"]) == 0
    assert sorted(p.name for p in (out / "left").iterdir()) == ["000000.png"]  # the old 000001 is gone
    assert len(build_dataset("folder", out)) == 1
    for bad, message in ((["--max-disp", "64"], "must be below the image width 48"), (["--max-disp", "12", "--seed", "-1"], "seed must be an integer in 0..")):
        assert main(["data", "synthetic", str(tmp_path / "x"), "--size", "32x48", *bad]) == 1
        assert message in capsys.readouterr().err


def test_models_command_lists_constraints_and_fails_on_an_unknown_pattern(capsys):
    assert main(["models", "sgbm"]) == 0
    assert "width > 192" in capsys.readouterr().out
    assert main(["models", "no-such-*"]) == 1
    assert "no registered models match" in capsys.readouterr().err


def test_synthetic_force_validates_first_and_removes_only_its_own_recorded_pairs(tmp_path, capsys):
    out = tmp_path / "syn"
    assert main(["data", "synthetic", str(out), "--count", "2", "--size", "32x48", "--max-disp", "12"]) == 0
    # bad arguments with --force: refused before anything is deleted
    assert main(["data", "synthetic", str(out), "--count", "1", "--size", "32x48", "--max-disp", "8",
                 "--min-disp", "9", "--force"]) == 1
    assert "need 0 < min_disp < max_disp" in capsys.readouterr().err
    assert len(list((out / "left").iterdir())) == 2
    # a folder of the user's own (no synthetic.json): --force writes over, deletes nothing else
    mine = tmp_path / "mine"
    (mine / "left").mkdir(parents=True)
    for i in range(3):
        (mine / "left" / f"{i:06d}.png").write_bytes(b"user's file")
    assert main(["data", "synthetic", str(mine), "--count", "1", "--size", "32x48", "--max-disp", "12",
                 "--force"]) == 0
    assert sorted(p.name for p in (mine / "left").iterdir()) == ["000000.png", "000001.png", "000002.png"]
    assert (mine / "left" / "000001.png").read_bytes() == b"user's file"


def test_synthetic_force_also_clears_a_run_interrupted_before_its_record(tmp_path, capsys):
    out = tmp_path / "syn"
    assert main(["data", "synthetic", str(out), "--count", "3", "--size", "32x48", "--max-disp", "12"]) == 0
    (out / "synthetic.json").unlink()  # an interrupted run never wrote it
    assert main(["data", "synthetic", str(out), "--count", "1", "--size", "32x48", "--max-disp", "12",
                 "--force"]) == 0
    assert len(build_dataset("folder", out)) == 1


def test_a_data_action_names_itself_in_its_error_and_help_hides_empty_defaults(tmp_path, capsys):
    assert main(["data", "synthetic", str(tmp_path / "s"), "--count", "0"]) == 1
    assert capsys.readouterr().err.startswith("stereomamba data synthetic: error: --count")
    with pytest.raises(SystemExit):
        main(["data", "inspect", "--help"])
    assert "(default: None)" not in capsys.readouterr().out
