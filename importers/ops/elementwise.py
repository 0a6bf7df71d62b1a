"""Elementwise ops: arithmetic on two or more operands, and unary activations."""
from __future__ import annotations

import numpy as np
import onnx

from ..registry import handler


def _legacy_broadcast(node, ctx):
    """Opsets < 7 align B to A at `axis`; numpy aligns at the end. Reshape B to match."""
    a = ctx.attrs(node)
    if not a.get("broadcast") or "axis" not in a:
        return [ctx.ir(node, node.op_type)]
    rank_a, b = len(ctx.shape(node.input[0])), node.input[1]
    b_shape = ctx.shape(b)
    aligned = tuple(b_shape) + (1,) * (rank_a - a["axis"] - len(b_shape))
    name = f"{b}__aligned_{node.name}"
    if ctx.const(b) is not None:
        return [{name: ctx.const(b).reshape(aligned)}, ctx.ir(node, node.op_type, [node.input[0], name])]
    ctx.types[name] = (aligned, ctx.dtype(b))
    reshape = ctx.ir(node, "Reshape", [b], dict(shape=aligned), [name])
    reshape.name = name
    return [reshape, ctx.ir(node, node.op_type, [node.input[0], name])]


@handler("Add", "Sub", "Mul", "Div")
def binary_legacy(node, ctx):
    return _legacy_broadcast(node, ctx)


@handler("Add", "Sub", "Mul", "Div", since=7)
def binary(node, ctx):
    return ctx.ir(node, node.op_type)


@handler("Sum", "Max", "Min", "Neg", "Relu", "Sigmoid", "Tanh", "Softsign", "Softplus", "HardSwish", "Exp", "Abs", "Sqrt",
         "Erf", "Mish", "Log", "Reciprocal", "Floor", "Ceil", "Round", "Sign", "Sin", "Cos", "Tan", "Asin", "Acos",
         "Atan", "Sinh", "Cosh", "Asinh", "Acosh", "Atanh")
def plain(node, ctx):
    return ctx.ir(node, node.op_type)


UNARY_DEFAULTS = {
    "LeakyRelu": {"alpha": 0.01},
    "Elu": {"alpha": 1.0},
    "Celu": {"alpha": 1.0},
    "ThresholdedRelu": {"alpha": 1.0},
    "Selu": {"alpha": 1.67326319217681884765625, "gamma": 1.05070102214813232421875},
    "HardSigmoid": {"alpha": 0.2, "beta": 0.5},
    "Shrink": {"lambd": 0.5, "bias": 0.0},
    "Swish": {"alpha": 1.0},
}


@handler(*UNARY_DEFAULTS)
def with_attributes(node, ctx):
    given = ctx.attrs(node)
    attrs = {k: float(given.get(k, v)) for k, v in UNARY_DEFAULTS[node.op_type].items()}
    return ctx.ir(node, node.op_type, attrs=attrs)


@handler("Mean", since=6)
def mean(node, ctx):
    """The Sum of its inputs times 1/n: a linear op the rules already know."""
    total, factor = f"{node.output[0]}__sum", f"{node.output[0]}__one_over_n"
    ctx.types[total] = ctx.types.get(node.output[0], (None, np.dtype(np.float32)))
    return [{factor: np.array(1 / len(node.input), np.float32)},
            ctx.ir(node, "Sum", outputs=[total]), ctx.ir(node, "Mul", [total, factor])]


@handler("Gelu")
def gelu(node, ctx):
    approximate = ctx.attrs(node).get("approximate", "none")
    if approximate not in ("none", "tanh"):
        ctx.fail(node, f"approximate '{approximate}'; supported: none, tanh")
    return ctx.ir(node, "Gelu", attrs=dict(approximate=approximate))


@handler("PRelu")
def prelu(node, ctx):
    slope = ctx.need_const(node, 1, "slope")
    rank = len(ctx.shape(node.input[0]))
    if ctx.opset < 7 and slope.ndim == 1 and rank > 2:
        # before opset 7 a 1-D slope is per channel
        name = f"{node.input[1]}__per_channel"
        return [{name: slope.reshape((-1,) + (1,) * (rank - 2))}, ctx.ir(node, "PRelu", [node.input[0], name])]
    return ctx.ir(node, "PRelu")


@handler("Pow")
def pow_(node, ctx):
    return ctx.ir(node, "Pow")



@handler("Clip")
def clip_attrs(node, ctx):
    a = ctx.attrs(node)
    return ctx.ir(node, "Clip", attrs=dict(min=a.get("min", -np.inf), max=a.get("max", np.inf)))


@handler("Clip", since=11)
def clip(node, ctx):
    """Constant bounds: one unary Clip; a bound from the stream (torch.clamp(x, min=x.mean())): Max then Min."""
    x, lo, hi = (list(node.input) + ["", ""])[:3]
    if any(bound and ctx.const(bound) is None for bound in (lo, hi)):
        if not (lo and hi):
            return ctx.ir(node, "Max" if lo else "Min", [x, lo or hi], outputs=node.output[:1])
        at_least = ctx.ir(node, "Max", [x, lo], outputs=[f"{node.output[0]}__at_least"])
        at_least.name = f"{node.name}__max"
        return [at_least, ctx.ir(node, "Min", [at_least.outputs[0], hi], outputs=node.output[:1])]
    lo = ctx.optional_const(node, 1, "min")
    hi = ctx.optional_const(node, 2, "max")
    attrs = dict(min=-np.inf if lo is None else lo.item(), max=np.inf if hi is None else hi.item())
    return ctx.ir(node, "Clip", [node.input[0]], attrs)


@handler("Cast")
def cast(node, ctx):
    to = ctx.attrs(node)["to"]
    return ctx.ir(node, "Cast", attrs=dict(to=_cast_target(node, ctx, to)))


@handler("CastLike", since=15)
def cast_like(node, ctx):
    to = onnx.helper.np_dtype_to_tensor_dtype(ctx.dtype(node.input[1]))
    return ctx.ir(node, "Cast", [node.input[0]], dict(to=_cast_target(node, ctx, to)))


def _cast_target(node, ctx, to: int) -> np.dtype:
    dtype = np.dtype(onnx.helper.tensor_dtype_to_np_dtype(to))
    if dtype.kind not in "fiub":  # (bfloat16, float8 and int4 are ml_dtypes' types, which torch does not take)
        ctx.fail(node, f"casts to {onnx.TensorProto.DataType.Name(to)}; supported: float16/32/64, (u)int8-64, bool")
    return dtype
