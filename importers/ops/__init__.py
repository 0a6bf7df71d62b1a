"""ONNX op handlers, one family a module; importing this package registers them all."""
from . import constants, conv, elementwise, layout, norm, pool  # noqa: F401
