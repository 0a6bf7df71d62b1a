"""Ops that import as constants or aliases: Constant, ConstantOfShape, Shape, Identity, Dropout."""
from __future__ import annotations

import numpy as np
from onnx import numpy_helper

from ..context import Alias
from ..registry import handler


@handler("Constant")
def constant(node, ctx):
    a = ctx.attrs(node)
    if "value" in a:
        value = numpy_helper.to_array(a["value"])
    elif "value_float" in a or "value_int" in a:
        value = np.array(a.get("value_float", a.get("value_int")), np.float32 if "value_float" in a else np.int64)
    elif "value_floats" in a or "value_ints" in a:
        value = np.array(a.get("value_floats", a.get("value_ints")), np.float32 if "value_floats" in a else np.int64)
    else:
        ctx.fail(node, f"Constant with attribute(s) {sorted(a)} is not supported (value, value_float(s), value_int(s))")
    return {node.output[0]: value}


@handler("ConstantOfShape")
def constant_of_shape(node, ctx):
    shape = ctx.need_const(node, 0, "shape")
    fill = ctx.attrs(node).get("value")
    fill = np.zeros(1, np.float32) if fill is None else numpy_helper.to_array(fill)
    return {node.output[0]: np.full(tuple(int(d) for d in shape), fill.reshape(-1)[0], fill.dtype)}


@handler("Shape")
def shape(node, ctx):
    a = ctx.attrs(node)
    dims = ctx.shape(node.input[0])[a.get("start", 0) : a.get("end")]
    return {node.output[0]: np.array(dims, np.int64)}


@handler("Size")
def size(node, ctx):
    return {node.output[0]: np.array(np.prod(ctx.shape(node.input[0]), dtype=np.int64))}


@handler("Identity")
def identity(node, ctx):
    return Alias(node.input[0])


@handler("Dropout")
def dropout(node, ctx):
    if ctx.attrs(node).get("training_mode") or (len(node.input) > 2 and ctx.const(node.input[2]) is not None
                                                 and bool(ctx.const(node.input[2]))):
        ctx.fail(node, "training_mode=True is not supported (inference only)")
    if len(node.output) > 1 and node.output[1]:  # the mask is all ones at inference
        return [Alias(node.input[0]), {node.output[1]: np.ones(ctx.shape(node.input[0]), bool)}]
    return Alias(node.input[0])
