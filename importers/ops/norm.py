"""Normalisations and reductions: BatchNormalization, Instance-, Layer- and GroupNormalization, LRN, Softmax,
Reduce*."""
from __future__ import annotations

import numpy as np

from ..registry import handler
from .common import axis_of


@handler("BatchNormalization")
def batch_normalization(node, ctx):
    a = ctx.attrs(node)
    if a.get("training_mode", 0):
        ctx.fail(node, "training_mode=1 is not supported (inference only)")
    if a.get("spatial", 1) != 1:
        ctx.fail(node, "spatial=0 is not supported")
    gamma, beta, mean, var = (ctx.need_const(node, i, w).astype(np.float64) for i, w in
                              [(1, "scale"), (2, "bias"), (3, "mean"), (4, "var")])
    scale = gamma / np.sqrt(var + a.get("epsilon", 1e-5))
    shift = beta - mean * scale
    sname, bname = f"{node.output[0]}__bn_scale", f"{node.output[0]}__bn_shift"
    consts = {sname: scale.astype(np.float32), bname: shift.astype(np.float32)}
    return [consts, ctx.ir(node, "BatchNormalization", [node.input[0], sname, bname], outputs=node.output[:1])]


@handler("InstanceNormalization")
def instance_normalization(node, ctx):
    ctx.need_const(node, 1, "scale")
    ctx.need_const(node, 2, "bias")
    return ctx.ir(node, "InstanceNormalization", attrs=dict(epsilon=ctx.attrs(node).get("epsilon", 1e-5)))


@handler("LayerNormalization")
def layer_normalization(node, ctx):
    """Y only: the Mean and InvStdDev outputs are training's (a torch export leaves them out)."""
    if any(node.output[1:]):
        ctx.fail(node, "its Mean and InvStdDev outputs are not supported (Y only)")
    rank = len(ctx.shape(node.input[0]))
    axis = axis_of(ctx.attrs(node).get("axis", -1), rank)
    scale, inputs, zero_bias = ctx.need_const(node, 1, "scale"), list(node.input[:3]), {}
    if ctx.optional_const(node, 2, "bias") is None:
        inputs[2:] = [f"{node.output[0]}__ln_bias"]
        zero_bias[inputs[2]] = np.zeros_like(scale)
    attrs = dict(axis=axis, epsilon=ctx.attrs(node).get("epsilon", 1e-5))
    return [zero_bias, ctx.ir(node, "LayerNormalization", inputs, attrs, outputs=node.output[:1])]


@handler("RMSNormalization", since=23)
def rms_normalization(node, ctx):
    rank = len(ctx.shape(node.input[0]))
    ctx.need_const(node, 1, "scale")
    attrs = dict(axis=axis_of(ctx.attrs(node).get("axis", -1), rank), epsilon=ctx.attrs(node).get("epsilon", 1e-5))
    return ctx.ir(node, "RMSNormalization", attrs=attrs)


@handler("GroupNormalization", since=21)
def group_normalization(node, ctx):
    """Opset 21's, scale and bias one a channel (onnx's checker refuses opset 18's, one a group)."""
    groups = ctx.attrs(node)["num_groups"]
    channels = ctx.shape(node.input[0])[1]
    if channels % groups:
        ctx.fail(node, f"{channels} channels do not split into {groups} groups")
    for i, what in ((1, "scale"), (2, "bias")):
        if ctx.need_const(node, i, what).size != channels:
            ctx.fail(node, f"its {what} has {ctx.const(node.input[i]).size} values; expected {channels}, one a channel")
    return ctx.ir(node, "GroupNormalization", attrs=dict(num_groups=groups, epsilon=ctx.attrs(node).get("epsilon", 1e-5)))


@handler("LRN")
def lrn(node, ctx):
    a = ctx.attrs(node)
    attrs = dict(size=a["size"], alpha=a.get("alpha", 1e-4), beta=a.get("beta", 0.75), bias=a.get("bias", 1.0))
    return ctx.ir(node, "LRN", attrs=attrs)


@handler("Softmax", "LogSoftmax", "Hardmax")
def softmax_2d(node, ctx):
    """Before opset 13 the input is coerced to 2-D at `axis`: normalise over all trailing axes."""
    rank = len(ctx.shape(node.input[0]))
    axis = axis_of(ctx.attrs(node).get("axis", 1), rank)
    return ctx.ir(node, node.op_type, attrs=dict(axes=tuple(range(axis, rank))))


