"""Converters from the authors' state dicts and the ``stereomamba convert`` command, end to end."""

from __future__ import annotations

import json
from collections import OrderedDict

import pytest
import torch

import stereomamba
from reference_recipe import official_state_dict, read_tsv
from stereomamba.checkpoint import CheckpointError
from stereomamba.cli.main import main
from stereomamba.models.stereomamba import convert_paper, convert_release
from stereomamba.registry import model_config

DEAD = ["CrossAttn.cross_attn.downsample.weight", "CrossAttn.cross_attn.downsample.bias"]


@pytest.fixture(scope="module")
def release_state(reference_io) -> OrderedDict:
    return official_state_dict(reference_io, "B")


def _zeros_state(reference_io, version: str) -> OrderedDict:
    """Official keys and shapes without drawing values (converter tests need only the layout)."""
    tsv = {"A": "state_dict_A_a39a3ee.tsv", "B": "state_dict_B_09493f6.tsv", "B0": "state_dict_B0_55ddd4a.tsv"}
    return OrderedDict((k, torch.zeros(s)) for k, s in read_tsv(reference_io / tsv[version]))


@pytest.mark.parametrize("version,convert,name,dropped,implied", [
    ("A", convert_paper, "stereomamba", [], {"right_view_skips_conv": True}),
    ("B", convert_release, "stereomamba-release", DEAD, {"fusion_shared_upsample": True}),
    ("B0", convert_release, "stereomamba-release", DEAD, {"fusion_shared_upsample": False}),
])
def test_every_official_key_is_mapped_or_dropped(reference_io, version, convert, name, dropped, implied):
    state = _zeros_state(reference_io, version)
    got_name, ours, got_dropped, got_implied = convert(state)
    assert (got_name, got_dropped, got_implied) == (name, dropped, implied)
    assert len(ours) + len(dropped) == len(state)
    with torch.device("meta"):  # shapes only: skip allocating and initialising the weights
        model = stereomamba.create_model(name, **implied)
    own = model.state_dict()
    assert set(ours) == set(own)
    assert all(tuple(own[k].shape) == tuple(v.shape) for k, v in ours.items())


def test_b0_and_b_differ_only_in_the_fusion_upsampling(reference_io):
    b = convert_release(_zeros_state(reference_io, "B"))[1]
    b0 = convert_release(_zeros_state(reference_io, "B0"))[1]
    assert set(b0) - set(b) == {"fusion.upsample_f2.weight", "fusion.upsample_f2.bias"}
    assert set(b) <= set(b0)


def test_converted_release_model_counts_the_stated_parameters(reference_io):
    model = stereomamba.from_official_state_dict(_zeros_state(reference_io, "B"), "release")
    assert sum(p.numel() for p in model.parameters()) == 30_360_704  # B's 30,623,104 minus the dead conv
    assert model.config.right_view_skips_conv is True
    model0 = stereomamba.from_official_state_dict(_zeros_state(reference_io, "B0"), "release")
    assert sum(p.numel() for p in model0.parameters()) == 31_409_664 - 262_400


def test_paper_layout_reproduces_the_quirk_and_takes_overrides(reference_io):
    model = stereomamba.from_official_state_dict(_zeros_state(reference_io, "A"), "paper", drop_path_rate=0.0)
    assert model.config.right_view_skips_conv is True and model.config.drop_path_rate == 0.0
    assert model_config("stereomamba").right_view_skips_conv is False
    rates = [b.drop_path.rate for s in model.backbone.stages for b in s.blocks]
    assert rates == [0.0] * 15


def test_unknown_missing_and_misshaped_keys_are_all_named(reference_io):
    state = _zeros_state(reference_io, "B")
    state["feature_fusion.extra_layer.weight"] = torch.zeros(3)
    state["CrossAttn.extra.bias"] = torch.zeros(3)
    with pytest.raises(CheckpointError, match=r"2 of \d+ official key.*extra_layer.weight.*CrossAttn.extra.bias"):
        stereomamba.from_official_state_dict(state, "release")

    state = _zeros_state(reference_io, "B")
    del state["disparity_head.classif3.2.weight"]
    state["feature_fusion.fusion_conv.0.bias"] = torch.zeros(255)
    with pytest.raises(CheckpointError) as err:
        stereomamba.from_official_state_dict(state, "release")
    msg = str(err.value)
    assert "missing (1): head.classif3.2.weight" in msg
    assert "fusion.fuse.bias: model (256,) vs" in msg and "(255,)" in msg


