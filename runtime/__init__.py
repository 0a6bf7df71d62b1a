"""evconv: incremental CNN inference on event-camera streams.

    import evconv
    sess = evconv.InferenceSession("model.onnx")
    outputs = sess.run(None, {"input": x})
    report = evconv.compare_with_onnxruntime("model.onnx", {"input": x})
    inc = evconv.IncrementalSession("model.onnx", threshold=0.1)

Layers, each importing only from those before it: errors, ir, tiles, rules
(the vocabulary); executors.numpy_ref (the dense specification); passes
(constant and BatchNorm folding, sparsifiers); importers (ONNX -> IR); cost,
planner, executors (incremental); session, incremental, validation (the API);
tools (the CLI). The names below load on first use, so `import evconv.ir`
does not load onnx.
"""
from importlib import import_module

_EXPORTS = {
    "EvconvError": "errors", "errors": None,
    "load_model": "importers", "supported_ops": "importers",
    "InferenceSession": "session", "compare_with_onnxruntime": "session", "error_stats": "session",
    "random_feeds": "session", "IncrementalSession": "incremental",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'evconv' has no attribute '{name}'")
    module = import_module(f".{_EXPORTS[name] or name}", __name__)
    return module if _EXPORTS[name] is None else getattr(module, name)
