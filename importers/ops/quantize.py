"""QuantizeLinear and DequantizeLinear, as a QDQ model (onnxruntime's quantize_static, a QAT export) has them.

Both become elementwise ops whose scale and zero point are constants broadcast against the input
(per tensor, per axis, or per block of `block_size` along the axis); on constants (a quantized weight or
bias) they fold away at import, on the stream they run as unary ops: their increments are differences of
integers, exact under wrap-around, so a Quantize -> Dequantize pair runs exactly at t_p 0.
"""
from __future__ import annotations

import numpy as np
import onnx

from ..registry import handler
from .common import axis_of

QUANTIZED = tuple(np.dtype(t) for t in (np.int8, np.uint8, np.int16, np.uint16))


@handler("QuantizeLinear", since=10)
def quantize_linear(node, ctx):
    a = ctx.attrs(node)
    if a.get("precision", 0) not in (0, onnx.TensorProto.FLOAT):
        ctx.fail(node, f"precision {onnx.TensorProto.DataType.Name(a['precision'])}; supported: FLOAT (the default)")
    default = a.get("output_dtype") or onnx.TensorProto.UINT8
    scale, zero = _broadcast_parameters(node, ctx, a, onnx.helper.tensor_dtype_to_np_dtype(default))
    return [{scale[0]: scale[1], zero[0]: zero[1]}, ctx.ir(node, "QuantizeLinear", [node.input[0], scale[0], zero[0]])]


@handler("DequantizeLinear", since=10)
def dequantize_linear(node, ctx):
    a = ctx.attrs(node)
    input_type = ctx.dtype(node.input[0])
    if input_type not in QUANTIZED + (np.dtype(np.int32),):
        ctx.fail(node, f"dequantizes {input_type}; supported: int8, uint8, int16, uint16, int32")
    scale, zero = _broadcast_parameters(node, ctx, a, input_type)
    output = a.get("output_dtype") or onnx.helper.np_dtype_to_tensor_dtype(scale[1].dtype)
    if output != onnx.TensorProto.FLOAT:
        ctx.fail(node, f"outputs {onnx.TensorProto.DataType.Name(output)}; supported: FLOAT")
    return [{scale[0]: scale[1], zero[0]: zero[1]}, ctx.ir(node, "DequantizeLinear", [node.input[0], scale[0], zero[0]])]


def _broadcast_parameters(node, ctx, attrs, default_type) -> tuple:
    """(name, array) of the scale and of the zero point, shaped to broadcast against the input."""
    scale = ctx.need_const(node, 1, "scale")
    zero = ctx.optional_const(node, 2, "zero point")
    zero = np.zeros(scale.shape, default_type) if zero is None else zero
    if np.dtype(zero.dtype) not in QUANTIZED + (np.dtype(np.int32),):
        ctx.fail(node, f"quantizes to {zero.dtype}; supported: int8, uint8, int16, uint16")
    if scale.dtype != np.float32:
        ctx.fail(node, f"its scale is {scale.dtype}; supported: float32")
    shape = ctx.shape(node.input[0])
    axis, block = axis_of(attrs.get("axis", 1), len(shape)), attrs.get("block_size", 0)
    if scale.ndim == 0 or scale.size == 1 and not block:
        return (f"{node.output[0]}__scale", scale.reshape(())), (f"{node.output[0]}__zero_point", zero.reshape(()))
    if not 0 <= axis < len(shape):
        ctx.fail(node, f"axis {attrs.get('axis', 1)} is out of range for its input of shape {shape}")
    if block:
        if scale.ndim != len(shape):
            ctx.fail(node, f"its blocked scale has shape {scale.shape}; expected rank {len(shape)}, as the input {shape}")
        spread = [np.repeat(p, block, axis=axis).take(range(shape[axis]), axis=axis) for p in (scale, zero)]
    else:
        if scale.shape != (shape[axis],):
            ctx.fail(node, f"its scale has shape {scale.shape}; expected ({shape[axis]},), one per index of axis {axis}")
        aligned = (1,) * axis + (-1,) + (1,) * (len(shape) - axis - 1)
        spread = [p.reshape(aligned) for p in (scale, zero)]
    return (f"{node.output[0]}__scale", spread[0]), (f"{node.output[0]}__zero_point", spread[1])
