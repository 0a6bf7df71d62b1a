"""Attribute helpers shared by several handler families."""
from __future__ import annotations


def spatial_pads(node, ctx, attrs, kernel, strides, dilations, in_sizes):
    """Explicit pads (all begins, then all ends), resolving auto_pad as the ONNX spec says."""
    nd = len(kernel)
    auto = attrs.get("auto_pad", "NOTSET")
    if auto == "NOTSET":
        return tuple(attrs.get("pads", [0] * 2 * nd))
    if auto == "VALID":
        return (0,) * 2 * nd
    if auto not in ("SAME_UPPER", "SAME_LOWER"):
        ctx.fail(node, f"auto_pad '{auto}' is not one of NOTSET, VALID, SAME_UPPER, SAME_LOWER")
    begins, ends = [], []
    for size, k, s, d in zip(in_sizes, kernel, strides, dilations):
        out = -(-size // s)
        total = max((out - 1) * s + d * (k - 1) + 1 - size, 0)
        small, large = total // 2, total - total // 2
        begins.append(small if auto == "SAME_UPPER" else large)
        ends.append(large if auto == "SAME_UPPER" else small)
    return tuple(begins + ends)


def axis_of(axis: int, rank: int) -> int:
    return axis + rank if axis < 0 else axis
