"""Data movement and resampling: reshapes, Concat, Split, Slice, Pad, Resize, Gather..."""
from __future__ import annotations

import numpy as np

from ..registry import handler
from .common import axis_of


@handler("Flatten", "Squeeze", "Unsqueeze")
def reshape_by_axes(node, ctx):
    """These only change the shape; onnx's inference already resolved the target."""
    return ctx.ir(node, "Reshape", [node.input[0]], dict(shape=ctx.shape(node.output[0])))


@handler("Reshape", since=5)
def reshape(node, ctx):
    """The target from the (folded) shape operand: 0 copies the input dim unless allowzero, -1 is inferred."""
    wanted = [int(d) for d in ctx.need_const(node, 1, "shape")]
    in_shape = ctx.shape(node.input[0])
    if not ctx.attrs(node).get("allowzero", 0):
        wanted = [in_shape[i] if d == 0 else d for i, d in enumerate(wanted)]
    if -1 in wanted:
        known = int(np.prod([d for d in wanted if d != -1]))
        wanted[wanted.index(-1)] = int(np.prod(in_shape)) // max(known, 1)
    if int(np.prod(wanted)) != int(np.prod(in_shape)):
        ctx.fail(node, f"cannot reshape {list(in_shape)} to {wanted}")
    return ctx.ir(node, "Reshape", [node.input[0]], dict(shape=tuple(wanted)))


@handler("Expand")
def expand(node, ctx):
    return ctx.ir(node, "Expand", [node.input[0]], dict(shape=ctx.shape(node.output[0])))


@handler("Transpose")
def transpose(node, ctx):
    rank = len(ctx.shape(node.input[0]))
    perm = tuple(ctx.attrs(node).get("perm", range(rank - 1, -1, -1)))
    return ctx.ir(node, "Transpose", attrs=dict(perm=perm))


@handler("Concat")
def concat(node, ctx):
    rank = len(ctx.shape(node.input[0]))
    return ctx.ir(node, "Concat", attrs=dict(axis=axis_of(ctx.attrs(node)["axis"], rank)))


@handler("Split")
def split(node, ctx):
    rank = len(ctx.shape(node.input[0]))
    axis = axis_of(ctx.attrs(node).get("axis", 0), rank)
    # every version's split sizes (attribute, input, num_outputs) end up in the inferred output shapes
    sizes = tuple(ctx.shape(out)[axis] for out in node.output)
    return ctx.ir(node, "Split", [node.input[0]], dict(axis=axis, split=sizes))


def _slices(shape, starts, ends, axes, steps):
    rank = len(shape)
    axes = range(len(starts)) if axes is None else [axis_of(int(a), rank) for a in axes]
    steps = [1] * len(starts) if steps is None else steps
    out = [(None, None, None)] * rank
    for axis, start, end, step in zip(axes, starts, ends, steps):
        start, end, step = int(start), int(end), int(step)
        lo, hi, st = slice(start, end, step).indices(shape[axis])
        out[axis] = (lo, None if hi < 0 else hi, st)  # a negative stop after clamping means "through index 0"
    return tuple(out)


@handler("Slice")
def slice_attrs(node, ctx):
    a = ctx.attrs(node)
    slices = _slices(ctx.shape(node.input[0]), a["starts"], a["ends"], a.get("axes"), None)
    return ctx.ir(node, "Slice", attrs=dict(slices=slices))


@handler("Slice", since=10)
def slice_(node, ctx):
    starts = ctx.need_const(node, 1, "starts")
    ends = ctx.need_const(node, 2, "ends")
    axes = ctx.optional_const(node, 3, "axes")
    steps = ctx.optional_const(node, 4, "steps")
    slices = _slices(ctx.shape(node.input[0]), starts, ends, axes, steps)
    return ctx.ir(node, "Slice", [node.input[0]], dict(slices=slices))


PAD_MODES = ("constant", "reflect", "edge", "wrap")


def _pad(node, ctx, pads, value, axes=None):
    mode = ctx.attrs(node).get("mode", "constant")
    if mode not in PAD_MODES:
        ctx.fail(node, f"mode '{mode}' is not one of {', '.join(PAD_MODES)}")
    rank = len(ctx.shape(node.input[0]))
    pads = [int(p) for p in pads]
    if axes is not None:  # opset 18: pads only for the listed axes
        full = [0] * 2 * rank
        axes = [axis_of(int(x), rank) for x in axes]
        for i, axis in enumerate(axes):
            full[axis], full[rank + axis] = pads[i], pads[len(axes) + i]
        pads = full
    return ctx.ir(node, "Pad", [node.input[0]], dict(pads=tuple(pads), mode=mode, value=float(value)))


