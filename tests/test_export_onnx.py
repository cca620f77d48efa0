"""ONNX export: the graph computes what the PyTorch eval forward computes (onnxruntime on CPU)."""

from __future__ import annotations

import json

import pytest
import torch

pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

import stereomamba as sm  # noqa: E402
from stereomamba.cli.main import main  # noqa: E402
from stereomamba.export import OnnxStereoModel, export_onnx  # noqa: E402


def _max_diff(model, path, batch: int, h: int, w: int) -> float:
    g = torch.Generator().manual_seed(1)
    left, right = torch.randn(batch, 3, h, w, generator=g), torch.randn(batch, 3, h, w, generator=g)
    with torch.no_grad():
        ref = model(left, right)
    got = OnnxStereoModel(path)(left, right)
    assert got.shape == ref.shape == (batch, h, w)
    return float((ref - got).abs().max())


@pytest.fixture(scope="module")
def tiny_onnx(tmp_path_factory):
    torch.manual_seed(0)
    model = sm.create_model("stereomamba-tiny").eval()
    path = export_onnx(model, tmp_path_factory.mktemp("onnx") / "tiny.onnx", 64, 96)
    return model, path


def test_tiny_parity_with_dynamic_batch(tiny_onnx):
    model, path = tiny_onnx
    # exported at batch 1; batch 3 must run through the same graph
    assert _max_diff(model, path, 1, 64, 96) <= 1e-2
    assert _max_diff(model, path, 3, 64, 96) <= 1e-2


def test_graph_has_only_standard_ops(tiny_onnx):
    import onnx

    _, path = tiny_onnx
    graph = onnx.load(str(path)).graph
    domains = {node.domain for node in graph.node}
    assert domains <= {"", "ai.onnx"}, f"custom op domains in the graph: {domains}"
    assert [i.name for i in graph.input] == ["left", "right"] and [o.name for o in graph.output] == ["disparity"]


def test_wrong_input_size_is_refused(tiny_onnx):
    _, path = tiny_onnx
    with pytest.raises(ValueError, match="exported at"):
        OnnxStereoModel(path)(torch.zeros(1, 3, 64, 128), torch.zeros(1, 3, 64, 128))


def test_corrupt_or_missing_files(tmp_path, tiny_onnx):
    _, path = tiny_onnx
    with pytest.raises(FileNotFoundError, match="not found"):
        OnnxStereoModel(tmp_path / "none.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a protobuf")
    (tmp_path / "bad.onnx.json").write_text(path.with_suffix(".onnx.json").read_text())
    with pytest.raises(RuntimeError, match="cannot load"):
        OnnxStereoModel(bad)
    lonely = tmp_path / "lonely.onnx"
    lonely.write_bytes(path.read_bytes())
    with pytest.raises(FileNotFoundError, match="sidecar|missing"):
        OnnxStereoModel(lonely)
    # sidecars that are not JSON, lack the size, or describe another export: named, not raw errors
    meta = json.loads(path.with_suffix(".onnx.json").read_text())
    for text, message in (("{not json", "lonely.onnx.json: not a JSON file"),
                          (json.dumps({k: v for k, v in meta.items() if k != "height"}), "lacks height"),
                          (json.dumps({**meta, "width": meta["width"] + 32}), "the sidecar belongs to another")):
        (tmp_path / "lonely.onnx.json").write_text(text)
        with pytest.raises(RuntimeError, match=message):
            OnnxStereoModel(lonely)


def test_sgbm_cannot_be_exported(tmp_path):
    with pytest.raises(ValueError, match="cannot be exported"):
        export_onnx(sm.create_model("sgbm"), tmp_path / "s.onnx", 64, 96)


