"""stereomamba: StereoMamba stereo disparity in pure PyTorch."""

from __future__ import annotations

__version__ = "0.1.0"

from .checkpoint import load_model, save_model
from .config import ExperimentConfig, ModelConfig
from .registry import create_model, list_models

__all__ = [
    "ExperimentConfig",
    "ModelConfig",
    "__version__",
    "create_model",
    "from_official_state_dict",
    "list_models",
    "load_model",
    "save_model",
]


def from_official_state_dict(state_dict, layout: str, **overrides):  # type: ignore[no-untyped-def]
    """Build our model from one of the authors' state dicts (see :mod:`stereomamba.models.convert`)."""
    from .models.convert import from_official_state_dict as _convert

    return _convert(state_dict, layout, **overrides)