@handler("Pad")
def pad_attrs(node, ctx):
    a = ctx.attrs(node)
    return _pad(node, ctx, a.get("pads", a.get("paddings")), a.get("value", 0.0))


@handler("Pad", since=11)
def pad(node, ctx):
    value = ctx.optional_const(node, 2, "constant_value")
    axes = ctx.optional_const(node, 3, "axes")
    return _pad(node, ctx, ctx.need_const(node, 1, "pads"), 0.0 if value is None else value.item(), axes)


RESIZE_MODES = ("nearest", "linear", "cubic")
COORDINATE_MODES = (
    "half_pixel", "pytorch_half_pixel", "align_corners", "asymmetric", "half_pixel_symmetric",
)
NEAREST_MODES = ("round_prefer_floor", "round_prefer_ceil", "floor", "ceil")


def _resize(node, ctx, mode, scales, coordinate_mode, nearest_mode):
    mode = {"bilinear": "linear", "trilinear": "linear"}.get(mode, mode)
    for value, allowed, what in [(mode, RESIZE_MODES, "mode"), (coordinate_mode, COORDINATE_MODES,
                                 "coordinate_transformation_mode"), (nearest_mode, NEAREST_MODES, "nearest_mode")]:
        if value not in allowed:
            ctx.fail(node, f"{what} '{value}' is not supported; supported: {', '.join(allowed)}")
    in_shape, out_shape = ctx.shape(node.input[0]), ctx.shape(node.output[0])
    if scales is None or len(scales) == 0:
        scales = [o / i for o, i in zip(out_shape, in_shape)]
    a = ctx.attrs(node)
    attrs = dict(mode=mode, coordinate_transformation_mode=coordinate_mode, nearest_mode=nearest_mode,
                 sizes=tuple(out_shape), scales=tuple(float(s) for s in scales),
                 cubic_coeff_a=float(a.get("cubic_coeff_a", -0.75)), exclude_outside=int(a.get("exclude_outside", 0)),
                 antialias=int(a.get("antialias", 0)) and mode != "nearest")
    return ctx.ir(node, "Resize", [node.input[0]], attrs)


@handler("Upsample")
def upsample_attr_scales(node, ctx):
    a = ctx.attrs(node)
    return _resize(node, ctx, a.get("mode", "nearest"), a["scales"], "asymmetric", "floor")


@handler("Upsample", since=9)
def upsample(node, ctx):
    scales = ctx.need_const(node, 1, "scales")
    return _resize(node, ctx, ctx.attrs(node).get("mode", "nearest"), scales, "asymmetric", "floor")


@handler("Resize", since=10)
def resize_10(node, ctx):
    scales = ctx.need_const(node, 1, "scales")
    return _resize(node, ctx, ctx.attrs(node).get("mode", "nearest"), scales, "asymmetric", "round_prefer_floor")


@handler("Resize", since=11)
def resize(node, ctx):
    a = ctx.attrs(node)
    if a.get("antialias", 0) and a.get("coordinate_transformation_mode") == "align_corners":
        ctx.fail(node, "antialias=1 with align_corners (onnxruntime and onnx's reference disagree); supported with "
                       "the other coordinate_transformation_modes")
    if a.get("keep_aspect_ratio_policy", "stretch") != "stretch":
        ctx.fail(node, "keep_aspect_ratio_policy other than 'stretch' is not supported")
    scales = ctx.optional_const(node, 2, "scales")
    if len(node.input) > 3 and node.input[3]:
        ctx.need_const(node, 3, "sizes")
        scales = None  # sizes win; the scale per axis is then out/in
    elif scales is not None and "axes" in a:
        rank = len(ctx.shape(node.input[0]))
        full = [1.0] * rank
        for axis, s in zip(a["axes"], scales):
            full[axis_of(axis, rank)] = float(s)
        scales = full
    return _resize(node, ctx, a.get("mode", "nearest"), scales,
                   a.get("coordinate_transformation_mode", "half_pixel"), a.get("nearest_mode", "round_prefer_floor"))


