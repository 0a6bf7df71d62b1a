"""Comparisons, logic, Where, Range and ArgMax/ArgMin: shape arithmetic (torch's expand and view exports
compute targets with Equal and Where; they fold to constants at binding) and index heads."""
from __future__ import annotations

from ..registry import handler
from .common import axis_of


@handler("Equal", "Less", "Greater", "LessOrEqual", "GreaterOrEqual", "Not", "And", "Or", "Xor", "Where")
def plain(node, ctx):
    return ctx.ir(node, node.op_type)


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
