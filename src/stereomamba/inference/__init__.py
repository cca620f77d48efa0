"""Inference core (Predictor), input sources, output writers, evaluation loop and benchmark harness."""

from .predictor import Predictor, load_model_for_inference, resolve_device, resolve_dtype

__all__ = ["Predictor", "load_model_for_inference", "resolve_device", "resolve_dtype"]
