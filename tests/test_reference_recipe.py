"""The recipe reproduces the check values printed in reference_io/README.md."""

from __future__ import annotations

import numpy as np
import pytest

from reference_recipe import read_tsv, recipe_value

CHECKS = [
    ("feature_extractor.patch_embed.0.weight", (96, 3, 4, 4), [0.01760184, 0.1531398, -0.1204676], 19.1714187),
    ("feature_extractor.layers.0.blocks.0.op.A_logs", (768, 16), [2.679979, 1.754504, 1.504035], 24004.0669),
    ("feature_extractor.layers.0.blocks.0.op.dt_projs_bias", (4, 192), [0.07779666, -0.09108727, -0.02780818],
     -2.81793039),
    ("CrossAttn.cross_attn.dt_bias", (16,), [0.08904192, -0.04784832, 0.1303577], 0.284515399),
    ("CrossAttn.cross_attn.norm.weight", (256,), [0.978905, 0.9456199, 0.8353502], 256.743201),
    ("disparity_head.classif3.2.weight", (1, 32, 3, 3, 3), [0.04564323, -0.009294515, 0.01725086], -0.567102922),
]


@pytest.mark.parametrize("key,shape,first,total", CHECKS)
def test_recipe_check_values(key, shape, first, total):
    v = recipe_value(key, shape)
    assert v.dtype == np.float32 and v.shape == shape
    np.testing.assert_allclose(v.reshape(-1)[:3], first, rtol=1e-6)
    assert abs(float(v.astype(np.float64).sum()) - total) <= 1e-6 * max(1.0, abs(total)) + 1e-5


def test_tsv_entry_counts(reference_io):
    counts = {"state_dict_A_a39a3ee.tsv": 519, "state_dict_B0_55ddd4a.tsv": 485, "state_dict_B_09493f6.tsv": 483,
              "state_dict_gwcnet-g_0987074.tsv": 526, "state_dict_gwcnet-gc_0987074.tsv": 533}
    for name, n in counts.items():
        assert len(read_tsv(reference_io / name)) == n
