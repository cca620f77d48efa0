"""The bundled default model: a small StereoMamba trained on procedural pairs only.

``default`` selects it anywhere a model name is accepted; ``create_model("default",
pretrained=True)`` (or ``--model default`` on the command line) loads its weights from the
package (``stereomamba/weights/default``). How it was trained: ``configs/default-weights.yaml``
and the ``training_log.jsonl`` stored beside the weights.
"""

from __future__ import annotations

from pathlib import Path

from ..checkpoint import CONFIG_NAME, read_config
from ..registry import ModelEntry, register_model
from .stereomamba import TINY, build_stereomamba

DEFAULT_WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights" / "default"


def _default_config():  # type: ignore[no-untyped-def]
    # the architecture is whatever the bundled weights were trained with
    if (DEFAULT_WEIGHTS_DIR / CONFIG_NAME).is_file():
        return read_config(DEFAULT_WEIGHTS_DIR)[0]
    return TINY


register_model(ModelEntry(
    "default", build_stereomamba, _default_config(), size_multiple=32, pretrained_dir=DEFAULT_WEIGHTS_DIR,
    description="bundled weights: stereomamba-tiny trained on procedural stereo on a CPU (see `stereomamba demo`)"))
