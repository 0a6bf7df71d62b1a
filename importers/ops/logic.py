"""Comparisons, logic, Where, Range, Mod, IsNaN/IsInf, ArgMax/ArgMin and TopK: shape arithmetic (torch's
expand and view exports compute targets with Equal and Where; they fold to constants at binding) and index
heads."""
from __future__ import annotations

import numpy as np

from ..registry import handler
from .common import axis_of


@handler("Equal", "Less", "Greater", "LessOrEqual", "GreaterOrEqual", "Not", "And", "Or", "Xor", "Where", "IsNaN")
def plain(node, ctx):
    return ctx.ir(node, node.op_type)


@handler("IsInf", since=10)
def is_inf(node, ctx):
    a = ctx.attrs(node)
    return ctx.ir(node, "IsInf", attrs=dict(negative=a.get("detect_negative", 1), positive=a.get("detect_positive", 1)))


@handler("Mod", since=10)
def mod(node, ctx):
    """fmod 0: the remainder takes the divisor's sign (integers only); fmod 1: the dividend's, as C's fmod."""
    fmod = ctx.attrs(node).get("fmod", 0)
    if not fmod and np.issubdtype(ctx.dtype(node.input[0]), np.floating):
        ctx.fail(node, "fmod=0 on floating-point inputs (the spec asks fmod=1 for them)")
    return ctx.ir(node, "Mod", attrs=dict(fmod=fmod))


@handler("Range")
def range_(node, ctx):
    """Folded at binding: its length from the stream's values would give the graph a data-dependent shape."""
    for i, what in enumerate(("start", "limit", "delta")):
        ctx.need_const(node, i, what)
    return ctx.ir(node, "Range")


@handler("ArgMax", "ArgMin")
def arg_reduce(node, ctx):
    a = ctx.attrs(node)
    axis = axis_of(a.get("axis", 0), len(ctx.shape(node.input[0])))
    return ctx.ir(node, node.op_type, attrs=dict(axis=axis, keepdims=a.get("keepdims", 1),
                                                 last=a.get("select_last_index", 0)))


@handler("TopK")
def top_k_opset1(node, ctx):
    """Opset 1's: k an attribute, always the largest, sorted."""
    return _top_k(node, ctx, ctx.attrs(node)["k"])


@handler("TopK", since=10)
def top_k(node, ctx):
    """The k largest (or smallest) along axis, sorted, and their indices (ties: the lower index first); K a
    constant (the output's shape depends on it)."""
    return _top_k(node, ctx, int(ctx.need_const(node, 1, "K").reshape(-1)[0]))


def _top_k(node, ctx, k: int):
    """(onnx's shape inference refuses a K longer than the axis, naming the node.)"""
    a = ctx.attrs(node)
    axis = axis_of(a.get("axis", -1), len(ctx.shape(node.input[0])))
    return ctx.ir(node, "TopK", [node.input[0]], dict(axis=axis, k=k, largest=a.get("largest", 1)))
