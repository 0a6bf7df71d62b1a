"""QuantizeLinear and DequantizeLinear, as a QDQ model (onnxruntime's quantize_static, a QAT export) has them;
the operator-format ops (QLinearConv, QLinearMatMul, ConvInteger, MatMulInteger: a QOperator model, a
TFLite int8 model converted) lowered into them around a float Conv or MatMul.

Both become elementwise ops whose scale and zero point are constants broadcast against the input
(per tensor, per axis, or per block of `block_size` along the axis); on constants (a quantized weight or
bias) they fold away at import, on the stream they run as unary ops: their increments are differences of
integers, exact under wrap-around, so a Quantize -> Dequantize pair runs exactly at t_p 0.
"""
from __future__ import annotations

import numpy as np
import onnx

from ...passes import fold_constant
from ..registry import handler, lookup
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


@handler("QLinearConv", since=10)
def qlinear_conv(node, ctx):
    """x dequantized, a float Conv on the dequantized weights and bias (scale x_scale * w_scale), y quantized:
    onnxruntime's integer sums up to float32's rounding of them (a quantum apart at a rounding edge, rarely)."""
    x, x_scale, x_zero, w, w_scale, w_zero, y_scale, y_zero = node.input[:8]
    bias = node.input[8] if len(node.input) > 8 else ""
    x_f, w_f, b_f, y_f = (f"{node.output[0]}__{part}" for part in ("x", "w", "b", "y"))
    steps = [_step(node, "DequantizeLinear", [x, x_scale, x_zero], x_f, "dequantize_x"),
             _step(node, "DequantizeLinear", [w, w_scale, w_zero], w_f, "dequantize_w", axis=0)]
    if bias:
        scale = f"{node.output[0]}__b_scale"
        ctx.constants[scale] = (ctx.need_const(node, 1, "x_scale") * ctx.need_const(node, 4, "w_scale")).astype(np.float32)
        steps.append(_step(node, "DequantizeLinear", [bias, scale], b_f, "dequantize_b", axis=0))
    conv_node = onnx.helper.make_node("Conv", [x_f, w_f] + ([b_f] if bias else []), [y_f], name=node.name,
                                      **ctx.attrs(node))
    return _lowered(node, ctx, steps, conv_node, [_step(node, "QuantizeLinear", [y_f, y_scale, y_zero], node.output[0],
                                                        "quantize")])


@handler("QLinearMatMul", since=10)
def qlinear_matmul(node, ctx):
    """Both operands dequantized (b's scale per column), a float MatMul, y quantized."""
    a, a_scale, a_zero, b, b_scale, b_zero, y_scale, y_zero = node.input[:8]
    a_f, b_f, y_f = (f"{node.output[0]}__{part}" for part in ("a", "b", "y"))
    steps = [_step(node, "DequantizeLinear", [a, a_scale, a_zero], a_f, "dequantize_a", axis=-2),
             _step(node, "DequantizeLinear", [b, b_scale, b_zero], b_f, "dequantize_b", axis=-1)]
    return _lowered(node, ctx, steps, onnx.helper.make_node("MatMul", [a_f, b_f], [y_f], name=node.name),
                    [_step(node, "QuantizeLinear", [y_f, y_scale, y_zero], node.output[0], "quantize")])


@handler("ConvInteger", since=10)
def conv_integer(node, ctx):
    """(x - x_zero) * (w - w_zero) summed in float32, cast to int32: exact while the sums stay below 2^24."""
    x_f, w_f, y_f = (f"{node.output[0]}__{part}" for part in ("x", "w", "y"))
    steps = [_integer_step(node, ctx, 0, x_f, "x"), _integer_step(node, ctx, 1, w_f, "w", axis=0)]
    conv_node = onnx.helper.make_node("Conv", [x_f, w_f], [y_f], name=node.name, **ctx.attrs(node))
    return _lowered(node, ctx, steps, conv_node, [_step(node, "Cast", [y_f], node.output[0], "cast",
                                                        to=onnx.TensorProto.INT32)])


@handler("MatMulInteger", since=10)
def matmul_integer(node, ctx):
    """(a - a_zero) @ (b - b_zero) in float32 (b's zero point per column), cast to int32."""
    a_f, b_f, y_f = (f"{node.output[0]}__{part}" for part in ("a", "b", "y"))
    steps = [_integer_step(node, ctx, 0, a_f, "a", axis=-2), _integer_step(node, ctx, 1, b_f, "b", axis=-1)]
    return _lowered(node, ctx, steps, onnx.helper.make_node("MatMul", [a_f, b_f], [y_f], name=node.name),
                    [_step(node, "Cast", [y_f], node.output[0], "cast", to=onnx.TensorProto.INT32)])


def _step(node, op: str, inputs: list, output: str, part: str, **attrs) -> onnx.NodeProto:
    return onnx.helper.make_node(op, inputs, [output], name=f"{node.name}__{part}", **attrs)


def _integer_step(node, ctx, index: int, out: str, part: str, axis: int = 1) -> onnx.NodeProto:
    """Input `index` less its zero point (input index + 2) as float32: a DequantizeLinear of scale 1 (its
    zero point one per index of `axis` where it has several)."""
    zero = node.input[index + 2] if len(node.input) > index + 2 else ""
    zero_point = ctx.optional_const(node, index + 2, f"{part}_zero_point")
    one = f"{out}__one"
    ctx.constants[one] = np.ones(() if zero_point is None else zero_point.shape, np.float32)
    return _step(node, "DequantizeLinear", [node.input[index], one] + ([zero] if zero else []), out,
                 f"subtract_{part}_zero", axis=axis)


def _lowered(node, ctx, before: list, op_node: onnx.NodeProto, after: list) -> list:
    """The IR of the lowered steps in turn (DequantizeLinear, QuantizeLinear, Cast by their handlers, the
    float op by its own), each step's outputs typed for the next; a step on constants (the weights, the
    bias) folded at once, so the float op finds its weights constant."""
    items = []
    for step in before + [op_node] + after:
        for out in step.output:
            if out not in ctx.types:
                ctx.types[out] = (ctx.shape(node.output[0]) if step is op_node else ctx.shape(step.input[0]),
                                  np.dtype(np.float32))
        result = lookup(step.op_type, "", ctx.opset)(step, ctx)
        for item in result if isinstance(result, list) else [result]:
            if isinstance(item, dict):
                ctx.constants.update(item)
            elif not fold_constant(item, ctx.constants):
                items.append(item)
    return items
