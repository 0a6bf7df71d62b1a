"""Front ends that turn exported models into the evconv IR."""
from .onnx_model import OnnxModel, load_model
from .registry import supported_ops

__all__ = ["OnnxModel", "load_model", "supported_ops"]
