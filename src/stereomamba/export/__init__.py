"""Export of the pure-PyTorch models (ONNX, and from there TensorRT)."""

from .onnx import OnnxStereoModel, export_onnx, providers_for

__all__ = ["OnnxStereoModel", "export_onnx", "providers_for"]