def test_wrong_layout_is_reported(reference_io):
    with pytest.raises(CheckpointError, match="not a 'release'"):
        stereomamba.from_official_state_dict(_zeros_state(reference_io, "A"), "release")
    with pytest.raises(CheckpointError, match="not a 'paper'"):
        stereomamba.from_official_state_dict(_zeros_state(reference_io, "B"), "paper")


def test_prefixed_and_wrapped_checkpoints_are_accepted(reference_io):
    state = {"module." + k: v for k, v in _zeros_state(reference_io, "B0").items()}
    model = stereomamba.from_official_state_dict({"state_dict": state}, "release")
    assert model.config.fusion_shared_upsample is False


def test_cli_convert_round_trip(tmp_path, release_state, capsys):
    ckpt = tmp_path / "official.pth"
    torch.save({"model": release_state}, ckpt)
    out = tmp_path / "converted"
    assert main(["convert", "--from-official", str(ckpt), "--layout", "release", "-o", str(out),
                 "--set", "drop_path_rate=0.0"]) == 0
    printed = capsys.readouterr().out
    assert "stereomamba-release" in printed and "30,360,704" in printed
    assert "CrossAttn.cross_attn.downsample.weight" in printed  # the dropped dead conv is reported
    meta = json.loads((out / "config.json").read_text())
    assert meta["model"]["architecture"] == "stereomamba"
    assert meta["model"]["mean"] == [0.485, 0.456, 0.406] and meta["model"]["std"] == [0.229, 0.224, 0.225]
    assert meta["model"]["right_view_skips_conv"] is True and meta["model"]["drop_path_rate"] == 0.0
    assert meta["dropped_official_keys"] == DEAD

    # a --set that changes what the authors' weights compute loads, but is said
    with pytest.warns(UserWarning, match=r"right_view_skips_conv=False \(the layout's: True\).*will not reproduce"):
        assert main(["convert", "--from-official", str(ckpt), "--layout", "release", "-o", str(tmp_path / "c2"),
                     "--set", "right_view_skips_conv=false"]) == 0

    loaded = stereomamba.load_model(out)
    reference = stereomamba.from_official_state_dict(release_state, "release", drop_path_rate=0.0)
    ours, theirs = loaded.state_dict(), reference.state_dict()
    assert set(ours) == set(theirs)
    assert all(torch.equal(ours[k], theirs[k]) for k in ours)
    assert loaded.config == reference.config


def test_cli_convert_reads_safetensors(tmp_path, reference_io):
    from safetensors.torch import save_file

    state = {k: v.contiguous() for k, v in _zeros_state(reference_io, "B0").items()}
    ckpt = tmp_path / "official.safetensors"
    save_file(state, str(ckpt))
    out = tmp_path / "b0"
    assert main(["convert", "--from-official", str(ckpt), "--layout", "release", "-o", str(out)]) == 0
    assert stereomamba.load_model(out).config.fusion_shared_upsample is False


def test_cli_convert_errors_are_one_line(tmp_path, capsys, reference_io):
    assert main(["convert", "--from-official", str(tmp_path / "nope.pth"), "--layout", "paper",
                 "-o", str(tmp_path / "x")]) == 1
    assert "checkpoint not found" in capsys.readouterr().err
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"not a checkpoint")
    assert main(["convert", "--from-official", str(bad), "--layout", "paper", "-o", str(tmp_path / "x")]) == 1
    assert "not a torch checkpoint" in capsys.readouterr().err
    ckpt = tmp_path / "a.pth"
    torch.save(_zeros_state(reference_io, "A"), ckpt)
    assert main(["convert", "--from-official", str(ckpt), "--layout", "paper", "-o", str(tmp_path / "x"),
                 "--set", "no_such_field=1"]) == 1
    assert "no_such_field" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("layout", ["gwcnet-g", "gwcnet-gc"])
def test_cli_convert_gwcnet_layouts(tmp_path, reference_io, layout):
    from stereomamba.registry import list_models

    if layout not in list_models():
        pytest.skip(f"{layout} is not registered in this checkout")
    rows = read_tsv(reference_io / f"state_dict_{layout}_0987074.tsv")
    ckpt = tmp_path / "gwc.pth"
    torch.save(OrderedDict((k, torch.zeros(s)) for k, s in rows), ckpt)
    assert main(["convert", "--from-official", str(ckpt), "--layout", layout, "-o", str(tmp_path / "out")]) == 0
    model = stereomamba.load_model(tmp_path / "out")
    assert model.config.architecture == layout
    assert len(model.state_dict()) == len(rows)


