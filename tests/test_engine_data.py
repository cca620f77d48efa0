"""Sample order, DDP sharding and per-sample augmentation of the training engine."""

from __future__ import annotations

import pytest
import torch

from stereomamba.engine import resolve_experiment
from stereomamba.engine.data import EpochOrder, TrainView


def test_order_is_a_permutation_split_into_global_batches() -> None:
    order = EpochOrder(num_samples=10, global_batch=3, world_size=1, seed=5)
    assert order.steps_per_epoch == 3  # the incomplete last batch is dropped
    batches = order.local_batches(epoch=0, rank=0)
    flat = [i for b in batches for i in b]
    assert len(flat) == 9 and len(set(flat)) == 9 and set(flat) <= set(range(10))
    assert order.permutation(0).tolist() != order.permutation(1).tolist()  # reshuffled every epoch


def test_ranks_take_their_part_of_the_single_process_global_batch() -> None:
    single = EpochOrder(12, global_batch=4, world_size=1, seed=3).local_batches(2, rank=0)
    two = EpochOrder(12, global_batch=4, world_size=2, seed=3)
    rank0, rank1 = two.local_batches(2, rank=0), two.local_batches(2, rank=1)
    for glob, a, b in zip(single, rank0, rank1):
        assert a + b == glob


def test_resuming_inside_an_epoch_continues_the_same_order() -> None:
    order = EpochOrder(20, global_batch=2, world_size=1, seed=1)
    assert order.local_batches(1, 0, start_step=4) == order.local_batches(1, 0)[4:]


@pytest.mark.parametrize(("n", "batch", "world", "message"), [
    (10, 3, 2, "not divisible"), (2, 4, 1, "fewer than one global batch"), (5, 0, 1, ">= 1")])
