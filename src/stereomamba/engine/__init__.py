"""Training engine: ``Trainer`` (new / resume / fit), experiment loading, checkpoints of a run."""

from .experiment import build_model, load_experiment, resolve_experiment
from .trainer import NonFiniteLossError, RunExistsError, Trainer, train

__all__ = ["NonFiniteLossError", "RunExistsError", "Trainer", "build_model", "load_experiment", "resolve_experiment", "train"]