@handler("Gather")
def gather(node, ctx):
    rank = len(ctx.shape(node.input[0]))
    return ctx.ir(node, "Gather", attrs=dict(axis=axis_of(ctx.attrs(node).get("axis", 0), rank)))


@handler("GatherND", since=11)
def gather_nd(node, ctx):
    """Slices of data at index tuples (the last axis of indices), after batch_dims shared axes (from opset 12)."""
    return ctx.ir(node, "GatherND", attrs=dict(batch_dims=ctx.attrs(node).get("batch_dims", 0)))


@handler("GatherElements")
def gather_elements(node, ctx):
    rank = len(ctx.shape(node.input[0]))
    return ctx.ir(node, "GatherElements", attrs=dict(axis=axis_of(ctx.attrs(node).get("axis", 0), rank)))


GRID_SAMPLE_PADDINGS = ("zeros", "border", "reflection")


@handler("GridSample", since=16)
def grid_sample_opset16(node, ctx):
    """Opset 16's mode names: bilinear and bicubic (opset 20 renamed them)."""
    return _grid_sample(node, ctx, {"bilinear": "linear", "nearest": "nearest", "bicubic": "cubic"})


@handler("GridSample", since=20)
def grid_sample(node, ctx):
    return _grid_sample(node, ctx, {"linear": "linear", "nearest": "nearest", "cubic": "cubic"})


def _grid_sample(node, ctx, modes: dict):
    """Spatial inputs (N, C, H, W) and grids (N, H_out, W_out, 2); a constant grid makes it linear in x."""
    a = ctx.attrs(node)
    mode, padding = a.get("mode", next(iter(modes))), a.get("padding_mode", "zeros")
    if mode not in modes:
        ctx.fail(node, f"mode '{mode}'; supported: {', '.join(modes)}")
    if padding not in GRID_SAMPLE_PADDINGS:
        ctx.fail(node, f"padding_mode '{padding}'; supported: {', '.join(GRID_SAMPLE_PADDINGS)}")
    rank, grid = len(ctx.shape(node.input[0])), ctx.shape(node.input[1])
    if rank != 4 or len(grid) != 4 or grid[-1] != 2:
        ctx.fail(node, f"input of rank {rank} and grid of shape {grid}; supported: spatial inputs (N, C, H, W) "
                       "with grids (N, H_out, W_out, 2)")
    attrs = dict(mode=modes[mode], padding_mode=padding, align_corners=a.get("align_corners", 0))
    return ctx.ir(node, "GridSample", attrs=attrs)


SCATTER_REDUCTIONS = ("none", "add", "mul", "max", "min")  # (the last three: dense, nonlinear in the updates)


@handler("ScatterND", since=11)
def scatter_nd(node, ctx):
    return ctx.ir(node, "ScatterND", attrs=dict(reduction=_scatter_reduction(node, ctx)))


@handler("ScatterElements", since=11)
def scatter_elements(node, ctx):
    rank = len(ctx.shape(node.input[0]))
    return ctx.ir(node, "ScatterElements", attrs=dict(axis=axis_of(ctx.attrs(node).get("axis", 0), rank),
                                                      reduction=_scatter_reduction(node, ctx)))


def _scatter_reduction(node, ctx) -> str:
    reduction = ctx.attrs(node).get("reduction", "none")
    if reduction not in SCATTER_REDUCTIONS:
        ctx.fail(node, f"reduction '{reduction}'; supported: {', '.join(SCATTER_REDUCTIONS)}")
    return reduction


@handler("Trilu", since=14)
def trilu(node, ctx):
    k = ctx.optional_const(node, 1, "k")
    return ctx.ir(node, "Trilu", [node.input[0]], dict(upper=ctx.attrs(node).get("upper", 1),
                                                       k=0 if k is None else int(k.reshape(-1)[0])))


@handler("Tile", since=6)
def tile(node, ctx):
    repeats = ctx.need_const(node, 1, "repeats")
    return ctx.ir(node, "Tile", [node.input[0]], dict(repeats=tuple(int(r) for r in repeats)))


@handler("DepthToSpace", "SpaceToDepth")  # (SpaceToDepth has a mode from opset 28)
def depth_space(node, ctx):
    a = ctx.attrs(node)
    return ctx.ir(node, node.op_type, attrs=dict(blocksize=a["blocksize"], mode=a.get("mode", "DCR")))