class Meter:
    """A class of the user's own, which the safe unpickler must not run."""


def test_cli_convert_reads_research_checkpoints_and_refuses_unknown_classes(tmp_path, capsys, reference_io):
    import argparse

    import numpy as np

    state = _zeros_state(reference_io, "A")
    ckpt = tmp_path / "research.pth"
    # what research code saves beside the weights: its argparse namespace and numpy scalars
    torch.save({"model": state, "args": argparse.Namespace(lr=1e-3, maxdisp=192), "epoch": np.int64(39),
                "best_epe": np.float64(0.71)}, ckpt)
    assert main(["convert", "--from-official", str(ckpt), "--layout", "paper", "-o", str(tmp_path / "a")]) == 0
    capsys.readouterr()
    # a class the safe unpickler does not know is named, with the opt-in
    ckpt2 = tmp_path / "custom.pth"
    torch.save({"model": state, "meter": Meter()}, ckpt2)
    assert main(["convert", "--from-official", str(ckpt2), "--layout", "paper", "-o", str(tmp_path / "b")]) == 1
    err = capsys.readouterr().err
    assert "holds a" in err and "Meter object" in err and "--trust-checkpoint" in err and "\x1b[" not in err
    with pytest.warns(UserWarning, match="weights_only=False"):
        assert main(["convert", "--from-official", str(ckpt2), "--layout", "paper", "-o", str(tmp_path / "b"),
                     "--trust-checkpoint"]) == 0


def test_cli_convert_refuses_a_non_empty_output_folder(tmp_path, capsys, reference_io):
    ckpt = tmp_path / "a.pth"
    torch.save(_zeros_state(reference_io, "A"), ckpt)
    out = tmp_path / "out"
    out.mkdir()
    (out / "state.pt").write_bytes(b"old")
    assert main(["convert", "--from-official", str(ckpt), "--layout", "paper", "-o", str(out)]) == 1
    assert "is not empty" in capsys.readouterr().err and not (out / "config.json").exists()
    assert main(["convert", "--from-official", str(ckpt), "--layout", "paper", "-o", str(out), "--force"]) == 0


def test_not_a_state_dict_says_what_it_found():
    from stereomamba.models.convert import strip_prefixes, unwrap_checkpoint

    with pytest.raises(CheckpointError, match=r"'epoch' \(int\)"):
        unwrap_checkpoint({"a.weight": torch.ones(1), "epoch": 3})
    with pytest.raises(CheckpointError, match="found a list"):
        unwrap_checkpoint([torch.ones(1)])
    # DataParallel around torch.compile (and the reverse) both come off
    assert list(strip_prefixes({"module._orig_mod.x": 1, "_orig_mod.module.y": 2})) == ["x", "y"]


class _RunsACommand:
    def __reduce__(self):
        import os

        return (os.system, ("echo this must never run",))


def test_cli_convert_refusals_name_the_danger_and_never_suggest_trust_for_it(tmp_path, capsys, reference_io):
    import zipfile

    import numpy as np

    state = _zeros_state(reference_io, "A")
    evil = tmp_path / "evil.pth"
    torch.save({"model": state, "x": _RunsACommand()}, evil)
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"\xf0 not a pickle")
    int_keys = tmp_path / "intkeys.pth"
    torch.save({0: torch.zeros(2)}, int_keys)
    for path, message in ((evil, "would call posix.system|would call nt.system"), (garbage, "not a torch checkpoint"),
                          (int_keys, "intkeys.pth: not a state dict: the key 0")):
        assert main(["convert", "--from-official", str(path), "--layout", "paper", "-o", str(tmp_path / "o")]) == 1
        err = capsys.readouterr().err
        assert __import__("re").search(message, err), err
        assert "--trust-checkpoint reads it" not in err
    # numpy 1.x pickles name numpy.core.multiarray (numpy 2: numpy._core): both are harmless
    np2 = tmp_path / "np2.pth"
    torch.save({"model": state, "best": np.float64(0.5), "curve": np.arange(3.0)}, np2)
    np1 = tmp_path / "np1.pth"
    with zipfile.ZipFile(np2) as src, zipfile.ZipFile(np1, "w") as dst:
        for info in src.infolist():
            data = src.read(info)
            if info.filename.endswith("data.pkl"):
                data = data.replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
            dst.writestr(info, data)
    assert main(["convert", "--from-official", str(np1), "--layout", "paper", "-o", str(tmp_path / "n1")]) == 0
    # a wrapper's prefix on every key (Lightning's "model."): counted, ten shown, and pointed out
    lightning = tmp_path / "lightning.pth"
    torch.save({"model." + k: v for k, v in state.items()}, lightning)
    assert main(["convert", "--from-official", str(lightning), "--layout", "paper", "-o", str(tmp_path / "l")]) == 1
    err = capsys.readouterr().err
    assert "every key starts with 'model.'" in err and len(err) < 3000
    # the same for a layout checked key by key (gwcnet), counted with ten shown
    from stereomamba.models.convert import strict_map

    with pytest.raises(CheckpointError, match=r"12 of 12 official key\(s\).*and 2 more.*starts with 'net.'"):
        strict_map({f"net.a{i}.weight": torch.zeros(1) for i in range(12)},
                   lambda k: k if k.startswith("a") else None)