@handler("Softmax", "LogSoftmax", "Hardmax", since=13)
def softmax(node, ctx):
    rank = len(ctx.shape(node.input[0]))
    return ctx.ir(node, node.op_type, attrs=dict(axes=(axis_of(ctx.attrs(node).get("axis", -1), rank),)))


def _reduce(node, ctx, axes):
    a = ctx.attrs(node)
    rank = len(ctx.shape(node.input[0]))
    if axes is None or len(axes) == 0:
        if a.get("noop_with_empty_axes", 0):
            return ctx.ir(node, "Identity", [node.input[0]])
        axes = range(rank)
    attrs = dict(axes=tuple(sorted(axis_of(int(x), rank) for x in axes)), keepdims=a.get("keepdims", 1))
    return ctx.ir(node, node.op_type, [node.input[0]], attrs)


REDUCTIONS = ("ReduceMean", "ReduceMax", "ReduceMin", "ReduceProd", "ReduceL1", "ReduceL2", "ReduceSumSquare",
              "ReduceLogSum", "ReduceLogSumExp")  # axes an input from opset 18 (ReduceSum's from 13)


@handler("ReduceSum", *REDUCTIONS)
def reduce_attr_axes(node, ctx):
    return _reduce(node, ctx, ctx.attrs(node).get("axes"))


@handler("ReduceSum", since=13)
@handler(*REDUCTIONS, since=18)
def reduce_input_axes(node, ctx):
    return _reduce(node, ctx, ctx.optional_const(node, 1, "axes"))


@handler("CumSum", since=11)
def cum_sum(node, ctx):
    rank = len(ctx.shape(node.input[0]))
    axis = axis_of(int(ctx.need_const(node, 1, "axis").reshape(-1)[0]), rank)
    a = ctx.attrs(node)
    return ctx.ir(node, "CumSum", [node.input[0]], dict(axis=axis, exclusive=a.get("exclusive", 0),
                                                        reverse=a.get("reverse", 0)))


@handler("LpNormalization")
def lp_normalization(node, ctx):
    a = ctx.attrs(node)
    if a.get("p", 2) not in (1, 2):
        ctx.fail(node, f"p {a['p']}; supported: 1, 2")
    axis = axis_of(a.get("axis", -1), len(ctx.shape(node.input[0])))
    return ctx.ir(node, "LpNormalization", attrs=dict(axis=axis, p=a.get("p", 2)))


@handler("MeanVarianceNormalization", since=9)
def mean_variance_normalization(node, ctx):
    rank = len(ctx.shape(node.input[0]))
    axes = ctx.attrs(node).get("axes", [0, 2, 3])
    return ctx.ir(node, "MeanVarianceNormalization", attrs=dict(axes=tuple(sorted(axis_of(x, rank) for x in axes))))


@handler("Attention", since=23)
def attention(node, ctx):
    """Scaled dot-product attention (torch's exporter writes it for scaled_dot_product_attention from opset 23):
    Q, K, V in 4-D (batch, heads, sequence, head size) or 3-D with q_num_heads and kv_num_heads, grouped
    query heads, a boolean or additive attn_mask, is_causal, scale, softcap and opset 25's windows; without
    the KV cache's inputs and outputs (a decoder's)."""
    a = ctx.attrs(node)
    inputs, outputs = list(node.input) + [""] * 7, list(node.output) + [""] * 4
    if any(inputs[4:7]) or any(outputs[1:4]):
        ctx.fail(node, "past_key, past_value, nonpad_kv_seqlen, present_key, present_value and qk_matmul_output "
                       "(a decoder's KV cache) are not supported; Q, K, V, attn_mask and Y only")
    if a.get("softmax_precision", 1) != 1:
        ctx.fail(node, f"softmax_precision {a['softmax_precision']}; supported: 1 (FLOAT)")
    rank = len(ctx.shape(node.input[0]))  # (onnx's inference refuses 3-D inputs without the head counts)
    mask = ctx.shape(inputs[3]) if inputs[3] else None
    if mask is not None and mask[-1] != ctx.shape(node.input[1])[-2 if rank == 4 else 1]:
        ctx.fail(node, f"an attn_mask of shape {mask} shorter than the keys (padded with -inf by the spec)")
    attrs = dict(is_causal=a.get("is_causal", 0), scale=a.get("scale", 0.0), softcap=a.get("softcap", 0.0),
                 q_heads=a.get("q_num_heads", 0), kv_heads=a.get("kv_num_heads", 0),
                 left=a.get("left_window_size", -1), right=a.get("right_window_size", -1))
    return ctx.ir(node, "Attention", inputs[:4], attrs, outputs[:1])