def test_cli_export_verifies(tmp_path, capsys):
    out = tmp_path / "m.onnx"
    assert main(["export", "--model", "stereomamba-tiny", "--size", "32x64", "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert out.is_file() and "max |Δ disparity|" in text
    assert main(["export", "--model", "stereomamba-tiny", "--size", "32by64", "-o", str(out)]) == 1
    # an existing graph is replaced only when asked
    before = out.read_bytes()
    assert main(["export", "--model", "stereomamba-tiny", "--size", "32x96", "-o", str(out)]) == 1
    assert "--force to replace" in capsys.readouterr().err and out.read_bytes() == before
    assert main(["export", "--model", "stereomamba-tiny", "--size", "32x96", "-o", str(out), "--force", "--no-verify"]) == 0
    assert json.loads((tmp_path / "m.onnx.json").read_text())["width"] == 96
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.onnx", "m.onnx.json"]  # no staging file left
    (tmp_path / "file").write_text("x")
    assert main(["export", "--model", "stereomamba-tiny", "--size", "32x64", "-o", str(tmp_path / "file" / "m.onnx")]) == 1
    assert "is a file, not a folder" in capsys.readouterr().err


def test_a_graph_that_fails_the_check_is_not_left_at_the_output(tmp_path, capsys, monkeypatch):
    import stereomamba.cli.export as export_cli

    monkeypatch.setattr(export_cli, "verify", lambda *a: 0.5)
    out = tmp_path / "bad.onnx"
    assert main(["export", "--model", "stereomamba-tiny", "--size", "32x64", "-o", str(out)]) == 1
    assert "disagrees with PyTorch by 0.5 px" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_paper_model_parity_small(tmp_path):
    torch.manual_seed(0)
    model = sm.create_model("stereomamba").eval()
    path = export_onnx(model, tmp_path / "paper.onnx", 64, 128)
    assert _max_diff(model, path, 1, 64, 128) <= 1e-2


def test_predict_and_benchmark_run_the_onnx_file(tmp_path, tiny_onnx, capsys):
    import cv2
    import numpy as np

    from conftest import make_shifted_pair

    model, path = tiny_onnx
    left, right = make_shifted_pair(50, 80, 4)  # not the exported 64x96: the predictor resizes
    for name, img in (("l.png", left), ("r.png", right)):
        cv2.imwrite(str(tmp_path / name), (img[..., ::-1] * 255).round().astype(np.uint8))
    out = tmp_path / "pred"
    assert main(["predict", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--onnx", str(path),
                 "--out", str(out), "--save-numpy"]) == 0
    disp = np.load(next(out.glob("*_disp.npy")))
    assert disp.shape == (50, 80) and np.isfinite(disp).all()
    assert "note: the graph was exported at 64x96: pairs of 50x80 are resized" in capsys.readouterr().err
    assert main(["benchmark", "--onnx", str(path), "--size", "64x96", "--runs", "2", "--warmup", "0",
                 "--threads", "1"]) == 0
    row = next(line for line in capsys.readouterr().out.splitlines() if line.startswith(f"| {path} |"))
    # the PyTorch model's parameter count, recorded at export (the graph has no torch parameters),
    # and onnxruntime's own thread count, which --threads sets
    assert f"| {sum(p.numel() for p in model.parameters()):,} |" in row and "| 1 (onnxruntime) |" in row
    # a size the graph was not exported at is a failed row, not a silent omission; --max-disp refused
    out = tmp_path / "b.json"
    assert main(["benchmark", "--onnx", str(path), "--size", "64x128", "--runs", "1", "--warmup", "0",
                 "--json", str(out)]) == 1
    assert [r.get("error") for r in json.loads(out.read_text())] == ["exported at 64x96 only"]
    capsys.readouterr()
    assert main(["benchmark", "--onnx", str(path), "--size", "64x96", "--max-disp", "48"]) == 1
    assert "--max-disp cannot change an exported graph" in capsys.readouterr().err


def test_onnx_session_threads_and_memory_arena(tiny_onnx):
    _, path = tiny_onnx
    model = OnnxStereoModel(path, threads=1, memory_arena=False)
    assert model.threads == 1 and model.session.get_session_options().intra_op_num_threads == 1
    assert model.session.get_session_options().enable_cpu_mem_arena is False
    with pytest.raises(ValueError, match="batches differ"):
        model(torch.zeros(2, 3, 64, 96), torch.zeros(1, 3, 64, 96))


def test_onnx_sidecar_without_a_parameter_count_is_reported_unknown(tmp_path, tiny_onnx):
    import json
    import shutil

    from stereomamba.inference.benchmark import markdown_table, time_model

    _, path = tiny_onnx
    old = tmp_path / "old.onnx"
    shutil.copy(path, old)
    meta = json.loads(path.with_suffix(".onnx.json").read_text())
    del meta["parameters"]  # sidecars written before the count was recorded
    (tmp_path / "old.onnx.json").write_text(json.dumps(meta))
    result = time_model(OnnxStereoModel(old), "old", (64, 96), torch.device("cpu"), torch.float32, "fp32",
                        runs=1, warmup=0, progress=False)
    assert result.parameters is None and "| old | n/a |" in markdown_table([result])


def test_predict_with_onnx_scales_the_disparity_range_and_refuses_flags_it_cannot_honour(tmp_path, tiny_onnx, capsys):
    import json

    import cv2
    import numpy as np

    from conftest import make_shifted_pair
    from stereomamba.inference.outputs import png_scale_for

    model, path = tiny_onnx
    left, right = make_shifted_pair(64, 384, 4)  # 4x the exported width: disparities come back 4x larger
    for name, img in (("l.png", left), ("r.png", right)):
        cv2.imwrite(str(tmp_path / name), (img[..., ::-1] * 255).round().astype(np.uint8))
    pair = [str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--onnx", str(path)]
    out = tmp_path / "pred"
    assert main(["predict", *pair, "--out", str(out), "--device", "cpu"]) == 0
    summary = json.loads((out / "predict.json").read_text())
    full_range = model.config.max_disp * 384 / 96
    assert summary["max_disp_full_resolution"] == pytest.approx(full_range)
    assert summary["color"]["vmax"] == pytest.approx(full_range)
    assert summary["disparity_png"]["scale"] == png_scale_for(full_range * 1.25) < 256
    assert summary["device"] == "onnxruntime CPUExecutionProvider" and summary["onnx"] == str(path)
    capsys.readouterr()
    for flags, message in ((["--scale", "0.5"], "--scale does not apply"), (["--dtype", "bf16"], "--dtype"),
                           (["--max-disp", "48"], "--max-disp"), (["--model-set", "max_disp=48"], "--model-set")):
        assert main(["predict", *pair, "--out", str(tmp_path / "x"), *flags]) == 1
        assert message in capsys.readouterr().err
    import onnxruntime

    if "CUDAExecutionProvider" not in onnxruntime.get_available_providers():
        assert main(["predict", *pair, "--out", str(tmp_path / "x"), "--device", "cuda"]) == 1
        assert "no CUDAExecutionProvider" in capsys.readouterr().err


def test_export_refuses_what_would_fail_after_tracing(tmp_path, capsys, monkeypatch):
    import sys

    for opset in ("13", "99"):
        assert main(["export", "--model", "stereomamba-tiny", "--size", "64x96", "-o", str(tmp_path / "x.onnx"),
                     "--opset", opset]) == 1
        assert "--opset must be between 14" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # as if not installed
    assert main(["export", "--model", "stereomamba-tiny", "--size", "64x96", "-o", str(tmp_path / "x.onnx")]) == 1
    assert "--no-verify" in capsys.readouterr().err and not (tmp_path / "x.onnx").exists()
    monkeypatch.setitem(sys.modules, "onnx", None)
    with pytest.raises(RuntimeError, match=r"pip install 'stereomamba\[onnx\]'"):
        export_onnx(sm.create_model("stereomamba-tiny"), tmp_path / "y.onnx", 64, 96)


def test_evaluate_runs_an_onnx_file_like_its_pytorch_model(tmp_path, tiny_onnx):
    import json

    from stereomamba.data import build_dataset
    from stereomamba.inference.evaluation import EvalOptions, evaluate
    from stereomamba.inference.predictor import Predictor

    model, path = tiny_onnx
    options = ["--dataset-option", "height=64", "--dataset-option", "width=96", "--dataset-option", "length=2",
               "--dataset-option", "max_disp=20"]
    out = tmp_path / "eval"
    assert main(["evaluate", "--onnx", str(path), "--device", "cpu", "--dataset", "synthetic", *options,
                 "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["onnx"] == str(path) and summary["device"] == "onnxruntime CPUExecutionProvider"
    dataset = build_dataset("synthetic", None, height=64, width=96, length=2, max_disp=20)
    _, reference = evaluate(Predictor(model, device="cpu"), dataset, EvalOptions("disparity"), progress=False)
    assert summary["overall"]["epe"] == pytest.approx(reference["overall"]["epe"], abs=1e-3)


def test_evaluate_refuses_flags_an_onnx_graph_cannot_honour_before_any_model_runs(tmp_path, tiny_onnx, capsys):
    _, path = tiny_onnx
    out = tmp_path / "eval"
    # the PyTorch model named first would be evaluated completely before the ONNX target failed
    assert main(["evaluate", "--model", "sgbm", "--onnx", str(path), "--max-disp", "16", "--dataset", "synthetic",
                 "--dataset-option", "length=1", "--dataset-option", "height=64", "--dataset-option", "width=96",
                 "--out", str(out)]) == 1
    assert "--max-disp cannot change an exported graph" in capsys.readouterr().err
    assert not out.exists()