class _Exec:
    def __reduce__(self):
        import builtins

        return (builtins.exec, ("raise SystemExit('this must never run')",))


class _PathThenSystem:
    def __reduce__(self):
        import os

        return (os.system, ("echo this must never run",))


def test_every_import_of_a_refused_file_is_judged_not_only_the_first(tmp_path, capsys):
    import pathlib

    cases = {
        "exec.pth": ({"a": torch.zeros(1), "x": _Exec()}, {}),  # torch names it without "builtins."
        "later.pth": ({"a": torch.zeros(1), "p": pathlib.PurePosixPath("/x"), "z": _PathThenSystem()}, {}),
        "legacy.pth": ({"a": torch.zeros(1), "z": _PathThenSystem()}, {"_use_new_zipfile_serialization": False}),
    }
    for name, (obj, kwargs) in cases.items():
        torch.save(obj, tmp_path / name, **kwargs)
        assert main(["convert", "--from-official", str(tmp_path / name), "--layout", "paper", "-o",
                     str(tmp_path / "o")]) == 1
        err = capsys.readouterr().err
        assert "refused: unpickling it would call" in err and "--trust-checkpoint reads it" not in err, err
    # a harmless unknown class still gets the opt-in, and a cut download is named as one
    torch.save({"a": torch.zeros(1), "p": pathlib.PurePosixPath("/x")}, tmp_path / "path.pth")
    assert main(["convert", "--from-official", str(tmp_path / "path.pth"), "--layout", "paper", "-o",
                 str(tmp_path / "o")]) == 1
    assert "--trust-checkpoint reads it" in capsys.readouterr().err
    data = (tmp_path / "path.pth").read_bytes()
    (tmp_path / "cut.pth").write_bytes(data[: len(data) // 2])
    assert main(["convert", "--from-official", str(tmp_path / "cut.pth"), "--layout", "paper", "-o",
                 str(tmp_path / "o")]) == 1
    assert "truncated or damaged zip" in capsys.readouterr().err


def test_a_damaged_zip_and_a_getattr_pickle_are_named_not_crashed_or_called_dangerous(tmp_path, capsys):
    import zipfile

    torch.save({"a": torch.zeros(1), "f": getattr}, tmp_path / "g.pth")  # as torch <= 2.3 pickled OneCycleLR
    assert main(["convert", "--from-official", str(tmp_path / "g.pth"), "--layout", "paper", "-o",
                 str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "refused" not in err and "--trust-checkpoint reads it" in err
    bad = tmp_path / "crc.pth"
    with zipfile.ZipFile(tmp_path / "g.pth") as src, zipfile.ZipFile(bad, "w") as dst:
        for info in src.infolist():
            dst.writestr(info, src.read(info))
    raw = bytearray(bad.read_bytes())
    at = raw.find(b"getattr")
    raw[at] ^= 0x01  # one byte of data.pkl: its CRC no longer matches
    bad.write_bytes(bytes(raw))
    assert main(["convert", "--from-official", str(bad), "--layout", "paper", "-o", str(tmp_path / "o")]) == 1
    assert "damaged zip archive" in capsys.readouterr().err


def test_official_weights_come_back_in_eval_mode(reference_io):
    model = stereomamba.from_official_state_dict(_zeros_state(reference_io, "A"), "paper")
    assert not model.training and not any(m.training for m in model.modules())
