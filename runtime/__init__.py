"""evconv: incremental CNN inference on event-camera streams.

    import runtime as evconv
    sess = evconv.InferenceSession("model.onnx")
    outputs = sess.run(None, {"input": x})
    report = evconv.compare_with_onnxruntime("model.onnx", {"input": x})
"""
from importers import load_model
from importers import supported_ops as importers_supported_ops

from . import errors

from .errors import EvconvError
from .session import InferenceSession, compare_with_onnxruntime, error_stats, random_feeds

__all__ = ["EvconvError", "errors", "importers_supported_ops", "InferenceSession", "compare_with_onnxruntime", "error_stats", "load_model", "random_feeds"]