def test_bad_batch_settings_are_refused(n: int, batch: int, world: int, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        EpochOrder(n, batch, world, seed=0)


class _Ramp(torch.utils.data.Dataset):
    """A 3x8x10 image whose pixel (y, x) holds 10*y + x, to locate crops exactly."""

    def __len__(self) -> int:
        return 4

    def __getitem__(self, i: int) -> dict:
        grid = torch.arange(80, dtype=torch.float32).view(8, 10) / 100
        return {"left": grid.expand(3, 8, 10).clone(), "right": grid.expand(3, 8, 10).clone() * 0.5,
                "disparity": grid * 100, "valid": grid * 100 != 33, "name": f"ramp{i}"}


def _view(**data: object) -> TrainView:
    cfg = resolve_experiment({"data": {"crop_size": [4, 6], **data},
                              "model": {"mean": [0.0, 0.0, 0.0], "std": [1.0, 1.0, 1.0]}})
    return TrainView(_Ramp(), cfg, seed=7)


def test_crop_cuts_all_maps_at_the_same_place_and_zeroes_invalid_pixels() -> None:
    view = _view(color_augment=False)
    for key in [(0, 0), (1, 0), (1, 3)]:
        s = view[key]
        assert s["left"].shape == (3, 4, 6) and s["disparity"].shape == (4, 6)
        top_left = round(float(s["left"][0, 0, 0]) * 100)
        y, x = divmod(top_left, 10)
        expected = torch.arange(80, dtype=torch.float32).view(8, 10)[y:y + 4, x:x + 6]
        expected = torch.where(expected == 33, torch.zeros_like(expected), expected)
        assert torch.allclose(s["disparity"], expected)
        assert torch.allclose(s["right"], s["raw_left"] * 0.5)


def test_augmentation_depends_only_on_epoch_and_index() -> None:
    view = _view()
    a, b = view[(2, 5)], view[(2, 5)]
    assert torch.equal(a["left"], b["left"]) and torch.equal(a["right"], b["right"])
    c = view[(2, 6)]
    assert not torch.equal(a["left"], c["left"])  # a new epoch draws a new crop / jitter


def test_data_mix_adds_datasets_to_the_training_set_only(tmp_path) -> None:
    import numpy as np

    from stereomamba.data.io import write_image, write_pfm
    from stereomamba.engine.data import build_datasets

    for i in range(3):
        for side in ("left", "right"):
            write_image(tmp_path / "own" / side / f"{i}.png", np.full((40, 72, 3), 0.1 * i))
        write_pfm(tmp_path / "own" / "disparity" / f"{i}.pfm", np.full((40, 72), 5.0 + i, np.float32))
    base = {"model_name": "stereomamba-tiny",
            "data": {"synthetic_train_size": 4, "synthetic_val_size": 2, "synthetic_max_disp": 40}}
    mixed = resolve_experiment(base, [f"data.mix=[{{dataset: folder, root: {tmp_path / 'own'}, split: null, repeat: 2}}, "
                                      "{dataset: synthetic, options: {length: 3, seed: 9}}]"])
    train, val = build_datasets(mixed)
    assert len(train) == 4 + 2 * 3 + 3 and len(val) == 2
    assert float(train[4]["disparity"][0, 0]) == 5.0 and float(train[9]["disparity"][0, 0]) == 7.0
    assert train[10]["name"] == "synthetic_s9_000000"
    for bad, message in (("{root: x}", "dataset required"), ("{dataset: folder, root: x, weight: 2}", "got dataset, root, weight"),
                         ("{dataset: synthetic, repeat: 0}", r"repeat must be an integer >= 1"),
                         ("{dataset: folder}", "needs a root"),
                         # by default a mixed-in synthetic set takes train.seed: the training set's scenes again
                         ("{dataset: synthetic}", r"the training set and data.mix\[0\] .* same seed 0"),
                         ("{dataset: synthetic, options: {seed: 1000003}}", r"data.mix\[0\] and the validation set")):
        with pytest.raises(ValueError, match=message):
            build_datasets(resolve_experiment(base, [f"data.mix=[{bad}]"]))


def test_an_error_in_a_loader_worker_does_not_hang_the_exit(tmp_path):
    # multiprocessing ends leftover workers with SIGTERM at exit: a worker that ignored it would
    # hang the process after an error (the trainer's stop signals must not change that)
    import subprocess
    import sys

    script = tmp_path / "bad_loader.py"
    script.write_text(
        "import sys\n"
        "from torch.utils.data import Dataset\n"
        "from stereomamba.engine.data import make_loader\n"
        "class Bad(Dataset):\n"
        "    seed = 0\n"
        "    def __len__(self): return 8\n"
        "    def __getitem__(self, i):\n"
        "        if i[0] == 3: raise ValueError('corrupt file')\n"
        "        return i[0]\n"
        "def run():\n"
        "    try:\n"
        "        for _ in make_loader(Bad(), [[i] for i in range(8)], 0, num_workers=2): pass\n"
        "    except ValueError:\n"
        "        return 1\n"
        "sys.exit(run())\n")
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1, proc.stderr[-2000:]


def test_dataset_options_reach_the_synthetic_training_and_validation_sets() -> None:
    from stereomamba.engine.data import build_datasets

    base = {"model_name": "stereomamba-tiny",
            "data": {"synthetic_train_size": 2, "synthetic_val_size": 2, "synthetic_max_disp": 40}}
    near = resolve_experiment(base, ["data.dataset_options={distribution: near, min_disp: 30, photometric: false}"])
    for part in build_datasets(near):
        assert (part.distribution, part.min_disp, part.photometric) == ("near", 30, False)
        assert float(part[0]["disparity"].min()) >= 30 - 0.01
    with pytest.raises(ValueError, match="bogus"):  # a misspelt option is named, not ignored
        build_datasets(resolve_experiment(base, ["data.dataset_options={bogus: 1}"]))
    with pytest.raises(ValueError, match="seed of the synthetic set come from train.seed"):
        build_datasets(resolve_experiment(base, ["data.dataset_options={seed: 3}"]))


def test_a_synthetic_range_beyond_the_model_range_is_a_warning() -> None:
    from stereomamba.engine.data import build_datasets

    cfg = resolve_experiment({"model_name": "stereomamba-tiny", "data": {"synthetic_train_size": 2,
                                                                         "synthetic_val_size": 2}})
    assert cfg.model.max_disp == 64 and cfg.data.synthetic_max_disp == 96
    with pytest.warns(UserWarning) as caught:
        build_datasets(cfg)
    assert [str(w.message)[:90] for w in caught] == [  # one warning for both sets
        "synthetic disparities of the training set (up to 96 px), the validation set (up to 96 px) "]


def test_train_view_normalises_with_the_config_statistics() -> None:
    from stereomamba.data.synthetic import SyntheticStereo

    cfg = resolve_experiment({"model_name": "stereomamba-tiny", "model": {"mean": "scared", "std": "scared"},
                              "data": {"crop_size": [32, 64], "color_augment": False}})
    raw = SyntheticStereo(height=48, width=80, length=1, max_disp=30)
    sample = TrainView(raw, cfg, seed=0)[0]
    mean = torch.tensor(cfg.model.mean).view(3, 1, 1)
    std = torch.tensor(cfg.model.std).view(3, 1, 1)
    assert not torch.allclose(mean, torch.zeros(3, 1, 1))
    assert torch.allclose(sample["left"] * std + mean, sample["raw_left"], atol=1e-6)
