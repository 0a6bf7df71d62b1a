"""ONNX op handlers, one family a module; importing this package registers them all."""
from . import constants, conv, elementwise, layout, logic, norm, pool, quantize, recurrent  # noqa: F401
