"""Exceptions with one-line messages that say what was expected.

Every error a user can cause (a bad file, an unsupported op, a wrong feed)
raises a subclass of EvconvError; the CLI prints its message and exits 2.
"""


class EvconvError(Exception):
    """Base class of every error evconv raises on bad input."""


class ModelLoadError(EvconvError):
    """The file is missing, not ONNX, truncated or fails onnx's checker."""


class UnsupportedOpError(EvconvError):
    """A node's op (or one of its attribute values) has no handler."""

    def __init__(self, node_name, op_type, domain, opset, supported, detail=""):
        self.node_name, self.op_type, self.opset = node_name, op_type, opset
        where = f"node '{node_name}' ({domain or 'ai.onnx'}::{op_type}, opset {opset})"
        if detail:
            msg = f"{where}: {detail}"
        else:
            msg = f"{where} is not supported; supported ops: {', '.join(supported)}"
        super().__init__(msg)


class IncrementalOpError(EvconvError):
    """A node the dense executors run but the increment rules cannot (a boolean computed from the stream)."""


class GraphError(EvconvError):
    """The graph is malformed: an undefined value, a value defined twice, a cycle."""


class UndefinedValueError(GraphError):
    """A node reads a value that nothing defines (e.g. a missing initializer)."""


class GraphCycleError(GraphError):
    """The nodes cannot be ordered: some depend on each other."""


class ShapeError(EvconvError):
    """A shape is unknown after binding, or dims are left symbolic."""


class ShapeInferenceError(ShapeError):
    """onnx's shape inference refuses the model at the input shapes given (two branches that disagree)."""


class SymbolicDimsError(ShapeError):
    """An input's shape has symbolic dims and no concrete shape was given for it."""

    def __init__(self, name: str, shape: tuple):
        self.name, self.shape = name, tuple(shape)
        dims = ", ".join(str(d) for d in shape)
        super().__init__(f"input '{name}' has symbolic dims [{dims}]: give its concrete shape")


class FeedError(EvconvError):
    """A feed passed to run() does not match the model's inputs."""


class FeedNameError(FeedError):
    pass


class FeedShapeError(FeedError):
    pass


class FeedDtypeError(FeedError):
    pass


class FeedValueError(FeedError):
    """A feed holds NaN or Inf: one such value would poison the incremental state until a reset."""


class StreamError(EvconvError, ValueError):
    """An event stream cannot be encoded as asked (unknown encoding, bad window or step)."""
