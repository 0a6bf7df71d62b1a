"""The incremental engine against the dense references (onnxruntime, the NumPy interpreter)."""
from __future__ import annotations

import os
import re

import numpy as np
import onnx
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import evconv as ev
from evconv import tiles
from evconv.errors import IncrementalOpError
from evconv.events import sliding_windows
from evconv.executors import numpy_ref
from evconv.executors.numpy_incremental import ROLLING_WEIGHT, masked_conv
from evconv.incremental import IncrementalSession, find_state_pairs, stream_input
from evconv.ir import Node
from evconv.rules import Kind, rule_for
from evconv.validation import random_walk, validate
from evconv.tools.default_model import build_default_model

from evconv.session import logits_model
from evconv.tools.conformance_stream import light_models, randomize_constant_of_shape_weights, stream_model

from .helpers import (FIXTURES, INCREMENTAL_EXECUTORS, interpreted, load_events, need_fixtures, one_node_model,
                      skip_unless_onnxruntime_loads)
from .test_ops import BOOLEAN, CASES, CHAINS, op_model

SMALL = dict(height=20, width=28)
LONG = bool(os.environ.get("EVCONV_LONG"))  # the long stream cases


TINY = dict(height=8, width=12)  # for the Triton interpreter


def _size(executor="numpy") -> dict:
    return TINY if interpreted(executor) else SMALL


def _default(executor="numpy"):
    return ev.load_model(build_default_model(**_size(executor)), name="default")


def _voxel(executor="numpy", channels=5):
    return (1, channels, _size(executor)["height"], _size(executor)["width"])


def test_zero_threshold_equals_dense_every_step(executor):
    steps = 6 if interpreted(executor) else 200
    session = IncrementalSession(_default(executor), threshold=0.0, refresh_every=1000, executor=executor)
    rows = validate(session, ({"voxel": f["voxel"]} for f in random_walk({"voxel": _voxel(executor)}, steps, 0.05)))
    assert len(rows) == steps and not any(r["refreshed"] for r in rows[1:])
    assert max(r["rel_l2"] for r in rows) <= 1e-5


@pytest.mark.parametrize("gate", ["element", "tile"])
def test_state_sparsifier_is_exact_at_zero_and_holds_above(gate, executor):
    """A sparsifier on the fed-back state: t_p = 0 stays exact; above it, the state that goes in is held to
    within the gate and the residual carries the rest (the error stays bounded, it does not build up)."""
    if interpreted(executor) and gate == "element":
        pytest.skip("the pass is the executors' common ground: the interpreter runs the tile gate only (CI time)")
    steps = 6 if interpreted(executor) else 40  # the scale builds up from zero over the first steps
    frames = list(random_walk({"voxel": _voxel(executor)}, steps, 0.05, seed=2))
    exact = IncrementalSession(_default(executor), threshold=0.0, refresh_every=1000, executor=executor, gate=gate,
                               state_threshold=0.0)
    assert "state__sparsify" in exact.sparsifiers
    assert max(r["rel_l2"] for r in validate(exact, frames)) <= 1e-5
    held = IncrementalSession(_default(executor), threshold=0.0, refresh_every=1000, executor=executor, gate=gate,
                              state_threshold=5.0)
    errors = [r["rel_l2"] for r in validate(held, frames)]
    assert 1e-5 < max(errors) < 0.5


def test_threshold_rounds_and_refresh_restores(executor):
    """Feed-forward (the state is an ordinary input here): a refresh makes the output exact again."""
    every = 3 if interpreted(executor) else 10
    session = IncrementalSession(_default(executor), threshold=0.3, refresh_every=every, state_map={}, executor=executor)
    frames = random_walk({"voxel": _voxel(executor), "state": _voxel(executor, 16)}, 2 * every + 1, 0.05)
    rows = validate(session, frames)
    assert any(r["rel_l2"] > 1e-4 for r in rows)  # rounding does change the output...
    assert rows[every]["refreshed"] and rows[every]["rel_l2"] <= 1e-5 and rows[2 * every]["rel_l2"] <= 1e-5  # ...refresh resets it


@pytest.mark.parametrize("threshold, gate", [(0.0, "element"), (0.3, "element"), (0.3, "tile"), (0.3, "budget")])
def test_a_batch_of_streams_equals_each_stream_alone(threshold, gate, executor):
    """OnnxModel.rebatched (--batch): B streams as the batch rows of one step; each row equals its stream run
    alone (the recurrent state fed back per row; each row rounded by its own scale and budget, though the
    second stream moves 20x more than the first), and at t_p = 0 onnxruntime's batched run."""
    if interpreted(executor) and gate in ("element", "tile"):
        pytest.skip("the interpreter runs the kernel gates' batch rows in test_kernels (CI time)")
    steps = 3 if interpreted(executor) else 8
    model = _default(executor)
    walks = [list(random_walk({"voxel": _voxel(executor)}, steps, 0.05, seed=seed)) for seed in (4, 5)]
    walks[1] = [{"voxel": 20 * frame["voxel"]} for frame in walks[1]]
    stacked = [{"voxel": np.concatenate([walk[n]["voxel"] for walk in walks])} for n in range(steps)]
    options = dict(threshold=threshold, gate=gate, budget=0.5 if gate == "budget" else 1.0, refresh_every=1000,
                   executor=executor)
    if not threshold:
        checked = IncrementalSession(model.rebatched(2), **options)
        assert max(r["rel_l2"] for r in validate(checked, stacked)) <= 1e-5
    batched = IncrementalSession(model.rebatched(2), **options)
    alone = [IncrementalSession(model, **options) for _ in walks]
    assert batched.state_map and batched.graph.values["voxel"].shape[0] == 2
    for n in range(steps):
        together = batched.step(stacked[n])
        for row, (session, walk) in enumerate(zip(alone, walks)):
            for name, value in session.step(walk[n]).items():
                if threshold:  # a last-bit difference between batched and single convs (cuDNN) may move a value
                    # across a rounding boundary: a rare step of k; a scale shared with the busy row moves all
                    assert np.linalg.norm(together[name][row] - value[0]) <= 1e-3 * np.linalg.norm(value[0]), name
                else:
                    np.testing.assert_allclose(together[name][row], value[0], rtol=1e-5, atol=1e-5)


def test_state_pairs_found_by_name_and_shape():
    graph = ev.load_model(build_default_model(**SMALL)).bind()
    assert find_state_pairs(graph) == {"state": "state_out"}
    need_fixtures()
    fire = ev.load_model(FIXTURES / "models/firenet/firenet_1000.onnx").bind()
    assert find_state_pairs(fire) == {"prev_state_1": "new_state_1", "prev_state_2": "new_state_2"}


def test_the_stream_input_is_the_first_that_is_not_a_state():
    """An exporter may list a recurrent state before the event tensor: the stream still feeds the tensor."""
    assert stream_input(["h0", "h1", "voxel"], ["image", "h0_out", "h1_out"]) == "voxel"
    assert stream_input(["prev_state_1", "input", "prev_state_2"], ["new_state_1", "output", "new_state_2"]) == "input"
    assert stream_input(["event_cnt", "h_G1"], ["flow", "h_G1_out"]) == "event_cnt"
    assert stream_input(["state"], ["state_out"]) == "state"  # (nothing else to feed: the first)

def _half_resolution_state_model(state_output: str = "h_out"):
    """x (N, 2, H, W) -> a stride-2 conv, concatenated with a state h (N, 4, sh, sw) at half the resolution,
    -> a conv -> tanh: the new state (`state_output`) -> a 1x1 conv: flow. Nothing but the Concat ties sh, sw
    to H, W."""
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(3)
    weights = [numpy_helper.from_array(rng.standard_normal(shape).astype(np.float32) * 0.3, name)
               for name, shape in (("w1", (4, 2, 3, 3)), ("w2", (4, 8, 3, 3)), ("w3", (2, 4, 1, 1)))]
    nodes = [helper.make_node("Conv", ["x", "w1"], ["a"], pads=[1, 1, 1, 1], strides=[2, 2]),
             helper.make_node("Concat", ["a", "h"], ["c"], axis=1),
             helper.make_node("Conv", ["c", "w2"], ["g"], pads=[1, 1, 1, 1]),
             helper.make_node("Tanh", ["g"], [state_output]), helper.make_node("Conv", [state_output, "w3"], ["flow"])]
    graph = helper.make_graph(nodes, "half_state", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 2, "H", "W"]),
                                                    helper.make_tensor_value_info("h", TensorProto.FLOAT, ["N", 4, "sh", "sw"])],
                              [helper.make_tensor_value_info(name, TensorProto.FLOAT, None) for name in (state_output, "flow")],
                              weights)
    return ev.load_model(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]))


@pytest.mark.parametrize("state_output", ["h_out", "feedback"])
def test_a_symbolic_state_is_sized_from_the_output_fed_back_to_it(state_output):
    """The event input's shape given, a state of its own symbolic dims (at half the resolution) takes its
    output's inferred shape: the pair the names show, or one declared in state_map (an export without
    names); the session runs it exactly. Undeclared and unnamed, the state is refused by name."""
    model = _half_resolution_state_model(state_output)
    declared = {"h": state_output} if state_output == "feedback" else None
    session = IncrementalSession(model, {"x": (1, 2, 10, 14)}, threshold=0.0, state_map=declared)
    assert session.graph.values["h"].shape == (1, 4, 5, 7) and session.state_map == {"h": state_output}
    assert model.state_sizes == {"h": (state_output, (1, 4, 5, 7))}
    frames = [{"x": f["x"]} for f in random_walk({"x": (1, 2, 10, 14)}, 4, seed=5)]
    assert max(r["rel_l2"] for r in validate(session, frames)) <= 1e-5
    if declared:
        with pytest.raises(ev.errors.SymbolicDimsError, match=r"input 'h' has symbolic dims \[N, 4, sh, sw\]"):
            IncrementalSession(_half_resolution_state_model(state_output), {"x": (1, 2, 10, 14)})



def test_refresh_by_numpy_and_onnxruntime_agree():
    feeds = {"voxel": np.random.default_rng(1).standard_normal((1, 5, 20, 28)).astype(np.float32), "state": None}
    a = IncrementalSession(_default(), refresh_with="onnxruntime")
    b = IncrementalSession(_default(), refresh_with="numpy")
    feeds["state"] = np.random.default_rng(2).standard_normal((1, 16, 20, 28)).astype(np.float32)
    da, db = a.dense_values(feeds), b.dense_values(feeds)
    assert set(da) == set(db) and len(da) > 5
    for name in da:
        np.testing.assert_allclose(da[name], db[name], rtol=1e-4, atol=1e-5)


def test_planner_allocates_once_and_reports_bytes():
    session = IncrementalSession(_default(), threshold=0.1)
    before = {k: id(v) for k, v in session.executor.state.items()}
    for f in random_walk({"voxel": (1, 5, 20, 28)}, 4, 0.05):
        session.step({"voxel": f["voxel"]})
    assert {k: id(v) for k, v in session.executor.state.items()} == before
    report = session.memory_report()
    assert report["total_bytes"] > 0
    kinds = {b["kind"] for b in report["buffers"]}
    assert {"accumulator", "residual", "rolling_input", "scale", "output_sum", "previous_input"} <= kinds


def test_the_memory_report_counts_the_executors_own_buffers(monkeypatch):
    """executor_bytes: nothing of the NumPy executor's (its state is the plan's); the Triton executor's
    weights and kernel buffers, each storage once and none of the plan's, more with its layer kernels on
    pixel lists by as much as their lists hold."""
    numpy = IncrementalSession(_default(), threshold=0.1)
    assert numpy.memory_report()["executor_bytes"] == 0
    if "triton" not in INCREMENTAL_EXECUTORS:
        pytest.skip("triton is not installed")
    import torch

    from evconv.executors import triton_incremental

    def own(lists):
        monkeypatch.setattr(triton_incremental, "LAYER_PIXEL_LISTS", lists)
        return IncrementalSession(_default("triton"), threshold=0.1, executor="triton").executor

    strips, listed = own(False), own(True)
    buffers = [t for b in strips._conv_buffers.values() for t in (b.out, b.out_mask, b.reach, b.written, b.work)]
    weights = sum(t.nbytes for t in strips._kernel_weights.values())
    assert strips.own_bytes() >= sum(t.nbytes for t in buffers) + weights > 0
    lists = [t for ls in (*listed._layer_lists.values(), *listed._pair_lists.values())
             for t in (ls.work, ls.bits, ls.reach, ls.u)]
    assert lists and listed.own_bytes() - strips.own_bytes() == sum(t.nbytes for t in lists)
    before = strips.own_bytes()
    strips.state[("accumulator", "planned")] = torch.zeros(10**5)
    strips.seen_twice = [t[:1] for t in buffers if t.dim()]
    assert strips.own_bytes() == before  # (the plan's state is not the executor's; a storage counts once)


@pytest.mark.parametrize("build", [lambda: _default(), lambda: ev.load_model(one_node_model(
    "Conv", [(1, 3, 9, 9), np.ones((4, 3, 3, 3), np.float32)]))], ids=["default_model", "one_conv"])
def test_step_temporaries_share_slots_only_with_disjoint_lifetimes(build):
    """Every increment and mask of a step lives in a planned slot; values whose lifetimes overlap never share
    one; the slots are allocated once and hold less than one buffer per value."""
    session = IncrementalSession(build(), threshold=0.1)
    graph, temps = session.graph, session.plan.temporaries
    last = graph.last_use()
    start = {name: -1 for name in graph.inputs} | {o: i for i, n in enumerate(graph.nodes) for o in n.outputs}
    span = {name: (s, last.get(name, s)) for name, s in start.items()}
    by_slot = {}
    for (kind, name), slot in temps.slot_of.items():
        by_slot.setdefault(slot, []).append(name)
    for names in by_slot.values():
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                (a0, a1), (b0, b1) = span[a], span[b]
                assert a1 < b0 or b1 < a0, f"{a} {span[a]} and {b} {span[b]} share a slot"
    views = {k: id(v) for k, v in session.executor.temporaries.items()}
    shapes = {s.name: s.shape for s in session.model.inputs}
    for frame in random_walk(shapes, 4, 0.05):
        session.step({k: v for k, v in frame.items() if k in session.inputs})
    assert {k: id(v) for k, v in session.executor.temporaries.items()} == views
    naive = sum(int(np.prod(shape)) * dtype.itemsize for shape, dtype in temps.layout.values())
    assert 0 < temps.total_bytes <= naive and session.memory_report()["temporary_bytes"] == temps.total_bytes
    if len(graph.nodes) > 3:
        assert temps.total_bytes < naive / 2


def test_stats_count_skipped_work_on_sparse_input(executor):
    session = IncrementalSession(_default(executor), threshold=0.0, refresh_every=100, executor=executor)
    x = np.zeros(_voxel(executor), np.float32)
    session.step({"voxel": x})
    x = x.copy()
    x[0, 2, 5, 6] = 1.0  # one event-like change
    session.step({"voxel": x})
    head = next(l for l in session.history[-1].layers if l.node == "head")
    assert head.active_tiles == 1  # the 3x3 reach of pixel (5, 6) stays inside output tile (1, 1)
    assert 0 < head.executed_flops <= head.dense_flops / head.total_tiles
    unchanged = session.step({"voxel": x})  # no change at all: nothing upstream of the state runs
    head = next(l for l in session.history[-1].layers if l.node == "head")
    assert head.executed_flops == 0 and head.active_tiles == 0
    assert np.isfinite(unchanged["image"]).all()


def test_without_layer_stats_steps_stay_exact_and_outputs_are_each_steps_own(executor):
    """layer_stats=False (a GPU's captured graph) changes nothing of the result; a step's outputs, read after
    later steps, are still that step's (a device executor snapshots them)."""
    frames = [{"voxel": f["voxel"]} for f in random_walk({"voxel": _voxel(executor)}, 4, 0.05)]
    session = IncrementalSession(_default(executor), threshold=0.0, executor=executor, layer_stats=False)
    outputs = [session.step(f) for f in frames]
    assert [len(s.layers) for s in session.history][1:] == [0, 0, 0]
    reference = IncrementalSession(_default(executor), threshold=0.0)  # NumPy, with stats, read at once
    for f, ours in zip(frames, outputs):
        theirs = {name: value.copy() for name, value in reference.step(f).items()}
        assert sorted(ours) == sorted(theirs)
        for name in theirs:
            assert np.allclose(ours[name], theirs[name], rtol=1e-5, atol=1e-6), name
    assert not np.allclose(outputs[1]["image"], outputs[3]["image"])  # the frames differ


def test_fp16_runs_its_dense_convs_exactly_from_tf32_halves_of_the_weights():
    """With fp16 storage a conv run densely takes its half-precision input (exact in TF32) with the weights'
    TF32 head and tail (a half-precision cuDNN conv's rounded weights and output would add up in the
    accumulators, where no residual carries them, and TF32 alone rounds the weights): within float32's
    rounding of the float64 conv; a float32 input takes the float32 weights as they are; the kernels keep
    float32 weights (their products split them)."""
    if "triton" not in INCREMENTAL_EXECUTORS:
        pytest.skip("triton is not installed")
    import torch
    import torch.nn.functional as F

    from evconv.executors import torch_ref

    session = IncrementalSession(_default("triton"), threshold=0.0, executor="triton", precision="fp16")
    executor = session.executor
    node = [n for n in session.graph.nodes if n.op == "Conv"][1]
    w = executor._constants[node.inputs[1]]
    shape = session.graph.values[node.inputs[0]].shape
    x = torch.randn(shape, generator=torch.Generator().manual_seed(0)).half().to(w.device)
    a = node.attrs

    def conv(x, w):  # IEEE on a card too (cuDNN's default there is TF32)
        with torch_ref.cudnn_flags(False):
            return F.conv2d(x, w, stride=a["strides"], padding=a["pads"][:2], dilation=a["dilations"],
                            groups=a["group"])

    exact = conv(x.double(), w.double())
    (y,), _, _ = executor._dense_conv(node, [x, w])
    plain = (conv(x.float(), w).double() - exact).abs().max()
    assert y.dtype == torch.float32 and (y.double() - exact).abs().max() <= 2 * plain + 1e-7
    (y,), _, _ = executor._dense_conv(node, [x.float(), w])
    assert torch.equal(y, conv(x.float(), w))
    assert all(k.dtype == torch.float32 for k in executor._kernel_weights.values())


def test_tf32_budget_gate_rounds_its_torch_rule_to_tf32_and_follows_numpy():
    """The budget gate (the executor's torch rule) in a tf32 session emits TF32 values and holds their
    rounding: its outputs within TF32's rounding of the NumPy executor's over a few steps (a budget of 99%:
    at 50% TF32's rounding reorders near-equal units, and which are held, by 3-8% of the outputs here)."""
    if "triton" not in INCREMENTAL_EXECUTORS:
        pytest.skip("triton is not installed")
    import torch

    frames = [{"voxel": f["voxel"]} for f in random_walk({"voxel": _voxel("triton")}, 3, 0.004, seed=5)]
    sessions = [IncrementalSession(_default("triton"), threshold=0.1, gate="budget", budget=0.99, executor=name,
                                   precision=precision) for name, precision in (("numpy", None), ("triton", "tf32"))]
    executor, emitted = sessions[1].executor, []
    assert all(executor._kernel_gate(n) is None for n in executor.graph.nodes if n.op == "Sparsify")
    rule = executor._sparsify_torch

    def recorded(*args):
        result = rule(*args)
        emitted.append(result[0][0])
        return result

    executor._sparsify_torch = recorded
    for f in frames:
        spec, got = (s.step(f) for s in sessions)
        for name in spec:
            assert np.linalg.norm(got[name] - spec[name]) <= 1e-3 * np.linalg.norm(spec[name]), name
    assert all(not (y.view(torch.int32) & 0x1FFF).any() for y in emitted) and any(y.any() for y in emitted)


@pytest.mark.parametrize("precision", ["fp32", "tf32", "fp16"])
def test_dense_convs_take_cudnns_algorithms_as_the_measured_choice_chose(precision, monkeypatch):
    """cudnn_benchmarked (the measured choice's): True, cuDNN benchmarks its algorithms (unless the user asked
    for deterministic ones); False, the deterministic ones its heuristics pick; TF32 only for tf32, and for the
    weights' exact TF32 halves of fp16."""
    if "triton" not in INCREMENTAL_EXECUTORS:
        pytest.skip("triton is not installed")
    import torch

    from evconv.executors import torch_ref

    session = IncrementalSession(_default("triton"), threshold=0.0, executor="triton", precision=precision)
    executor, flags = session.executor, []
    cudnn_flags = torch_ref.cudnn_flags

    def recorded(tf32, benchmarked=True):
        cudnn = torch.backends.cudnn
        with cudnn_flags(tf32, benchmarked):
            flags.append((cudnn.allow_tf32, cudnn.benchmark, cudnn.deterministic))
        return cudnn_flags(tf32, benchmarked)

    monkeypatch.setattr(torch_ref, "cudnn_flags", recorded)
    node = [n for n in session.graph.nodes if n.op == "Conv"][1]
    w = executor._constants[node.inputs[1]]
    x = torch.randn(session.graph.values[node.inputs[0]].shape, generator=torch.Generator().manual_seed(1)).to(w.device)
    x = x.half() if precision == "fp16" else x
    for benchmarked in (True, False):
        executor.cudnn_benchmarked = benchmarked
        executor._dense_conv(node, [x, w])
    tf32 = precision != "fp32"
    assert flags == [(tf32, True, False), (tf32, False, True)]
    with torch.backends.cudnn.flags(enabled=True, benchmark=False, deterministic=True):  # (the user's)
        with cudnn_flags(False):
            assert not torch.backends.cudnn.benchmark and torch.backends.cudnn.deterministic


@pytest.mark.parametrize("group", [1, 2, 8])
def test_tf32_halves_are_tf32_and_sum_to_the_weights_group_by_group(group):
    """Heads and tails with TF32's 13 low mantissa bits zero (TF32 rounds neither), adding up to w within
    2^-22 of it; a conv with them of each group's input channels twice is the conv with w in every group
    (weights of magnitudes 1e-3 to 1e2, so that a head or tail from another output channel would show)."""
    torch = pytest.importorskip("torch")
    import torch.nn.functional as F

    from evconv.executors.triton_incremental import tf32_halves, twice_per_group

    gen = torch.Generator().manual_seed(group)
    w = torch.randn(8, 8 // group, 3, 3, generator=gen) * torch.logspace(-3, 2, 8).reshape(8, 1, 1, 1)
    halves = tf32_halves(w)
    assert halves.shape == (8, 2 * (8 // group), 3, 3) and not (halves.view(torch.int32) & 0x1FFF).any()
    head, tail = halves.double().split(8 // group, dim=1)
    assert ((head + tail - w.double()).abs() <= 2.0 ** -22 * w.double().abs()).all()
    assert (head != 0).all() and (tail != 0).any()  # (the tail carries what TF32 drops)
    x = torch.randn(2, 8, 9, 7, generator=gen).half()
    doubled = twice_per_group(x, group)
    assert doubled.dtype == torch.float32 and doubled.shape == (2, 16, 9, 7)
    assert torch.equal(doubled.reshape(2, group, 2, 8 // group, 9, 7)[:, :, 1], x.float().reshape(2, group, 8 // group, 9, 7))
    y = F.conv2d(doubled.double(), halves.double(), padding=1, groups=group)
    want = F.conv2d(x.double(), w.double(), padding=1, groups=group)
    torch.testing.assert_close(y, want, rtol=0, atol=1e-6 * float(want.abs().max()))


@pytest.mark.parametrize("every, precision", [(1, "fp32"), (2, "fp32"), (1, "fp16")])
def test_dense_convs_equal_the_masked_ones(every, precision):
    """Convs the GPU executor runs densely (all of them, or every other one between masked ones) give the
    NumPy executor's outputs (with fp16 storage within its rounding, the dense convs from the weights' TF32
    halves); their work counts as dense. Where both of a ConvGRU's gates (one input) are dense, they are one
    cuDNN conv of their stacked weights."""
    if "triton" not in INCREMENTAL_EXECUTORS:
        pytest.skip("triton is not installed")
    frames = [{"voxel": f["voxel"]} for f in random_walk({"voxel": _voxel("triton")}, 4, 0.004, seed=3)]
    spec = IncrementalSession(_default("triton"), threshold=0.0)
    gpu = IncrementalSession(_default("triton"), threshold=0.0, executor="triton", precision=precision)
    tolerance = dict(rtol=1e-5, atol=1e-6) if precision == "fp32" else dict(rtol=2e-3, atol=2e-3)
    convs = [n.name for n in gpu.graph.nodes if n.op == "Conv"]
    dense = set(convs[every - 1::every])  # the first conv (the only sparse one here) stays masked in [2]
    gpu.executor.dense_convs = dense
    calls, dense_conv = set(), gpu.executor._dense_conv
    gpu.executor._dense_conv = lambda node, args, **kw: calls.add(node.name) or dense_conv(node, args, **kw)
    for f in frames:
        theirs, ours = spec.step(f), gpu.step(f)
        for name in theirs:
            assert np.allclose(ours[name], theirs[name], **tolerance), name
    assert calls == (dense - {"gru_reset"} if every == 1 else dense)  # (every other: the reset gate masked)
    assert gpu.executor.dense_together == ({"gru_reset": "gru_update"} if every == 1 else {})
    layers = {l.node: l for l in gpu.history[-1].layers}
    assert all(layers[c].executed_flops == layers[c].dense_flops for c in dense)
    assert every == 1 or any(layers[c].executed_flops < layers[c].dense_flops for c in set(convs) - dense)


def test_a_product_sum_applies_the_unary_ops_of_its_dense_factors(monkeypatch):
    """With a ConvGRU's convs dense, the fast step's product sum applies its gate's Sigmoid (z, in 1 - z and z)
    and its candidate's Tanh (n) itself, the concat kernel of its reset product h·r the reset gate's Sigmoid,
    and the Concat of its input the head's ReLU: no kernel of their own, and the NumPy executor's outputs
    and every state over a stream; a step with layer stats runs them on their own, on the same accumulators."""
    if "triton" not in INCREMENTAL_EXECUTORS:
        pytest.skip("triton is not installed")
    from evconv.executors import triton_incremental

    frames = [{"voxel": f["voxel"]} for f in random_walk({"voxel": _voxel("triton")}, 5, 0.05, seed=9)]
    spec = IncrementalSession(_default("triton"), threshold=0.0)
    gpu = IncrementalSession(_default("triton"), threshold=0.0, executor="triton", layer_stats=False)
    gpu.executor.dense_from = None
    gpu.executor.dense_convs = {n.name for n in gpu.graph.nodes if n.op == "Conv"}
    assert {u.name for u in gpu.executor._factor_unaries.values()} == {"gru_z", "gru_n"}
    assert gpu.executor._unary_concat == {"gru_r": "gru_xrh", "head_relu": "gru_xh"}
    ops, unary_increment = [], triton_incremental.unary_increment
    monkeypatch.setattr(triton_incremental, "unary_increment", lambda op, *a, **k: ops.append(op) or unary_increment(op, *a, **k))
    for n, f in enumerate(frames):
        gpu.executor.collect_stats = n == 3  # (one step with layer stats between fast ones)
        ops.clear()
        theirs, ours = spec.step(f), gpu.step(f)
        # (the first step is a refresh: no kernel at all; the image's Sigmoid has its own, the residual ReLUs theirs)
        stats = (1, 3, 3) if n == 3 else (0, 1, 2) if n else (0, 0, 0)
        assert (ops.count("Tanh"), ops.count("Sigmoid"), ops.count("Relu")) == stats, (n, ops)
        for name in theirs:
            assert np.allclose(ours[name], theirs[name], rtol=1e-5, atol=1e-6), (name, n)


def test_the_measured_choice_runs_each_conv_every_way_on_its_warm_up_input(monkeypatch):
    """dense_from="measured" (the captured step's default): a warm-up step records each conv's input; the
    ways of running it (dense, masked in two kernels or one and, for a conv heading a layer, the one
    conv_gate kernel on strips or pixel lists against the faster way plus the nodes after it up to the
    sparsifier, a residual Add's other input as the warm-up had it) give the same increment there, and the
    way the timer finds fastest is kept; where that takes a newer form (one kernel, lists) that the older
    ways' fastest would not, the whole step is timed with each choice (each applied while it runs) and the
    faster kept; a timer that fails (a card refusing a capture) leaves the fraction rule, with a
    warning."""
    if "triton" not in INCREMENTAL_EXECUTORS:
        pytest.skip("triton is not installed")
    import torch

    from evconv.executors import triton_incremental
    from evconv.executors.numpy_incremental import NumpyIncrementalExecutor

    frames = [{"voxel": f["voxel"]} for f in random_walk({"voxel": _voxel("triton")}, 2, 0.004, seed=6)]
    gpu = IncrementalSession(_default("triton"), threshold=0.0, executor="triton", layer_stats=False)
    gpu.step(frames[0])  # (a refresh)
    executor, convs = gpu.executor, [n.name for n in gpu.graph.nodes if n.op == "Conv"]
    # res1 -> res1_relu -> sparsifier; res2 -> res_add (+ h) -> res_relu -> sparsifier; the others conv -> unary
    # with no sparsifier after it (head -> head_relu -> Concat, the ConvGRU's gates, pred -> Sigmoid -> image)
    tails = {"head", "gru_update", "gru_reset", "gru_candidate", "pred"}
    layers = {"res1", "res2"} | tails
    assert executor.dense_from == "measured" and executor.fused_convs == layers
    assert executor._one_kernel_able == set(convs) and executor._listable == layers and not executor._layer_lists
    saved = {key: buffer.clone() for key, buffer in executor.state.items()}

    def restore():
        for key, buffer in executor.state.items():
            buffer.copy_(saved[key])

    def warm_up():  # on the same state each time, as the capture's warm-up
        restore()
        executor.dense_convs, executor.fused_convs, executor._conv_inputs = set(), set(), {}
        NumpyIncrementalExecutor.step(executor, executor.increments_from(frames[1]))
        assert sorted(executor._conv_inputs) == sorted(convs)
        restore()

    def timer(times):
        """Each conv is timed dense, masked, in one kernel (and a layer's then the rest of it, fused on strips
        and on lists): these times in turn."""
        def time(run):
            restore()  # so that every way starts from one state and their increments compare
            result = run()
            runs.append(result if isinstance(result, torch.Tensor) else result[0][0].clone())
            return times[len(runs) - 1]
        return time

    # the first dense (1 + rest 1) against masked 2 + 1 and fused 2.5, but 0.5 + 1 in one kernel; res1 in
    # one kernel (1 + 1) against masked 1.5 + 1; the others masked 1 + rest 1 against fused on strips and lists
    ways = {c: [1.0, 2.0, 0.5, 1.0, 2.5, 2.6] if c == convs[0] else [2.0, 1.5, 1.0, 1.0, 2.5, 2.5] if c == "res1"
            else [2.0, 1.0, 1.5, 1.0] for c in convs}
    others, newer = layers - {convs[0], "res1"}, {convs[0], "res1"}
    increments = executor.increments_from(frames[1])
    stepped = []  # the ways each whole step timed ran with

    def step():
        stepped.append((set(executor.dense_convs), set(executor.one_kernel_convs), set(executor._layer_lists),
                        executor.cudnn_benchmarked))
        NumpyIncrementalExecutor.step(executor, increments)
        return torch.zeros(1)

    def replayed(times):
        """These times in turn, the whole step run (not the ways: CI time)."""
        left = iter(times)

        def time(run):
            if run is step:
                run()
            return next(left)
        return time

    # the whole step with the newer forms (first), without, every conv dense, and so with cuDNN's heuristics'
    # algorithms: 2, 1, 4, 5 ms (the older ways kept), 1, 2, 4, 4 and 1, 3, 4, 5 (the newer), 2, 3, 1.5, 2
    # (all dense, benchmarked), 2, 3, 1.5, 1 (all dense, heuristics')
    for strips_ms, lists_ms, step_ms, chosen, benchmarked in (
            (2.5, 2.5, [2.0, 1.0, 4.0, 5.0], ({convs[0]}, set(), set(), set()), True),
            (1.5, 1.8, [1.0, 2.0, 4.0, 4.0], (set(), others, newer, set()), True),
            (1.5, 1.8, [2.0, 3.0, 1.5, 2.0], (set(convs), set(), set(), set()), True),
            (1.5, 1.8, [2.0, 3.0, 1.5, 1.0], (set(convs), set(), set(), set()), False),
            (1.8, 1.2, [1.0, 3.0, 4.0, 5.0], (set(), others, newer, others), True)):
        warm_up()
        runs, launched, stepped = [], launched_masked_convs(monkeypatch), []
        times = [t for c in convs for t in ways[c] + ([strips_ms, lists_ms] if c in others else [])] + step_ms
        # the ways run (and their increments compare below) in the last round only: CI time
        assert executor._chosen_ways(timer(times) if chosen[3] else replayed(times), step) == chosen
        assert not executor._layer_lists and not executor.one_kernel_convs  # (the capture applies the choice)
        assert executor.cudnn_benchmarked == benchmarked
        assert stepped == [(set(), newer, chosen[3], True), ({convs[0]}, set(), set(), True),
                           (set(convs), set(), set(), True), (set(convs), set(), set(), False)]
        assert executor.choice_step_ms == dict(zip(("newer_forms", "older_ways", "all_dense", "all_dense_heuristic"),
                                                   step_ms))
        assert executor.way_ms[convs[0]] == {"dense": 2.0, "masked": 3.0, "one_kernel": 1.5, "fused": 2.5,
                                             "fused_lists": 2.6}
    assert len(runs) == len(times) == 6 * len(convs) + 4 and launched.count(True) == len(convs) + len(newer)
    runs = runs[:-4]  # (the whole steps')
    ways_of = [runs[i:i + 3] for i in range(0, len(runs), 3)]  # (dense, masked, one kernel), (rest, strips, lists)
    for first, *others_ in ways_of:
        for other in others_:
            assert torch.allclose(first, other, rtol=1e-5, atol=1e-6)
    assert any(way[1].abs().sum() > 0 for way in ways_of)
    executor._list_layers(others)  # (the capture's): the ConvGRU's paired gates' kernel on its own lists
    assert set(executor._layer_lists) == others and set(executor._pair_lists) == {"gru_update"}
    executor.measure_forms = False  # (as before the 30th session: dense, masked in two kernels, rest, fused)
    warm_up()
    left = iter([t for _ in convs for t in (1.0, 2.0, 1.0, 0.5)])
    assert executor._chosen_ways(lambda run: next(left)) == (set(), layers, set(), set())
    assert next(left, None) is None and not executor._layer_lists and not executor.choice_step_ms
    assert executor.way_ms["res1"] == {"dense": 2.0, "masked": 3.0, "fused": 0.5}
    executor.measure_forms = True

    def refused(run):
        raise RuntimeError("operation not permitted when stream is capturing")

    warm_up()
    monkeypatch.setattr(triton_incremental, "DENSE_FRACTION", 0.9)  # (the first conv computes 2/3 of its tiles here)
    with pytest.warns(UserWarning, match="timing each conv both ways failed .*not permitted"):
        assert executor._chosen_ways(refused) == (set(convs[1:]), {convs[0]}, set(), set())

    # a budget below every unit has no kernel gate: a layer ending in such a sparsifier is never timed fused
    # (nor fused); one with no sparsifier is
    budget = IncrementalSession(_default("triton"), threshold=0.1, gate="budget", budget=0.5, executor="triton",
                                layer_stats=False)
    budget.step(frames[0])
    budget.executor.fused_convs, budget.executor._conv_inputs = set(), {}  # (as the capture's warm-up)
    NumpyIncrementalExecutor.step(budget.executor, budget.executor.increments_from(frames[1]))
    runs = []
    times = [t for c in convs for t in [1.0, 2.0, 2.0] + ([1.0, 0.5, 0.6] if c in tails else [])]
    assert budget.executor._chosen_ways(timer(times))[1] == tails and len(runs) == len(times)


def launched_masked_convs(monkeypatch) -> list[bool]:
    """The Triton executor's masked_conv calls from now on, as the one_kernel each took."""
    from evconv.executors import triton_incremental
    from evconv.triton_kernels.masked_conv import masked_conv
    launched = []

    def recorded(*args, one_kernel, **kw):
        launched.append(one_kernel)
        return masked_conv(*args, one_kernel=one_kernel, **kw)
    monkeypatch.setattr(triton_incremental, "masked_conv", recorded)
    return launched


def test_the_triton_executors_masked_convs_list_pixels_where_a_tile_fits_the_lists_bits(monkeypatch):
    """With 4x4 tiles its masked convs take pixel lists (and may run as one kernel: one_kernel_convs), with
    8x8 (64 pixels, more than PIXEL_LIST_BITS) strips of tiles (in two kernels); every way, every step
    equals the NumPy executor's and the masked conv ran."""
    if "triton" not in INCREMENTAL_EXECUTORS:
        pytest.skip("triton is not installed")
    rng = np.random.default_rng(6)
    weights = rng.standard_normal((4, 8, 3, 3)).astype(np.float32)
    model = ev.load_model(one_node_model("Conv", [(1, 8, 12, 16), weights]))
    launched = launched_masked_convs(monkeypatch)
    for spec, pixels, one_kernel in ((tiles.TileSpec(4, 4, 4), True, False), (tiles.TileSpec(4, 4, 4), True, True),
                                     (tiles.TileSpec(8, 8, 8), False, False)):
        gpu = IncrementalSession(model, threshold=0.0, tile=spec, executor="triton")
        numpy = IncrementalSession(model, threshold=0.0, tile=spec)
        buffers = list(gpu.executor._conv_buffers.values())
        assert buffers and all(b.pixels == pixels for b in buffers)
        assert gpu.executor._one_kernel_able == (set(gpu.executor._conv_buffers) if pixels else set())
        if one_kernel:
            gpu.executor.one_kernel_convs = gpu.executor._one_kernel_able
        x = rng.standard_normal((1, 8, 12, 16)).astype(np.float32)
        for _ in range(3):
            np.testing.assert_allclose(np.asarray(gpu.step({"in0": x})["out0"]), numpy.step({"in0": x})["out0"],
                                       rtol=1e-5, atol=1e-5)
            x = x + (rng.standard_normal(x.shape) * (rng.random(x.shape) < 0.05)).astype(np.float32)
        assert any(b.written.any() for b in buffers) and set(launched) == {one_kernel}
        launched.clear()


def test_the_measured_choice_times_a_conv_into_a_graph_output_as_the_step_runs_it():
    """A conv straight into a graph output (FireNet's image: no unary, Add nor sparsifier after it) is a layer
    whose kernel only adds its increment to the output's sum: timed fused, it runs so (the timing once ran
    it without the sum, which the kernel refuses: the capture failed on a card), and gives the increment
    the masked conv does; it has no rest to time (a capture of nothing: torch warned of an empty graph)."""
    if "triton" not in INCREMENTAL_EXECUTORS:
        pytest.skip("triton is not installed")
    import torch
    from onnx import helper, numpy_helper

    from evconv.executors.numpy_incremental import NumpyIncrementalExecutor

    rng = np.random.default_rng(8)
    weights = {"w1": rng.standard_normal((6, 3, 3, 3)) * 0.4, "w2": rng.standard_normal((2, 6, 3, 3)) * 0.3}
    conv = dict(kernel_shape=[3, 3], pads=[1, 1, 1, 1])
    nodes = [helper.make_node("Conv", ["voxel", "w1"], ["c1"], name="conv1", **conv),
             helper.make_node("Relu", ["c1"], ["r1"], name="relu1"),
             helper.make_node("Conv", ["r1", "w2"], ["image"], name="pred", **conv)]
    value = lambda name, c: helper.make_tensor_value_info(name, onnx.TensorProto.FLOAT, [1, c, *TINY.values()])
    graph = helper.make_graph(nodes, "pred", [value("voxel", 3)], [value("image", 2)],
                              [numpy_helper.from_array(w.astype(np.float32), name) for name, w in weights.items()])
    model = ev.load_model(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)], ir_version=8))
    frames = [{"voxel": f["voxel"]} for f in random_walk({"voxel": (1, 3, *TINY.values())}, 2, 0.2, seed=8)]
    session = IncrementalSession(model, threshold=0.0, executor="triton", layer_stats=False)
    session.step(frames[0])  # (a refresh)
    executor = session.executor
    assert executor._summed(executor._layers["pred"])
    executor.dense_convs, executor.fused_convs, executor._conv_inputs = set(), set(), {}  # (the capture's warm-up)
    with executor._state_kept():
        NumpyIncrementalExecutor.step(executor, executor.increments_from(frames[1]))
        runs = []

        # dense, masked, one kernel, a layer's rest (conv1's: pred has none), fused, on lists, in turn
        times = [2.0, 1.0, 1.5, 1.0, 0.5, 0.6] + [2.0, 1.0, 1.5, 0.5, 0.6]

        def time(run):
            with executor._state_kept():
                result = run()
            runs.append(result if isinstance(result, torch.Tensor) else result[0][0].clone())
            return times[len(runs) - 1]
        assert executor._chosen_ways(time) == (set(), {"conv1", "pred"}, set(), set()) and len(runs) == len(times)
    masked, fused, listed = runs[7], runs[9], runs[10]  # pred's masked conv and its fused layer, on lists
    assert torch.allclose(masked, fused, rtol=1e-5, atol=1e-6) and fused.abs().sum() > 0
    assert torch.allclose(masked, listed, rtol=1e-5, atol=1e-6)


def test_at_tp0_the_fast_step_skips_the_sparsifiers(monkeypatch):
    """Without layer stats at t_p = 0 a sparsifier is the identity: its kernel does not run (before a
    masked conv only the tile mask is made, and none where its input's mask is exact: the graph input's,
    from its increment's kernel), and the outputs stay the NumPy executor's."""
    if "triton" not in INCREMENTAL_EXECUTORS:
        pytest.skip("triton is not installed")
    from evconv.executors import triton_incremental

    launched, masks_made = [], []
    real, real_mask = triton_incremental.sparsify, triton_incremental.tile_mask
    monkeypatch.setattr(triton_incremental, "sparsify", lambda x, *a, **k: launched.append(x.shape) or real(x, *a, **k))
    monkeypatch.setattr(triton_incremental, "tile_mask", lambda x, *a, **k: masks_made.append(x.shape) or real_mask(x, *a, **k))
    frames = [{"voxel": f["voxel"]} for f in random_walk({"voxel": _voxel("triton")}, 3, 0.05, seed=4)]
    for threshold in (0.0, 0.1):
        spec = IncrementalSession(_default("triton"), threshold=threshold)
        gpu = IncrementalSession(_default("triton"), threshold=threshold, executor="triton", layer_stats=False)
        convs = [n for n in gpu.graph.nodes if n.op == "Conv"]
        gpu.executor.dense_convs = {n.name for n in convs[1:]}  # (the masked one reads the input's sparsifier)
        launched.clear()
        masks_made.clear()
        for i, f in enumerate(frames):
            theirs, ours = spec.step(f), gpu.step(f)
            for name in theirs:  # t_p > 0: to within a rounding decision (float differences of the scale)
                limit = 1e-5 if threshold == 0 else 1e-3
                assert np.linalg.norm(ours[name] - theirs[name]) <= limit * np.linalg.norm(theirs[name]), name
            if i == 0:  # a refresh (it makes the carried state's mask)
                launched.clear()
                masks_made.clear()
        per_step = len(launched) // (len(frames) - 1)
        assert per_step == (0 if threshold == 0 else len(gpu.sparsifiers)), threshold
        assert threshold or not masks_made


@pytest.mark.parametrize("gate", ["element", "tile"])
def test_a_gemm_inputs_sparsifier_is_the_kernel_and_follows_numpy(gate, monkeypatch):
    """A Gemm's (N, F) input is gated by the sparsify kernel as (N, F, 1, 1), with and without layer stats:
    each value rounded as the NumPy rule rounds the elements of a value that is not 4-D (whatever the gate),
    one scale per row; a transposed A (its rows are its columns) keeps the torch rule."""
    if "triton" not in INCREMENTAL_EXECUTORS:
        pytest.skip("triton is not installed")
    from evconv.executors import triton_incremental

    launched = []
    real = triton_incremental.sparsify
    monkeypatch.setattr(triton_incremental, "sparsify", lambda x, *a, **k: launched.append(x.shape) or real(x, *a, **k))
    rng = np.random.default_rng(7)
    cases = {"rows": ((3, 70), rng.standard_normal((50, 70)).astype(np.float32), dict(transB=1), (3, 70, 1, 1)),
             "transposed": ((70, 3), rng.standard_normal((70, 5)).astype(np.float32), dict(transA=1), None)}
    for name, (shape, weights, attrs, gated) in cases.items():
        model = ev.load_model(one_node_model("Gemm", [shape, weights], attrs))
        frames = list(random_walk({"in0": shape}, 4, 0.3, seed=2))
        spec = IncrementalSession(model, threshold=0.1, gate=gate)
        ways = [IncrementalSession(model, threshold=0.1, gate=gate, executor="triton", layer_stats=stats)
                for stats in (True, False)]
        launched.clear()
        for f in frames:
            theirs = spec.step(f)["out0"]
            for way in ways:  # (a rounding decision could flip on float differences of the scale: none here)
                assert np.allclose(way.step(f)["out0"], theirs, rtol=1e-5, atol=1e-5), (name, way.executor.collect_stats)
        assert launched == ([gated] * 2 * (len(frames) - 1) if gated else []), name  # (the first step: a refresh)
        want = spec.executor.state[("residual", spec.sparsifiers[0])]
        assert np.abs(want).max() > 0, name
        for way in ways:  # what each holds, element by element
            assert np.allclose(way.executor.state[("residual", way.sparsifiers[0])].cpu().numpy(), want, atol=1e-6), name


@pytest.mark.parametrize("gate", ["element", "tile"])
def test_the_fast_step_fuses_a_relu_into_the_sparsifier_after_it(gate, monkeypatch):
    """Without layer stats, a ReLU whose increment only a sparsifier reads runs inside that sparsifier's
    kernel (no unary launch of its own) and gives the unfused step's outputs (with layer stats every node runs
    on its own); both stay the NumPy executor's to within a rounding decision (1e-3, as elsewhere at t_p > 0)."""
    if "triton" not in INCREMENTAL_EXECUTORS:
        pytest.skip("triton is not installed")
    import torch

    from evconv.executors import triton_incremental
    from evconv.executors.numpy_incremental import NumpyIncrementalExecutor

    launched = []
    real = triton_incremental.unary_increment
    monkeypatch.setattr(triton_incremental, "unary_increment",
                        lambda op, *a, **k: launched.append(op) or real(op, *a, **k))
    frames = [{"voxel": f["voxel"]} for f in random_walk({"voxel": _voxel("triton")}, 3, 0.05, seed=6)]
    spec = IncrementalSession(_default("triton"), threshold=0.1, gate=gate)
    fast = IncrementalSession(_default("triton"), threshold=0.1, gate=gate, executor="triton", layer_stats=False)
    fast.executor.dense_from = None  # every conv masked, as in the eager unfused step (a GPU would time them)
    fast.executor.fuse_layers = False  # (else each ReLU runs inside its conv's layer kernel)
    unfused = IncrementalSession(_default("triton"), threshold=0.1, gate=gate, executor="triton")
    executor = fast.executor
    assert {u.name for u in executor._before.values() if u.op != "Concat"} == {"res1_relu", "res_relu"}
    for f in frames:
        ours, theirs, alone = fast.step(f), spec.step(f), unfused.step(f)
        for name in theirs:
            assert np.linalg.norm(ours[name] - alone[name]) <= 1e-4 * np.linalg.norm(alone[name]), name
            assert np.linalg.norm(ours[name] - theirs[name]) <= 1e-3 * np.linalg.norm(theirs[name]), name
    increment = {"voxel": torch.as_tensor(frames[2]["voxel"] - frames[1]["voxel"]).to(executor.device)}
    for collect, unaries in ((False, len(executor._unary_kernel) - 2), (True, len(executor._unary_kernel))):
        launched.clear()
        executor.collect_stats = collect
        NumpyIncrementalExecutor.step(executor, increment)  # one eager pass (on a GPU, what the graph captures)
        assert len(launched) == unaries, collect


# (the tile gate's layers without layer stats: FireNet's fast case in test_triton_executor_follows_numpy_on_firenet)
@pytest.mark.parametrize("threshold, gate", [(0.0, "element"), (0.1, "element")])
def test_the_fast_step_runs_conv_relu_sparsifier_layers_as_one_kernel(threshold, gate, monkeypatch):
    """Without layer stats, a conv whose increment only a ReLU reads (or only a residual Add the ReLU reads),
    that ReLU and a sparsifier after it run as one conv_gate kernel (the feed-forward model has seven such
    layers, two of whose ReLUs a residual Add reads too, two with the Add inside: their convs launch no
    masked conv, their sparsifiers no sparsify, their Adds no binary kernel), and the prediction conv -> Tanh
    -> flow, with no sparsifier after it, one conv_unary kernel (no unary launch; it sums the output too);
    the outputs are the unfused step's and the NumPy executor's (t_p 0: exact; else to within a rounding
    decision, as above). A conv chosen dense leaves its layer unfused."""
    if "triton" not in INCREMENTAL_EXECUTORS:
        pytest.skip("triton is not installed")
    import torch

    from evconv.executors import triton_incremental
    from evconv.executors.numpy_incremental import NumpyIncrementalExecutor
    from evconv.tools.default_model import build_feedforward_model

    launched = []
    for kernel in ("conv_gate", "conv_unary", "masked_conv", "sparsify", "binary_increment", "unary_increment"):
        real = getattr(triton_incremental, kernel)
        monkeypatch.setattr(triton_incremental, kernel,
                            lambda *a, _kernel=kernel, _real=real, **k: launched.append(_kernel) or _real(*a, **k))
    model = ev.load_model(build_feedforward_model(**_size("triton")), name="ff")
    frames = [{"voxel": f["voxel"]} for f in random_walk({"voxel": _voxel("triton")}, 3, 0.05, seed=8)]
    spec = IncrementalSession(model, threshold=threshold, gate=gate)
    fast = IncrementalSession(model, threshold=threshold, gate=gate, executor="triton", layer_stats=False)
    unfused = IncrementalSession(model, threshold=threshold, gate=gate, executor="triton")
    executor = fast.executor
    executor.dense_from = None  # every layer fused, every other conv masked (a GPU would time them)
    # conv2, conv3: ReLUs read twice; res1b, res2b: conv -> Add -> ReLU; pred -> Tanh -> flow, no sparsifier
    assert executor.fused_convs == {"conv1", "conv2", "res1a", "res1b", "conv3", "res2a", "res2b", "pred"}
    for f in frames:
        ours, theirs, alone = fast.step(f), spec.step(f), unfused.step(f)
        for name in theirs:
            assert np.linalg.norm(ours[name] - alone[name]) <= 1e-4 * np.linalg.norm(alone[name]), name
            limit = 1e-5 if threshold == 0 else 1e-3
            assert np.linalg.norm(ours[name] - theirs[name]) <= limit * np.linalg.norm(theirs[name]), name
    increment = {"voxel": torch.as_tensor(frames[2]["voxel"] - frames[1]["voxel"]).to(executor.device)}
    convs = sum(n.op == "Conv" for n in fast.graph.nodes)
    unaries = []
    for dense, fused, tail, adds in ((set(), 7, 1, 0), ({"res1a"}, 6, 1, 0), ({"res2b"}, 6, 1, 1), ({"pred"}, 7, 0, 0)):
        launched.clear()
        executor.dense_convs = dense
        NumpyIncrementalExecutor.step(executor, increment)  # one eager pass (on a GPU, what the graph captures)
        assert launched.count("conv_gate") == fused and launched.count("conv_unary") == tail
        assert launched.count("masked_conv") == convs - fused - tail - len(dense)
        assert launched.count("sparsify") == (0 if threshold == 0 else len(fast.sparsifiers) - fused), launched
        assert launched.count("binary_increment") == adds
        unaries.append(launched.count("unary_increment"))
    assert unaries[-1] == unaries[0] + 1  # the Tanh's own launch where pred runs dense


def _products_model(kind: str, shape) -> onnx.ModelProto:
    """y = a·(1 - b) + c·d ("gru"); the same with Relu(a) -> e read between the products and the Add, a's
    last reader, whose accumulator update would come before the kernel's ("late"); y = a·b + a·c ("shared")."""
    from onnx import helper, numpy_helper

    mul = lambda x, y, out: helper.make_node("Mul", [x, y], [out], name=out)
    if kind == "shared":
        nodes = [mul("a", "b", "p"), mul("a", "c", "q")]
    else:
        nodes = [helper.make_node("Sub", ["one", "b"], ["s"], name="s"), mul("a", "s", "p"), mul("c", "d", "q")]
    nodes += [helper.make_node("Relu", ["a"], ["e"], name="e")] if kind == "late" else []
    nodes += [helper.make_node("Add", ["p", "q"], ["y"], name="y")]
    value = lambda name: helper.make_tensor_value_info(name, onnx.TensorProto.FLOAT, list(shape))
    graph = helper.make_graph(nodes, kind, [value(v) for v in "abcd" if kind != "shared" or v != "d"],
                              [value("y")] + ([value("e")] if kind == "late" else []),
                              [numpy_helper.from_array(np.ones((1,), np.float32), "one")])
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)], ir_version=8)


@pytest.mark.parametrize("kind, group", [("gru", ["s", "p", "q", "y"]), ("late", None), ("shared", ["p", "q", "y"])])
def test_a_sum_of_products_is_one_kernel_where_its_accumulators_allow(kind, group):
    """The fast step's product_sum kernel follows the NumPy executor; a factor whose last reader comes between
    its product and the Add (its accumulator updated there) keeps the nodes apart; a factor in both products
    is read before its one update."""
    if "triton" not in INCREMENTAL_EXECUTORS:
        pytest.skip("triton is not installed")
    shape = (1, 5, 6, 9)
    model = ev.load_model(_products_model(kind, shape), name=kind)
    frames = random_walk({v.name: shape for v in model.inputs}, 4, 0.3, seed=2)
    spec = IncrementalSession(model, threshold=0.0)
    fast = IncrementalSession(model, threshold=0.0, executor="triton", layer_stats=False)
    assert [[n.name for n in g.nodes] for g in fast.executor._product_sums.values()] == ([group] if group else [])
    for f in frames:
        ours, theirs = fast.step(f), spec.step(f)
        for name in theirs:
            np.testing.assert_allclose(ours[name], theirs[name], rtol=1e-5, atol=1e-6)


def _biased_convs_model(height: int, width: int) -> onnx.ModelProto:
    """voxel -> conv -> Add(bias) -> Relu -> conv -> Sub(bias) -> Relu -> y, the biases separate nodes (as some
    exporters write them), and conv -> Sub(constant - conv) -> Relu -> z, which negates its increment."""
    from onnx import helper, numpy_helper

    rng = np.random.default_rng(5)
    weights = {"w1": rng.standard_normal((6, 3, 3, 3)) * 0.4, "b1": rng.standard_normal((1, 6, 1, 1)),
               "w2": rng.standard_normal((6, 6, 3, 3)) * 0.3, "b2": rng.standard_normal((1, 6, 1, 1)),
               "w3": rng.standard_normal((4, 6, 1, 1)), "b3": rng.standard_normal((1, 4, 1, 1))}
    conv = dict(kernel_shape=[3, 3], pads=[1, 1, 1, 1])
    nodes = [helper.make_node("Conv", ["voxel", "w1"], ["c1"], name="conv1", **conv),
             helper.make_node("Add", ["c1", "b1"], ["a1"], name="bias1"),
             helper.make_node("Relu", ["a1"], ["r1"], name="relu1"),
             helper.make_node("Conv", ["r1", "w2"], ["c2"], name="conv2", **conv),
             helper.make_node("Sub", ["c2", "b2"], ["a2"], name="bias2"),
             helper.make_node("Relu", ["a2"], ["y"], name="relu2"),
             helper.make_node("Conv", ["r1", "w3"], ["c3"], name="conv3", kernel_shape=[1, 1]),
             helper.make_node("Sub", ["b3", "c3"], ["a3"], name="negated"),
             helper.make_node("Relu", ["a3"], ["z"], name="relu3")]
    value = lambda name, c: helper.make_tensor_value_info(name, onnx.TensorProto.FLOAT, [1, c, height, width])
    graph = helper.make_graph(nodes, "biased", [value("voxel", 3)], [value("y", 6), value("z", 4)],
                              [numpy_helper.from_array(w.astype(np.float32), name) for name, w in weights.items()])
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)], ir_version=8)


@pytest.mark.parametrize("threshold", [0.0, 0.1])
def test_a_bias_after_a_conv_stays_inside_its_layer(threshold, monkeypatch):
    """A conv's bias as its own Add or Sub of a constant (its increment passes as it is) is part of the conv's
    layer: conv1 -> bias1 -> relu1 -> sparsifier one conv_gate kernel, conv2 -> bias2 -> relu2 -> y one
    conv_unary kernel; conv3 -> constant - conv3 (the increment negated) -> relu3 is no layer. The fast step
    follows the NumPy executor (t_p 0: exact; else to within a rounding decision)."""
    if "triton" not in INCREMENTAL_EXECUTORS:
        pytest.skip("triton is not installed")
    from evconv.executors import triton_incremental

    launched = []
    for kernel in ("conv_gate", "conv_unary", "masked_conv", "unary_increment"):
        real = getattr(triton_incremental, kernel)
        monkeypatch.setattr(triton_incremental, kernel,
                            lambda *a, _kernel=kernel, _real=real, **k: launched.append(_kernel) or _real(*a, **k))
    model = ev.load_model(_biased_convs_model(**TINY), name="biased")
    frames = [{"voxel": f["voxel"]} for f in random_walk({"voxel": (1, 3, TINY["height"], TINY["width"])}, 4, 0.2,
                                                          seed=4)]
    spec = IncrementalSession(model, threshold=threshold)
    fast = IncrementalSession(model, threshold=threshold, executor="triton", layer_stats=False)
    fast.executor.dense_from = None
    assert {conv: [n.name for n in layer.nodes] for conv, layer in fast.executor._layers.items()} == \
        {"conv1": ["conv1", "bias1", "relu1"], "conv2": ["conv2", "bias2", "relu2"]}
    for i, f in enumerate(frames):
        launched.clear()
        ours, theirs = fast.step(f), spec.step(f)
        if i:  # (step 0 is a refresh)
            assert sorted(launched) == ["conv_gate", "conv_unary", "masked_conv", "unary_increment"], launched
        limit = 1e-5 if threshold == 0 else 1e-3
        for name in theirs:
            assert np.linalg.norm(ours[name] - theirs[name]) <= limit * np.linalg.norm(theirs[name]), (i, name)
    assert np.linalg.norm(ours["y"]) > 0 and np.linalg.norm(ours["z"]) > 0


@pytest.mark.parametrize("threshold", [0.0, 0.1])
def test_the_fast_step_runs_a_convgru_new_state_as_one_kernel(threshold, monkeypatch):
    """Without layer stats, the ConvGRU's new state (1 - z)·h + z·n (a Sub of a constant, two Muls, an Add:
    three binary kernels and a torch negation) is computed in the candidate layer's kernel (conv -> Tanh is
    n; a product_sum kernel where that layer runs apart), and each Concat is read from its
    inputs inside the sparsifier after it, the reset product h·r that one reads too (t_p 0, where that
    sparsifier is the identity: one concat kernel, the copy and its mask); steps with and without layer stats interleave on one session (the accumulators
    stay the unfused step's) and follow the NumPy executor (t_p 0: exact; else to within a rounding
    decision). fuse_layers=False runs the four nodes on their own. No kernel makes the state input's
    increment: the kernel of the Add writes the next step's (a refresh puts the refreshed state less the fed
    one there), and the state's previous value stays the NumPy executor's."""
    if "triton" not in INCREMENTAL_EXECUTORS:
        pytest.skip("triton is not installed")
    from evconv.executors import triton_incremental

    launched = []
    for kernel in ("product_sum_increment", "binary_increment", "concat", "sparsify", "input_increment", "conv_unary"):
        real = getattr(triton_incremental, kernel)
        monkeypatch.setattr(triton_incremental, kernel, lambda *a, _kernel=kernel, _real=real, **k: launched.append(
            _kernel + "+concat" * (k.get("concat") is not None)
            + "+product" * (k.get("concat_product") is not None or _kernel == "conv_unary" and k.get("product") is not None)
            + "+difference" * bool(k.get("difference")))
            or _real(*a, **k))
    frames = [{"voxel": f["voxel"]} for f in random_walk({"voxel": _voxel("triton")}, 7, 0.05, seed=9)]
    spec = IncrementalSession(_default("triton"), threshold=threshold, refresh_every=3)
    gpu = IncrementalSession(_default("triton"), threshold=threshold, executor="triton", layer_stats=False,
                             refresh_every=3)
    executor = gpu.executor
    executor.dense_from = None
    assert [[n.name for n in g.nodes] for g in executor._product_sums.values()] == \
        [["gru_1mz", "gru_keep", "gru_zn", "state_out"]]
    assert executor._carried == {"state_out": "state"}
    states = []
    for i, f in enumerate(frames):
        executor.collect_stats = i == 2  # (steps 0 and 3 are refreshes)
        executor.fuse_layers = i != 5
        launched.clear()
        ours, theirs = gpu.step(f), spec.step(f)
        if i % 3:
            assert "input_increment+difference" not in launched, launched  # (the voxel input's may run)
            fused = not executor.collect_stats and executor.fuse_layers
            assert launched.count("conv_unary+product") == fused and "product_sum_increment" not in launched
            # unfused: gru_rh, the four, and res_add (in the res2 layer's kernel when fused); without layer
            # stats gru_rh inside the kernel that reads its Concat (the sparsifier's, or the concat's at t_p 0)
            concats = 2 if threshold == 0 or executor.collect_stats else 0
            assert launched.count("binary_increment") == (0 if fused else 4) + executor.collect_stats, launched
            assert (launched.count("concat"), launched.count("sparsify+concat"),
                    launched.count("sparsify+product")) == (concats, (2 - concats) // 2, (2 - concats) // 2), launched
        limit = 1e-5 if threshold == 0 else 1e-3
        for name in theirs:
            assert np.linalg.norm(ours[name] - theirs[name]) <= limit * np.linalg.norm(theirs[name]), (i, name)
        previous, want = executor.previous_inputs(["state"])["state"], spec.executor.previous_inputs()["state"]
        assert np.linalg.norm(previous - want) <= limit * np.linalg.norm(want), i
        states.append(ours["state_out"])
    assert not np.allclose(states[1], states[2]) and not np.allclose(states[4], states[6])  # the state moved


@pytest.mark.parametrize("swap_add,swap_mul", [(True, True), (True, False), (False, True)])
def test_the_candidate_layers_kernel_takes_its_factor_in_any_place(swap_add, swap_mul):
    """The new state's Add and the candidate's Mul with their inputs in either order (z·n or n·z, first or
    second product): the candidate layer's kernel computes the sum, and the fast step follows the NumPy
    executor at t_p 0."""
    if "triton" not in INCREMENTAL_EXECUTORS:
        pytest.skip("triton is not installed")
    proto = build_default_model(**_size("triton"))
    for node in proto.graph.node:
        if (node.name, node.op_type) in (("state_out", "Add"), ("gru_zn", "Mul")) and \
                (swap_add if node.op_type == "Add" else swap_mul):
            node.input[:] = node.input[::-1]
    model = ev.load_model(proto, name="swapped")
    frames = [{"voxel": f["voxel"]} for f in random_walk({"voxel": _voxel("triton")}, 3, 0.05, seed=3)]
    spec = IncrementalSession(model, threshold=0.0)
    fast = IncrementalSession(model, threshold=0.0, executor="triton", layer_stats=False)
    fast.executor.dense_from = None
    assert [layer.conv.name for layer in fast.executor._product_layers.values()] == ["gru_candidate"]
    for f in frames:
        ours, theirs = fast.step(f), spec.step(f)
        for name in theirs:
            assert np.linalg.norm(ours[name] - theirs[name]) <= 1e-5 * np.linalg.norm(theirs[name]), name


def test_a_state_read_after_its_new_value_is_not_carried():
    """The state input read again after the new state is made (a graph output state·state_out): its
    increment is still needed then, so it is not carried (its increment kernel runs), the candidate layer's
    kernel writes the new state's increment into planned buffers of its own, and the fast step follows the
    NumPy executor at t_p 0."""
    if "triton" not in INCREMENTAL_EXECUTORS:
        pytest.skip("triton is not installed")
    from onnx import helper

    proto = build_default_model(**_size("triton"))
    proto.graph.node.append(helper.make_node("Mul", ["state", "state_out"], ["late"], name="late"))
    proto.graph.output.append(helper.make_tensor_value_info("late", onnx.TensorProto.FLOAT, None))
    model = ev.load_model(proto, name="late")
    frames = [{"voxel": f["voxel"]} for f in random_walk({"voxel": _voxel("triton")}, 4, 0.05, seed=6)]
    spec = IncrementalSession(model, threshold=0.0, refresh_every=3)
    fast = IncrementalSession(model, threshold=0.0, executor="triton", layer_stats=False, refresh_every=3)
    fast.executor.dense_from = None
    assert not fast.executor._carried and len(fast.executor._product_layers) == 1
    for f in frames:
        ours, theirs = fast.step(f), spec.step(f)
        for name in theirs:
            assert np.linalg.norm(ours[name] - theirs[name]) <= 1e-5 * np.linalg.norm(theirs[name]), name
    assert np.linalg.norm(theirs["late"]) > 0


def _decoder_model(up2_mode: str = "nearest"):
    """conv -> ReLU -> MaxPool -> conv -> ReLU, both upsampled by Resize and concatenated with the first ReLU
    (three inputs) -> conv: a UNet decoder's shape, 8 x 12."""
    from onnx import helper, numpy_helper
    rng = np.random.default_rng(0)
    inits = [numpy_helper.from_array((rng.standard_normal(s) * 0.3).astype(np.float32), n)
             for n, s in (("w0", (8, 3, 3, 3)), ("w1", (8, 8, 3, 3)), ("w2", (2, 24, 3, 3)))]
    inits.append(numpy_helper.from_array(np.array([1, 1, 2, 2], np.float32), "scales"))
    pads = dict(pads=[1, 1, 1, 1])
    nodes = [helper.make_node("Conv", ["x", "w0"], ["a"], name="enc", **pads),
             helper.make_node("Relu", ["a"], ["ar"], name="enc_relu"),
             helper.make_node("MaxPool", ["ar"], ["p"], name="pool", kernel_shape=[2, 2], strides=[2, 2]),
             helper.make_node("Conv", ["p", "w1"], ["b"], name="mid", **pads),
             helper.make_node("Relu", ["b"], ["br"], name="mid_relu"),
             helper.make_node("Resize", ["br", "", "scales"], ["u"], name="up", mode="nearest"),
             helper.make_node("Resize", ["p", "", "scales"], ["u2"], name="up2", mode=up2_mode),
             helper.make_node("Concat", ["u", "ar", "u2"], ["c"], name="cat", axis=1),
             helper.make_node("Conv", ["c", "w2"], ["out"], name="dec", **pads)]
    graph = helper.make_graph(nodes, "decoder", [helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1, 3, 8, 12])],
                              [helper.make_tensor_value_info("out", onnx.TensorProto.FLOAT, [1, 2, 8, 12])], inits)
    return ev.load_model(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)], ir_version=8))


@pytest.mark.parametrize("up2_mode", ["nearest", "linear"])
def test_a_decoders_resizes_run_inside_its_concat_kernel_and_no_mask_is_made_that_nothing_reads(up2_mode):
    """Without layer stats a decoder's nearest Resizes, which only its three-input Concat reads, run inside
    the Concat's kernel (no launch, no copy of theirs); a linear one through torch, with no tile-mask kernel
    (the Concat kernel makes its mask from its data); the MaxPool's mask, which a sparsifier kernel reads,
    still gets one. The outputs stay the NumPy executor's (t_p 0.1), steps with layer stats (every node on
    its own) interleaved."""
    if "triton" not in INCREMENTAL_EXECUTORS:
        pytest.skip("triton is not installed")
    from evconv.tools.count_launches import count_by_node

    model = _decoder_model(up2_mode)
    launches = count_by_node(model, threshold=0.1)
    assert launches["pool", "tile_mask"] == launches["cat", "concat"] == 1, launches
    resizes = {kernel for node, kernel in launches if node in ("up", "up2")}
    assert (resizes == set()) if up2_mode == "nearest" else (resizes and all(k.startswith("torch ") for k in resizes)), \
        launches
    assert not any(kernel in ("tile_mask", "torch cat") for node, kernel in launches if node != "pool"), launches
    frames = list(random_walk({"x": (1, 3, 8, 12)}, 6, 0.3, seed=5))
    spec = IncrementalSession(model, threshold=0.1)
    fast = IncrementalSession(model, threshold=0.1, executor="triton", layer_stats=False)
    assert fast.executor._unread_masks.keys() == (set() if up2_mode == "nearest" else {"u2"})
    for k, f in enumerate(frames):
        fast.executor.collect_stats = k % 3 == 2
        np.testing.assert_allclose(fast.step(f)["out"], spec.step(f)["out"], rtol=1e-5, atol=1e-5)


def test_count_launches_counts_the_fast_steps_kernels(capsys):
    """tools/count_launches on the bundled recurrent model: the fused step launches no unary kernel, fewer
    than half the unfused step's kernels; unfused, each conv is a masked conv's two kernels; the counts
    name launchers and torch ops only; by node, they add up to the fused step's, each a graph node's: none is
    the step's own (the voxel input's sparsifier advances that input, the new state's kernel writes the
    next step's state increment); the candidate layer's kernel runs at the new state's turn."""
    if "triton" not in INCREMENTAL_EXECUTORS:
        pytest.skip("triton is not installed")
    import json
    from collections import Counter

    from evconv.tools import count_launches

    assert count_launches.main(["--size", "8", "--json", "--by-node"]) == 0
    ways = json.loads(capsys.readouterr().out)
    fused, unfused, nodes = ways["fused"], ways["unfused"], ways.pop("nodes")
    assert sum((Counter(k) for k in nodes.values()), Counter()) == Counter(fused["kernels"])
    names = {n.name for n in build_default_model(height=8, width=8).graph.node}
    # (a sparsifier is named after the node it feeds)
    assert nodes["head__sparsify"] == {"sparsify": 1} and nodes["state_out"] == {"conv_unary": 1}, nodes
    assert "gru_n" not in nodes, nodes
    assert {n.removesuffix("__sparsify") for n in nodes} <= names, nodes
    assert fused["total"] == sum(fused["kernels"].values()) and 2 * fused["total"] < unfused["total"], ways
    assert "unary_increment" not in fused["kernels"] and unfused["kernels"]["unary_increment"] > 0
    convs = sum(n.op_type == "Conv" for n in build_default_model(height=8, width=8).graph.node)
    assert unfused["kernels"]["masked_conv"] == 2 * convs
    assert all(k in count_launches.LAUNCHERS or k.startswith("torch ") for w in ways.values() for k in w["kernels"])
    # every conv dense (the card's way at full activity): the ConvGRU's gates one torch conv, their
    # nonlinearities and the head's ReLU inside the product sum's and Concats' kernels
    assert count_launches.main(["--size", "8", "--json", "--dense", "--threshold", "0"]) == 0
    dense = json.loads(capsys.readouterr().out)
    assert dense["fused"]["kernels"]["torch convolution"] == convs - 1
    assert dense["fused"]["kernels"]["unary_increment"] == dense["unfused"]["kernels"]["unary_increment"] - 4


def test_warm_up_compiles_without_moving_the_state():
    """warm_up (what the profiler runs before it times steps) is an eager step on zero input increments with
    the state kept: a session warmed up before its first step and mid-stream (where the recurrent state's
    increment is not zero) gives the same outputs as one that was not."""
    if "triton" not in INCREMENTAL_EXECUTORS:
        pytest.skip("triton is not installed")
    frames = [{"voxel": f["voxel"]} for f in random_walk({"voxel": _voxel("triton")}, 3, 0.05, seed=9)]
    warmed, plain = (IncrementalSession(_default("triton"), threshold=0.1, executor="triton") for _ in range(2))
    for i, f in enumerate(frames):
        if i in (0, 2):
            warmed.warm_up()
        ours, theirs = warmed.step(f), plain.step(f)
        for name in theirs:
            np.testing.assert_array_equal(ours[name], theirs[name], err_msg=f"{name}, step {i}")


def test_warm_up_builds_the_refresh_so_no_step_does(monkeypatch):
    """warm_up also builds the dense refresh's onnxruntime session (with the intermediates exposed): a
    warmed-up session's refreshes build none, an unwarmed one's first refresh does; the outputs are the same."""
    import evconv.incremental as incremental

    built = []
    build = incremental.onnxruntime_session
    monkeypatch.setattr(incremental, "onnxruntime_session", lambda *a, **k: built.append(1) or build(*a, **k))
    frames = [{"voxel": f["voxel"]} for f in random_walk({"voxel": _voxel("numpy")}, 4, 0.05, seed=3)]
    warmed, plain = (IncrementalSession(_default("numpy"), threshold=0.1, refresh_every=2) for _ in range(2))
    warmed.warm_up()
    assert len(built) == 1
    for f in frames:
        ours = warmed.step(f)
        np.testing.assert_array_equal(ours["image"], plain.step(f)["image"])
    assert len(built) == 2 and warmed.history[0].refreshed and warmed.history[2].refreshed


def test_a_torch_refresh_on_the_triton_executors_device_stays_there_and_is_exact(monkeypatch):
    """refresh_with="torch" refreshes the GPU executor on its own device (run_captured: no NumPy round
    trip); every other step is a refresh, which gives the NumPy session's outputs exactly (between them the
    rounding decisions may differ by float differences of the scale, as in the FireNet test)."""
    if "triton" not in INCREMENTAL_EXECUTORS:
        pytest.skip("triton is not installed")
    from evconv.executors.torch_ref import TorchDenseExecutor

    def no_host_round_trip(*args, **kwargs):
        raise AssertionError("the refresh went through the host")

    monkeypatch.setattr(TorchDenseExecutor, "run", no_host_round_trip)
    frames = [{"voxel": f["voxel"]} for f in random_walk({"voxel": _voxel("triton")}, 5, 0.05, seed=5)]
    gpu = IncrementalSession(_default("triton"), threshold=0.1, refresh_every=2, executor="triton", refresh_with="torch",
                             overlap_refresh=False)  # (on a GPU the default overlaps: the flags below would lag)
    spec = IncrementalSession(_default("triton"), threshold=0.1, refresh_every=2)
    assert gpu._dense_executor.device == gpu.executor.device
    for f in frames:
        theirs, ours = spec.step(f), gpu.step(f)
        tol = 1e-5 if gpu.history[-1].refreshed else 1e-3
        for name in theirs:
            assert np.linalg.norm(ours[name] - theirs[name]) <= tol * np.linalg.norm(theirs[name]), name
    assert [s.refreshed for s in gpu.history] == [True, False, True, False, True]


def test_an_overlapped_refresh_loads_its_steps_dense_pass_before_the_next_step(executor):
    """overlap_refresh: a due refresh's dense pass (of that step's inputs and the state before it) runs beside
    the step's incremental pass, whose output the step returns, and is loaded before the next step's
    increment. Equal step by step to the same done by hand on a session that never refreshes (the dense
    values taken before the step, loaded after it), over a recurrent stream with refreshes at t_p 0.3 (a
    different order would round differently); the overlapped session fed from one buffer, overwritten each
    step (as an event stream's); the Triton executor refreshed by torch on its device (on a GPU its
    sparsifiers' scales sum in float64 whatever order the programs' atomics come in: when they summed in
    float32, two sessions on an H100 rounded 6 of 560 values apart)."""
    every, steps = (2, 4) if interpreted(executor) else (3, 8)
    frames = [{"voxel": f["voxel"]} for f in random_walk({"voxel": _voxel(executor)}, steps, 0.05, seed=7)]
    on_device = executor == "triton"
    options = dict(threshold=0.3, executor=executor, refresh_with="torch" if on_device else "onnxruntime")
    overlapped = IncrementalSession(_default(executor), refresh_every=every, overlap_refresh=True, **options)
    by_hand = IncrementalSession(_default(executor), refresh_every=0, **options)
    started, buffer = None, np.zeros_like(frames[0]["voxel"])
    for n, frame in enumerate(frames):
        buffer[...] = frame["voxel"]
        if started:
            by_hand.executor.load_dense(*started)
        started = None
        if n and n % every == 0:
            full = {k: v.clone() if on_device else np.array(v)
                    for k, v in by_hand.executor.dense_feeds(frame, on_device=on_device).items()}
            started = by_hand.dense_values(full), full
        theirs, ours = by_hand.step(frame), overlapped.step({"voxel": buffer})
        for name in theirs:
            np.testing.assert_allclose(ours[name], theirs[name], rtol=1e-6, atol=1e-6, err_msg=f"{name}, step {n}")
    assert [s.refresh_started for s in overlapped.history] == [n > 0 and n % every == 0 for n in range(steps)]
    assert [s.refreshed for s in overlapped.history] == [True] + [False] * (steps - 1)


def test_a_precision_an_executor_lacks_is_refused_by_name():
    with pytest.raises(ev.EvconvError, match="precision 'fp16': the NumPy executor computes in fp32"):
        IncrementalSession(_default(), precision="fp16")
    if "triton" in INCREMENTAL_EXECUTORS:
        with pytest.raises(ev.EvconvError, match="precision 'bf16': the Triton executor's are fp32, tf32, fp16"):
            IncrementalSession(_default("triton"), executor="triton", precision="bf16")


def test_layer_device_times_name_every_node_and_leave_the_state():
    if "triton" not in INCREMENTAL_EXECUTORS:
        pytest.skip("triton is not installed")
    frames = [{"voxel": f["voxel"]} for f in random_walk({"voxel": _voxel("triton")}, 3, 0.05)]
    session = IncrementalSession(_default("triton"), threshold=0.0, executor="triton")
    for f in frames[:2]:
        before = dict(session.step(f))
    times = session.executor.layer_device_ms(session.executor.increments_from(frames[2]), repeats=1)
    assert list(times) == [n.name for n in session.graph.nodes] and all(t >= 0 for t in times.values())
    # on a GPU a node that launches nothing takes 0 (a t_p 0 sparsifier before a dense conv, a bias Add, a fused
    # layer's nodes: their kernel's time is the node's at whose turn it runs, a dense conv computed with another)
    fused, together = session.executor.fused_nodes, session.executor.dense_together
    assert all(times[n.name] > 0 for n in session.graph.nodes
               if n.op in ("Conv", "Relu", "Sigmoid", "Tanh") and n.name not in fused and n.name not in together)
    assert np.array_equal(dict(session.executor.outputs())["image"], before["image"])  # the state restored
    reference = IncrementalSession(_default("triton"), threshold=0.0)
    for f in frames:
        expected = reference.step(f)["image"]
    assert np.allclose(session.step(frames[2])["image"], expected, rtol=1e-5, atol=1e-6)


def test_device_time_goes_to_the_range_its_kernels_ran_in():
    if "triton" not in INCREMENTAL_EXECUTORS:
        pytest.skip("triton is not installed")
    from evconv.executors.triton_incremental import device_time_by_range

    ranges = [("b", 20.0, 35.0, 1.0), ("a", 0.0, 10.0, 1.0), ("c", 40.0, 41.0, 1.0)]  # (name, start, end, cpu us)
    kernels = [(1.0, 4.0), (5.0, 9.5), (21.0, 22.0), (9.5, 10.5),  # the last ends past its range: its middle is in
               (36.0, 38.0), (100.0, 101.0), (-5.0, -4.0)]  # between, after and before every range: no node's
    assert device_time_by_range(ranges, kernels) == {"a": 3.0 + 4.5 + 1.0, "b": 1.0}
    assert device_time_by_range([], kernels) == {}


@pytest.mark.parametrize("name", sorted(CASES) + sorted(CHAINS))
def test_every_op_increment_matches_dense(name, executor):
    """t_p = 0: each op's increment rule, over random-walk steps, equals onnxruntime's dense output."""
    model = ev.load_model(op_model(name))
    skip_unless_onnxruntime_loads(model.proto)
    session = IncrementalSession(model, threshold=0.0, refresh_every=1000, executor=executor)
    shapes = {s.name: s.shape for s in model.inputs}
    rows = validate(session, random_walk(shapes, 3 if interpreted(executor) else 6, 0.2, seed=3))
    assert max(r["rel_l2"] for r in rows) <= 1e-5, rows


@pytest.mark.parametrize("name", sorted(BOOLEAN))
def test_a_boolean_from_the_stream_is_refused_naming_its_node(name):
    with pytest.raises(IncrementalOpError, match=r"node '\w+' \(Greater\) computes the boolean 'g' from the stream"):
        IncrementalSession(ev.load_model(BOOLEAN[name]()), threshold=0.0)


@pytest.mark.parametrize("name, fused", [("softplus_threshold", [("Elementwise", Kind.ACCUMULATOR)]),
                                         ("where_greater", [("Elementwise", Kind.DENSE)]),
                                         ("non_finite_to_zero", [("Elementwise", Kind.ACCUMULATOR)] * 2)])
def test_a_boolean_region_is_one_elementwise_node_of_its_numeric_inputs(name, fused):
    """Where(x > 20, x, Softplus(x)) reads one variable once Softplus joins it: a unary increment; Where(x > c,
    x, y) reads two: dense; nan_to_num's two regions, each of one value."""
    graph = ev.load_model(CHAINS[name]()).bind()
    rules = {n.name: rule_for(graph, n) for n in graph.nodes}
    assert [(n.op, rules[n.name].kind) for n in graph.nodes if n.op == "Elementwise"] == fused
    assert not any(graph.values[v].dtype == bool for n in graph.nodes for v in n.outputs)


def test_a_quantize_dequantize_pair_on_the_stream_is_one_unary_node():
    """A QDQ conv's pairs: each pair's integers stay inside one Elementwise node (one accumulator, of the float
    input), and no integer value is left on the stream."""
    graph = ev.load_model(CHAINS["qdq_conv"]()).bind()
    pairs = [n for n in graph.nodes if n.op == "Elementwise"]
    assert pairs and all([sub.op for sub in n.attrs["nodes"]] == ["QuantizeLinear", "DequantizeLinear"] for n in pairs)
    assert all(rule_for(graph, n).kind is Kind.ACCUMULATOR for n in pairs)
    assert not any(np.issubdtype(graph.values[v].dtype, np.integer) for n in graph.nodes for v in n.outputs)


def test_a_float16_model_runs_widened_to_float32_exactly(executor):
    """A float16 export (weights, a Constant, a Cast to float16 inside): load_model widens it, float16 feeds are
    taken, the outputs are float32, and at t_p 0 the steps equal onnxruntime's run of the widened model."""
    from onnx import helper, numpy_helper
    half = onnx.TensorProto.FLOAT16
    weights = (np.random.default_rng(0).standard_normal((4, 2, 3, 3)) * 0.3).astype(np.float16)
    nodes = [helper.make_node("Conv", ["x", "w"], ["c"], pads=[1, 1, 1, 1]), helper.make_node("Relu", ["c"], ["r"]),
             helper.make_node("Cast", ["r"], ["h"], to=half),
             helper.make_node("Constant", [], ["k"], value=numpy_helper.from_array(np.array(0.5, np.float16))),
             helper.make_node("Mul", ["h", "k"], ["y"])]
    graph = helper.make_graph(nodes, "half", [helper.make_tensor_value_info("x", half, [1, 2, 8, 8])],
                              [helper.make_tensor_value_info("y", half, [1, 4, 8, 8])], [numpy_helper.from_array(weights, "w")])
    model = ev.load_model(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)], ir_version=8))
    assert model.float16_inputs == {"x"} and model.inputs[0].dtype == np.float32
    steps = [{"x": feed["x"].astype(np.float16)} for feed in random_walk({"x": (1, 2, 8, 8)}, 4, 0.2, seed=6)]
    assert ev.compare_with_onnxruntime(model, steps[0])["worst_rel_l2"] <= 1e-6
    session = IncrementalSession(model, threshold=0.0, refresh_every=1000, executor=executor)
    assert max(r["rel_l2"] for r in validate(session, iter(steps))) <= 1e-5
    assert session.step(steps[0])["y"].dtype == np.float32


def test_shared_readers_update_each_accumulator_once(executor):
    """x read by two nonlinearities and by x * x, x * y and x - y: each accumulator is updated once, by its
    last reader (the fused kernels of the Triton executor update in their own pass)."""
    from onnx import helper
    nodes = [helper.make_node("Mul", ["x", "x"], ["xx"]), helper.make_node("Sub", ["x", "y"], ["d"]),
             helper.make_node("Mul", ["d", "y"], ["dy"]), helper.make_node("Sigmoid", ["x"], ["s"]),
             helper.make_node("Tanh", ["x"], ["t"]), helper.make_node("Mul", ["s", "t"], ["st"]),
             helper.make_node("Add", ["st", "xx"], ["u"]), helper.make_node("Add", ["u", "dy"], ["out"])]
    shape = [1, 5, 7, 9]
    graph = helper.make_graph(nodes, "shared", [helper.make_tensor_value_info(n, onnx.TensorProto.FLOAT, shape)
                                                for n in ("x", "y")],
                              [helper.make_tensor_value_info("out", onnx.TensorProto.FLOAT, shape)])
    model = ev.load_model(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)], ir_version=8))
    session = IncrementalSession(model, threshold=0.0, refresh_every=1000, executor=executor)
    rows = validate(session, random_walk({"x": shape, "y": shape}, 4, 0.3, seed=5))
    assert max(r["rel_l2"] for r in rows) <= 1e-5, rows


def test_a_depthwise_conv_keeps_each_channel_blocks_mask_and_the_pointwise_conv_reads_only_the_active(executor):
    """Depthwise 3x3, Relu, pointwise 1x1 (a MobileNet block), 64 channels in two blocks of 32: a change in
    the first block's channels reaches only the first block of the depthwise output (its own tile), so the
    pointwise conv computes that block's 32 channels and not the idle block's; exact against onnxruntime,
    and so is the Triton executor's fast step, whose depthwise layer is one fused kernel."""
    from onnx import helper
    rng = np.random.default_rng(7)
    inits = [onnx.numpy_helper.from_array(rng.standard_normal(s).astype(np.float32), n)
             for n, s in (("dw", (64, 1, 3, 3)), ("pw", (16, 64, 1, 1)))]
    nodes = [helper.make_node("Conv", ["x", "dw"], ["d"], name="depthwise", group=64, pads=[1] * 4),
             helper.make_node("Relu", ["d"], ["r"]), helper.make_node("Conv", ["r", "pw"], ["out"], name="pointwise")]
    x_info, out_info = (helper.make_tensor_value_info(name, onnx.TensorProto.FLOAT, [1, c, 8, 8])
                        for name, c in (("x", 64), ("out", 16)))
    graph = helper.make_graph(nodes, "separable", [x_info], [out_info], inits)
    model = ev.load_model(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)], ir_version=8))
    session = IncrementalSession(model, threshold=0.0, refresh_every=1000, executor=executor)
    x = rng.standard_normal((1, 64, 8, 8)).astype(np.float32)
    moved = x.copy()
    moved[0, 3:20, 5, 6] += 1.0  # channels of the first block, one pixel: its 3x3 reach stays in tile (1, 1)
    rows = validate(session, [{"x": x}, {"x": moved}])
    layers = {l.node: l for l in session.history[-1].layers}
    assert layers["depthwise"].active_tiles == layers["pointwise"].active_tiles == 1
    assert layers["pointwise"].executed_flops == 2 * 16 * 32 * 16  # tile pixels x block channels x outputs
    rows += validate(session, random_walk({"x": (1, 64, 8, 8)}, 2, 0.05, seed=4))
    if executor == "triton":  # the fast step: depthwise conv, Relu and the next sparsifier one kernel
        fast = IncrementalSession(model, threshold=0.0, refresh_every=1000, executor=executor, layer_stats=False)
        assert fast.executor.fused_layers == {"depthwise", "pointwise"}  # (the second: its output sum)
        rows += validate(fast, [{"x": x}, {"x": moved}, *random_walk({"x": (1, 64, 8, 8)}, 2, 0.05, seed=5)])
    assert max(r["rel_l2"] for r in rows) <= 1e-5, rows


# ---------------------------------------------------------------- properties
@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.01, 1.0), st.integers(1, 12))
def test_sparsifier_invariant(seed, threshold, steps):
    """Sum of emitted increments + residual == sum of input increments; nothing is emitted where x↑ is 0 (an
    unchanged value holds its residual, so rounding never activates a tile t_p = 0 leaves empty);
    |residual| <= k/2 with the step's k where x↑ changed, with the largest k so far elsewhere."""
    model = ev.load_model(one_node_model("Conv", [(1, 3, 7, 9), np.ones((2, 3, 3, 3), np.float32)]))
    session = IncrementalSession(model, threshold=threshold)
    executor, name = session.executor, session.sparsifiers[0]
    rng = np.random.default_rng(seed)
    x0 = rng.standard_normal((1, 3, 7, 9)).astype(np.float32)
    executor.load_dense({"out0": np.zeros((1, 2, 5, 7), np.float32), "in0": x0}, {"in0": x0})
    node = next(n for n in executor.graph.nodes if n.op == "Sparsify")
    total_in, total_out, largest_k = np.zeros((1, 3, 7, 9)), np.zeros((1, 3, 7, 9)), 0.0
    for _ in range(steps):
        x = (rng.standard_normal((1, 3, 7, 9)) * rng.choice([0.01, 1, 10])).astype(np.float32)
        x[rng.random(x.shape) < 0.5] = 0
        k = threshold * float(executor.state[("scale", name)][0])
        largest_k = max(largest_k, k)
        (y,), (mask,), _ = executor._sparsify(node, x)
        total_in += x
        total_out += y
        residual = executor.state[("residual", name)]
        assert not y[x == 0].any()
        ulps = 4 * np.spacing(np.abs(x) + np.abs(y))  # float32 rounding of x_c - y where k << |x|
        bound = np.where(x != 0, k, largest_k) / 2 * (1 + 1e-5) + 1e-6 + ulps
        assert np.all(np.abs(residual) <= bound)
        if k:  # emitted values are multiples of k
            quotient = y.astype(np.float64) / np.float32(k)
            assert np.all(np.abs(quotient - np.round(quotient)) <= 1e-3 + 1e-6 * np.abs(quotient))
        np.testing.assert_array_equal(mask, tiles.tile_mask(y, executor.spec))
    np.testing.assert_allclose(total_out + residual, total_in, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("gate", ["element", "tile"])
def test_rounding_never_skips_less_than_exact_on_a_feed_forward_stream(gate):
    """A real event stream through a feed-forward model (the default model, its state input held at zero):
    rounding at t_p > 0 only ever zeroes values, so every layer skips at least what t_p = 0 skips. (Before
    unchanged values held their residual, the scale shrinking between steps released residuals into
    empty tiles and t_p = 0.3 skipped less than t_p = 0.)"""
    from evconv.tools.streams import EventStream

    model = ev.load_model(build_default_model())
    stream = EventStream("synthetic", "voxel:5", 20.0, 1.0, 25)
    shapes = {**stream.shapes_for(model), "state": (1, 16) + stream.frame_shape()[2:]}
    state = np.zeros(shapes["state"], np.float32)
    frames = [{"voxel": x.copy(), "state": state} for x in stream.frames()]
    skipped = {}
    for threshold in (0.0, 0.3):
        session = IncrementalSession(model, shapes, threshold=threshold, refresh_every=1000, state_map={}, gate=gate)
        for frame in frames:
            session.step(frame)
        skipped[threshold] = [s.skipped_fraction for s in list(session.history)[1:]]
    assert np.mean(skipped[0.0]) > 0.05
    assert all(rounded >= exact - 1e-9 for rounded, exact in zip(skipped[0.3], skipped[0.0]))


def test_sparsifier_scale_is_rms_of_rolling_input_average():
    """k = t_p x RMS(a), a <- a + w (x - a), read before the update: the first step rounds nothing."""
    model = ev.load_model(one_node_model("Conv", [(1, 3, 7, 9), np.ones((2, 3, 3, 3), np.float32)]))
    session = IncrementalSession(model, threshold=0.5)
    executor, name = session.executor, session.sparsifiers[0]
    node = next(n for n in executor.graph.nodes if n.op == "Sparsify")
    rng = np.random.default_rng(7)
    average, previous_residual = np.zeros((1, 3, 7, 9)), np.zeros((1, 3, 7, 9))
    for step in range(5):
        x = rng.standard_normal((1, 3, 7, 9)).astype(np.float32)
        k = 0.5 * np.sqrt(np.mean(average ** 2))
        (y,), _, _ = executor._sparsify(node, x)
        if step == 0:
            np.testing.assert_array_equal(y, x)
        else:
            np.testing.assert_allclose(executor.state[("residual", name)] + y,
                                       x + previous_residual, rtol=1e-5, atol=1e-6)
            assert np.abs(executor.state[("residual", name)]).max() <= k / 2 * (1 + 1e-5)
        previous_residual = executor.state[("residual", name)].copy()
        average += ROLLING_WEIGHT * (x - average)
        np.testing.assert_allclose(float(executor.state[("scale", name)][0]), np.sqrt(np.mean(average ** 2)), rtol=1e-5)


@pytest.mark.parametrize("case", ["conv_element", "conv_tile", "gemm_transposed"])
def test_the_rules_in_cache_slices_equal_their_whole_tensor_form(case, monkeypatch):
    """The NumPy sparsifier and unary rules run over slices of a few values (ragged, across batch rows, the
    batch on axis 1 for a transposed Gemm's A): bit for bit the whole-tensor rule, every step, with rows whose
    k is 0 (the first step) and rows of different scales."""
    from evconv.executors import numpy_incremental
    from evconv.executors.numpy_incremental import row_scale

    monkeypatch.setattr(numpy_incremental, "CHUNK", 5)
    rng = np.random.default_rng(3)
    op, shape, args, attrs = {"conv_element": ("Conv", (3, 5, 6, 7), [np.ones((2, 5, 3, 3), np.float32)], {}),
                              "conv_tile": ("Conv", (3, 5, 6, 7), [np.ones((2, 5, 3, 3), np.float32)], {}),
                              "gemm_transposed": ("Gemm", (11, 3), [np.ones((11, 4), np.float32)], dict(transA=1))}[case]
    gate = "tile" if case == "conv_tile" else "element"
    threshold = 40.0 if gate == "tile" else 0.7  # (the first steps' scale is small: a tile's RMS passes it)
    session = IncrementalSession(ev.load_model(one_node_model(op, [shape, *args], attrs)), threshold=threshold,
                                 gate=gate)
    executor, name = session.executor, session.sparsifiers[0]
    node = next(n for n in executor.graph.nodes if n.op == "Sparsify")
    axis = node.attrs.get("batch_axis", 0)
    assert axis == (1 if op == "Gemm" else 0)
    residual, rolling, scale = (executor.state[(kind, name)] for kind in ("residual", "rolling_input", "scale"))
    held, emitted = [], []
    for step in range(4):
        x = (rng.standard_normal(shape) * row_scale(np.float32([0.1, 1.0, 10.0]), np.zeros(shape), axis)).astype(np.float32)
        x[rng.random(shape) < 0.4] = 0
        residual += (rng.standard_normal(shape) * scale.max()).astype(np.float32)  # (any state: some pass k/2)
        k = np.float32(threshold) * row_scale(scale, x, axis)
        carried = residual + x
        if gate == "element":
            with np.errstate(divide="ignore", invalid="ignore"):
                rounded = np.where(k > 0, k * np.floor(np.float32(0.5) + carried / k), carried)
            want = np.where(x != 0, rounded, np.float32(0))
        else:
            units = executor._gate_tiles(carried, k, gate, 1.0)
            want = np.where(tiles.expand(units, executor.spec, shape), carried, np.float32(0))
        want_rolling = rolling + np.float32(ROLLING_WEIGHT) * (x - rolling)
        (y,), _, _ = executor._sparsify(node, x)
        np.testing.assert_array_equal(y, want)
        np.testing.assert_array_equal(residual, carried - want)
        np.testing.assert_array_equal(rolling, want_rolling)
        assert (k == 0).all() == (step == 0)
        held, emitted = held + [np.abs(residual).max() > 0], emitted + [np.abs(y).max() > 0]
    assert any(held[1:]) and any(emitted[1:])  # (the later steps both round or hold and emit)
    for unary in ("Relu", "Tanh", "Sigmoid"):  # an accumulating rule: f(acc + x↑) - f(acc)
        model = ev.load_model(one_node_model(unary, [(2, 3, 5, 7)]))
        session = IncrementalSession(model, threshold=0.0, sparsify="none")
        executor, relu = session.executor, session.executor.graph.nodes[0]
        acc = rng.standard_normal((2, 3, 5, 7)).astype(np.float32)
        inc = (rng.standard_normal((2, 3, 5, 7)) * (rng.random((2, 3, 5, 7)) < 0.5)).astype(np.float32)
        executor.state[("accumulator", "in0")][...] = acc
        (y,) = numpy_incremental.accumulator_increment(executor.graph, relu, executor.rules[relu.name],
                                                       {"in0": inc}, {}, executor.state)
        whole = numpy_ref.run_node(relu, [acc + inc])[0] - numpy_ref.run_node(relu, [acc])[0]
        np.testing.assert_array_equal(y, whole)


conv_cases = st.fixed_dictionaries(dict(
    seed=st.integers(0, 2**31 - 1), c=st.sampled_from([1, 3, 33]), h=st.integers(1, 13), w=st.integers(1, 13),
    k=st.sampled_from([1, 3, 5]), stride=st.sampled_from([1, 2]), dil=st.sampled_from([1, 2]),
    density=st.sampled_from([0.0, 0.01, 0.1, 1.0]), tile=st.sampled_from([(4, 4, 32), (2, 3, 8), (8, 8, 16)])))


@settings(max_examples=80, deadline=None)
@given(conv_cases)
def test_masked_conv_equals_dense_conv_and_masks_are_sound(case):
    rng = np.random.default_rng(case["seed"])
    c, k, d = case["c"], case["k"], case["dil"]
    groups = 3 if c == 33 and case["seed"] % 2 else 1
    x = rng.standard_normal((1, c, case["h"], case["w"])).astype(np.float32)
    x[rng.random(x.shape) >= case["density"]] = 0  # none, one, some or all tiles active
    pad = d * (k - 1) // 2
    node = Node("Conv", "c", [], [], dict(strides=(case["stride"],) * 2, pads=(pad,) * 4, dilations=(d, d), group=groups))
    w = rng.standard_normal((6, c // groups, k, k)).astype(np.float32)
    dense = numpy_ref.conv(node, x, w)
    spec = tiles.TileSpec(*case["tile"])
    y, out_mask, flops = masked_conv(node, x, w, dense.shape, spec, tiles.tile_mask(x, spec))
    np.testing.assert_allclose(y, dense, rtol=1e-5, atol=1e-5)
    exact = tiles.tile_mask(dense, spec)
    assert not np.any(exact & ~out_mask), "an output tile marked inactive holds a non-zero"
    dense_flops = 2 * dense.size * (c // groups) * k * k
    assert 0 <= flops <= dense_flops and (flops == 0) == (not out_mask.any())


@pytest.mark.parametrize("groups,kernel,strides,dilations", [
    (1, (3, 3), (1, 1), (1, 1)), (2, (1, 3), (2, 1), (1, 2)), (4, (3, 1), (1, 2), (2, 1)), (12, (3, 3), (2, 2), (1, 1)),
    (3, (5, 3), (1, 1), (1, 1))])
def test_masked_conv_gathers_tiles_right_in_every_form(groups, kernel, strides, dilations):
    """The masked conv's tile gather (the path under 30% of the output tiles) against the dense conv, with
    groups, depthwise, uneven kernels, strides and dilations, odd sizes and a batch of 2; uncomputed
    tiles hold zeros, and values where the mask marks no pixel (a kernel loads nothing there) count for
    nothing."""
    rng = np.random.default_rng(groups)
    x = np.zeros((2, 12, 37, 29), np.float32)
    for n, y0, x0 in zip(rng.integers(0, 2, 4), rng.integers(0, 37, 4), rng.integers(0, 29, 4)):
        x[n, :, y0:y0 + 3, x0:x0 + 2] = rng.standard_normal(x[n, :, y0:y0 + 3, x0:x0 + 2].shape)  # 4 small patches
    pads = tuple(d * (k - 1) // 2 for k, d in zip(kernel, dilations)) * 2
    node = Node("Conv", "c", [], [], dict(strides=strides, pads=pads, dilations=dilations, group=groups))
    w = rng.standard_normal((24, 12 // groups) + kernel).astype(np.float32)
    dense = numpy_ref.conv(node, x, w)
    spec = tiles.TileSpec(4, 4, 8)
    mask = tiles.tile_mask(x, spec)
    marked = np.repeat(tiles.mask_pixels(mask, spec, 37, 29), spec.channels, axis=1)[:, :12]
    stray = np.where(marked, x, rng.standard_normal(x.shape).astype(np.float32))  # (unmarked: not x↑'s)
    y, out_mask, _ = masked_conv(node, stray, w, dense.shape, spec, mask)
    assert 0 < np.any(out_mask != 0, axis=1).mean() < 0.3  # (the gather, not the dense conv)
    np.testing.assert_allclose(y, dense, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("model,encoding,bins", [
    ("event_flow_firenet/firenet_flow_cnt2_128x128.onnx", "count", None),
    ("firenet/firenet_1000_dynamicHW.onnx", "voxel", 5)])
def test_real_events_drive_both_firenets_exactly(model, encoding, bins, executor):
    """t_p = 0 over 200 real 1 ms steps of a DVS128 recording (15 without EVCONV_LONG): equal to onnxruntime
    at every step, the recurrent state fed back by both."""
    need_fixtures()
    if interpreted(executor):
        pytest.skip("128x128 is too large for the Triton interpreter: test_triton_executor_follows_numpy_on_firenet")
    events = load_events("dvs128_lifetime/stripes.npz")
    frames = sliding_windows(events, encoding, bins=bins, steps=200 if LONG else 15)
    first, _ = next(sliding_windows(events, encoding, bins=bins, steps=1))
    model = ev.load_model(FIXTURES / "models" / model)
    session = IncrementalSession(model, {model.inputs[0].name: first.shape}, threshold=0.0, refresh_every=1000,
                                 executor=executor)
    rows = validate(session, ({session.inputs[0]: x} for x, _ in frames))
    assert len(rows) == (200 if LONG else 15) and max(r["rel_l2"] for r in rows) <= 1e-5


@pytest.mark.slow
@pytest.mark.skipif(not LONG, reason="200 steps of each conformance model take ~1 h here: EVCONV_LONG=1")
@pytest.mark.parametrize("path", light_models(), ids=lambda p: p.name)
def test_conformance_models_incremental_equals_dense_for_200_steps(path):
    """t_p = 0: every model of the conformance set (random He-scaled weights), a 2%-density random walk
    of its input, equal to onnxruntime at every one of 200 steps (the first a refresh)."""
    result = stream_model(logits_model(randomize_constant_of_shape_weights(onnx.load(str(path)), seed=1)), 200)
    assert result["steps"] == 200 and result["worst_rel_l2"] <= 1e-5, result


def test_run_events_feeds_event_increments_like_stepping_on_frames(executor):
    """The session consumes (x, x↑) windows directly: the same outputs as step(x) at every step, refreshes included."""
    from evconv.events import synthetic_events

    size, (steps, every) = _size(executor), (8, 3) if interpreted(executor) else (20, 7)
    model = ev.load_model(build_default_model(**size))
    events = synthetic_events(width=size["width"], height=size["height"], duration_us=80_000)
    session = IncrementalSession(model, threshold=0.0, refresh_every=every, executor=executor)
    reference = IncrementalSession(model, threshold=0.0, refresh_every=every)
    windows = [(x.copy(), inc.copy()) for x, inc in sliding_windows(events, "voxel", 20_000, 1_000, 5, steps=steps)]
    for (x, _), outputs in zip(windows, session.run_events(iter(windows))):
        expected = reference.step({"voxel": x})
        for name in outputs:
            np.testing.assert_allclose(outputs[name], expected[name], rtol=1e-5, atol=1e-6)
    assert session.steps == steps and sum(s.refreshed for s in session.history) == -(-steps // every)
    with pytest.raises(ev.errors.FeedShapeError, match="expects"):
        next(session.run_events(iter([(np.zeros((1, 5, 3, 3), np.float32),) * 2])))


@pytest.mark.parametrize("gate,threshold,tol,precision,fast,fetch,lists", [
    ("element", 0.0, 1e-5, "fp32", False, "marked", False), ("element", 0.1, 1e-3, "fp32", False, "marked", False),
    ("tile", 0.3, 1e-3, "fp32", True, "marked", False), ("element", 0.0, 1e-5, "fp32", True, "window", False),
    ("element", 0.0, 1e-3, "fp16", False, "marked", False), ("tile", 0.3, 1e-3, "fp32", True, "window", True),
    ("element", 0.0, 1e-3, "tf32", True, "window", False)])
def test_triton_executor_follows_numpy_on_firenet(gate, threshold, tol, precision, fast, fetch, lists, monkeypatch):
    """The GPU executor, step by step, against the NumPy executor on FireNet (dynamic H, W) fed an 8 x 12
    crop of real DVS128 voxel windows: equal at t_p = 0; at t_p > 0 within float differences of the scale
    (float32 partial sums added in float64 on the device, one float64 mean in NumPy) that can move a
    rounding decision; with fp16 or tf32 convolutions within 1e-3 (tf32 here: the sparsifiers' rounding of
    y↑ to TF32, which the interpreter's products keep as they are). `fast`: the step without layer stats (the captured one: its layers,
    Concats inside their sparsifiers and input increments each one kernel, each ConvGRU's update and reset
    gates one kernel together, its new state inside its candidate layer's kernel, which also writes the
    next step's state increment). `fetch` "window": the conv products load their receptive fields' window,
    not only the marked pixels, which is exact where every increment is zero outside its mask. `lists`: the
    layer kernels on pixel lists (LAYER_PIXEL_LISTS)."""
    need_fixtures()
    if "triton" not in INCREMENTAL_EXECUTORS:
        pytest.skip("triton is not installed")
    import torch

    from evconv.executors import triton_incremental
    from evconv.triton_kernels.conv_gate import LaunchShape, launched_as
    monkeypatch.setattr(triton_incremental, "LAYER_PIXEL_LISTS", lists)
    events = load_events("dvs128_lifetime/stripes.npz")
    frames = [x[:, :, 50:58, 40:52].copy() for x, _ in sliding_windows(events, "voxel", bins=5, steps=3)]
    model = ev.load_model(FIXTURES / "models/firenet/firenet_1000_dynamicHW.onnx")
    sessions = [IncrementalSession(model, {"voxel": frames[0].shape}, threshold=threshold, refresh_every=1000,
                                   executor=name, gate=gate, precision=p, layer_stats=not (fast and name == "triton"))
                for name, p in (("numpy", "fp32"), ("triton", precision))]
    if fast:
        executor = sessions[1].executor
        assert len(executor.fused_layers) == 12 and len(executor._layer_lists) == (12 if lists else 0)
        assert len(executor._product_sums) == len(executor._concat_products) == len(executor._pairs) == 2
        assert len(executor._product_layers) == len(executor._carried) == 2
    for x in frames:
        with launched_as(LaunchShape(fetch=fetch)):
            spec, gpu = (s.step({"voxel": x}) for s in sessions)
        for name in spec:
            assert np.linalg.norm(gpu[name] - spec[name]) <= tol * np.linalg.norm(spec[name]), name
        if precision == "fp32" and not fast:  # (fp16 may flush a tiny value to zero)
            assert [l.active_tiles for l in sessions[1].history[-1].layers] == \
                [l.active_tiles for l in sessions[0].history[-1].layers]
    assert np.linalg.norm(gpu[name] - spec[name]) > 0 or precision == "fp32"  # fp16 or TF32 did round
    if precision == "tf32":  # every sparsifier's y↑ and the convs' weights TF32 values (13 low mantissa bits clear)
        emitted, weights = sessions[1].executor._sparse_out.values(), sessions[1].executor._kernel_weights.values()
        assert all(not (t.view(torch.int32) & 0x1FFF).any() for t in [*emitted, *weights]) and any(y.any() for y in emitted)


@pytest.mark.parametrize("convs", ["masked", "masked on pixel lists", "dense"])
def test_triton_executor_follows_numpy_on_event_flow_firenet(convs, monkeypatch):
    """The GPU executor's fast step against the NumPy executor on event_flow FireNet fed a 12 x 12 crop of
    real DVS128 counts, t_p 0: within 5e-6 at every step, every output. Its flow is a Tanh of small values,
    where a Tanh that cancels near 0 was 2e-5 from np.tanh's (the card's 1.9e-5 of the 25th session). Its
    convs masked (their layers fused), or dense as the card's full activity has them: the ConvGRUs' gates
    then one cuDNN conv, their nonlinearities inside the product sums' and Concats' kernels, and the ReLUs
    before them inside the first Concat that reads each (the second reads its channels). Its layer kernels
    on pixel lists (LAYER_PIXEL_LISTS), a ConvGRU's paired gates' on their own."""
    need_fixtures()
    if "triton" not in INCREMENTAL_EXECUTORS:
        pytest.skip("triton is not installed")
    from evconv.executors import triton_incremental
    monkeypatch.setattr(triton_incremental, "LAYER_PIXEL_LISTS", convs == "masked on pixel lists")
    events = load_events("dvs128_lifetime/stripes.npz")
    frames = [x[:, :, 48:60, 40:52].copy() for x, _ in sliding_windows(events, "count", steps=3)]
    model = ev.load_model(FIXTURES / "models/event_flow_firenet/firenet_flow_cnt2_128x128.onnx")
    spec, gpu = (IncrementalSession(model, {"event_cnt": frames[0].shape}, threshold=0.0, refresh_every=1000,
                                    executor=name, layer_stats=name == "numpy") for name in ("numpy", "triton"))
    if convs == "dense":
        gpu.executor.dense_convs = {n.name for n in gpu.graph.nodes if n.op == "Conv"}
        assert len(gpu.executor.dense_together) == 2 and len(gpu.executor._unary_concat) == 4  # (2 ReLUs, 2 resets)
        assert len({u.name for u in gpu.executor._factor_unaries.values()}) == 4
    assert len(gpu.executor._pair_lists) == (2 if convs == "masked on pixel lists" else 0)
    for x in frames:
        want, got = spec.step({"event_cnt": x}), gpu.step({"event_cnt": x})
        for name in want:
            assert np.linalg.norm(got[name] - want[name]) <= 5e-6 * np.linalg.norm(want[name]), name
    assert np.abs(want["flow"]).max() < 0.1  # (small values: where the Tanh's accuracy shows)


@pytest.mark.parametrize("model", ["default", "feedforward", "firenet"])
def test_every_conv_kernel_reads_an_increment_that_is_zero_outside_its_mask(model, monkeypatch):
    """The masks' contract that the layer kernels' window fetch relies on (they load every pixel of a
    reached strip's receptive fields, not only the marked ones): whatever a conv kernel of the Triton
    executor's fast step reads is zero wherever its tile mask leaves a pixel unmarked, checked at each
    launch over a stream at t_p 0.1 (the bundled recurrent and feed-forward models on an input whose change
    moves between two corners, so that strips go idle after moving; FireNet on an 8 x 12 crop of real DVS128
    voxels)."""
    if "triton" not in INCREMENTAL_EXECUTORS:
        pytest.skip("triton is not installed")
    import evconv.executors.triton_incremental as triton_executor
    from evconv.triton_kernels.reference import mask_pixels
    from evconv.tools.default_model import build_feedforward_model
    if model == "firenet":
        need_fixtures()
        events = load_events("dvs128_lifetime/stripes.npz")
        frames = [{"voxel": x[:, :, 50:58, 40:52].copy()} for x, _ in sliding_windows(events, "voxel", bins=5, steps=4)]
        onnx_model = ev.load_model(FIXTURES / "models/firenet/firenet_1000_dynamicHW.onnx")
    else:
        built = build_default_model(**TINY) if model == "default" else build_feedforward_model(**TINY)
        onnx_model = ev.load_model(built, name=model)
        rng = np.random.default_rng(len(model))
        x, frames = rng.standard_normal(_voxel("triton")).astype(np.float32), []
        for k in range(6):  # the change in one corner, then in the opposite one
            x = x.copy()
            corner = (slice(None), slice(None)) + ((slice(0, 4), slice(0, 4)) if k % 2 else (slice(4, 8), slice(8, 12)))
            x[corner] += rng.standard_normal((1, 5, 4, 4)).astype(np.float32)
            frames.append({"voxel": x})
    session = IncrementalSession(onnx_model, {"voxel": frames[0]["voxel"].shape}, threshold=0.1, refresh_every=1000,
                                 executor="triton", layer_stats=False)
    reads = []

    def checked(kernel):
        def launch(x, w, in_mask, *args, **kwargs):
            marked = mask_pixels(in_mask, session.executor.spec, x.shape[2], x.shape[3])
            per_channel = marked.repeat_interleave(session.executor.spec.channels, 1)[:, :x.shape[1]]
            reads.append((kernel.__name__, float(x[~per_channel].abs().max()) if (~per_channel).any() else 0.0,
                          bool(x.any())))
            return kernel(x, w, in_mask, *args, **kwargs)
        return launch
    for kernel in ("conv_gate", "conv_unary", "masked_conv"):
        monkeypatch.setattr(triton_executor, kernel, checked(getattr(triton_executor, kernel)))
    for frame in frames:
        session.step(frame)
    assert reads and all(outside == 0.0 for _, outside, _ in reads), reads
    assert any(nonzero for _, _, nonzero in reads[len(reads) // 2:])  # (increments moved: not a test of zeros)


@pytest.mark.parametrize("gate", ["element", "tile", "budget"])
def test_every_gate_is_exact_at_zero_threshold(gate, executor):
    steps = 4 if interpreted(executor) else 20
    session = IncrementalSession(_default(executor), threshold=0.0, refresh_every=1000, executor=executor, gate=gate)
    rows = validate(session, ({"voxel": f["voxel"]} for f in random_walk({"voxel": _voxel(executor)}, steps, 0.05)))
    assert max(r["rel_l2"] for r in rows) <= 1e-5


@pytest.mark.parametrize("gate,budget", [("tile", 1.0), ("budget", 0.25)])
def test_tile_gates_hold_whole_tiles_and_keep_what_they_hold(gate, budget):
    """A tile is emitted whole or held whole; emitted + residual = carried; the budget caps the emitted tiles."""
    model = ev.load_model(one_node_model("Conv", [(1, 8, 12, 16), np.ones((4, 8, 3, 3), np.float32)]))
    spec = tiles.TileSpec(4, 4, 4)
    session = IncrementalSession(model, threshold=20.0, refresh_every=1000, tile=spec, gate=gate, budget=budget)
    name = session.sparsifiers[0]
    rng = np.random.default_rng(4)
    x = rng.standard_normal((1, 8, 12, 16)).astype(np.float32)
    session.step({"in0": x})
    for _ in range(6):
        x = x + (rng.standard_normal(x.shape) * (rng.random(x.shape) < 0.3)).astype(np.float32)
        out = session.step({"in0": x})["out0"]
        sparsify = next(l for l in session.history[-1].layers if l.node == name)
        assert sparsify.active_tiles <= np.ceil(budget * sparsify.total_tiles)
    residual = session.executor.state[("residual", name)]
    held = tiles.tile_rms(residual, spec) > 0
    assert held.any() and not held.all()
    assert not residual[~tiles.expand(held, spec, x.shape)].any()  # a tile is emitted whole or held whole
    # nothing lost: the conv saw exactly the input minus what is held (the conv is linear)
    expected = ev.InferenceSession(model).run(None, {"in0": x - residual})[0]
    np.testing.assert_allclose(out, expected, rtol=1e-4, atol=1e-4)


def test_history_is_bounded_on_a_long_stream():
    session = IncrementalSession(_default(), threshold=0.1, history=5)
    for f in random_walk({"voxel": _voxel()}, 12, 0.05):
        session.step({"voxel": f["voxel"]})
    assert len(session.history) == 5 and session.history[-1].step == 11 and session.steps == 12


def test_refresh_zeroes_poisoned_stream_statistics(executor):
    """A NaN that got into a sparsifier's rolling average (an overflow inside) would keep its scale NaN for
    good, since a refresh keeps the stream statistics: the refresh zeroes them instead, says so, and the
    steps after it are finite again."""
    session = IncrementalSession(_default(executor), threshold=0.1, refresh_every=3, executor=executor)
    frames = [f["voxel"] for f in random_walk({"voxel": _voxel(executor)}, 7, 0.05)]
    for x in frames[:2]:
        session.step({"voxel": x})
    name = session.sparsifiers[1]
    session.executor.state[("rolling_input", name)][(0,) * 4] = float("nan")
    session.step({"voxel": frames[2]})  # the scale is read before its update: NaN from the next step on
    with pytest.warns(RuntimeWarning, match=f"rolling statistics of {re.escape(name)}"):
        session.step({"voxel": frames[3]})  # the refresh
    assert session.history[-1].refreshed and session.history[-1].reset_non_finite == [name]
    for x in frames[4:6]:  # without the reset every output would be NaN from here on
        assert all(np.isfinite(v).all() for v in session.step({"voxel": x}).values())


def _deep_model(layers=20, channels=16, size=32, seed=0):
    """A 20-layer feed-forward conv/ReLU stack, He-scaled weights: where float32 running sums could drift."""
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(seed)
    nodes, inits, x = [], [], "x"
    for i in range(layers):
        cin = 2 if i == 0 else channels
        w = (rng.standard_normal((channels, cin, 3, 3)) * np.sqrt(2 / (9 * cin))).astype(np.float32)
        inits += [numpy_helper.from_array(w, f"w{i}"),
                  numpy_helper.from_array((rng.standard_normal(channels) * 0.1).astype(np.float32), f"b{i}")]
        nodes += [helper.make_node("Conv", [x, f"w{i}", f"b{i}"], [f"c{i}"], name=f"conv{i}", pads=[1] * 4),
                  helper.make_node("Relu", [f"c{i}"], [f"r{i}"], name=f"relu{i}")]
        x = f"r{i}"
    graph = helper.make_graph(nodes, "deep", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 2, size, size])],
                              [helper.make_tensor_value_info(x, TensorProto.FLOAT, [1, channels, size, size])], inits)
    return ev.load_model(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)]))


def test_deep_network_stays_exact_without_refresh():
    """t_p = 0 and no refresh after the first step: 100 steps (1000 with EVCONV_LONG=1; measured 2.0e-6 at
    step 1000) within 1e-5 of dense, with float32 accumulators and output sums."""
    steps = 1000 if os.environ.get("EVCONV_LONG") else 100
    session = IncrementalSession(_deep_model(), threshold=0.0, refresh_every=0)
    rows = validate(session, random_walk({"x": (1, 2, 32, 32)}, steps, density=0.05, seed=1))
    assert max(r["rel_l2"] for r in rows) <= 1e-5


def test_layers_reading_one_value_share_its_sparsifier_unless_their_thresholds_differ():
    """A ConvGRU's reset and update gates read one concatenation: one sparsifier serves both (same input,
    same rule, same y↑), and the outputs are those of a sparsifier each; a per-layer threshold splits them."""
    shared = IncrementalSession(_default(), threshold=0.1)
    readers = {}
    for node in shared.graph.nodes:
        if node.op == "Conv":
            readers.setdefault(node.inputs[0], []).append(node.name)
    pairs = [names for names in readers.values() if len(names) > 1]
    assert pairs and sorted(readers) == sorted(shared.sparsifiers)
    split = IncrementalSession(_default(), threshold=0.1, thresholds={pairs[0][1]: 0.1 * (1 + 1e-9)})
    assert len(split.sparsifiers) == len(shared.sparsifiers) + 1
    for f in random_walk({"voxel": _voxel()}, 6, 0.05, seed=2):
        ours, theirs = shared.step({"voxel": f["voxel"]}), split.step({"voxel": f["voxel"]})
        for name in theirs:
            assert np.allclose(ours[name], theirs[name], rtol=1e-5, atol=1e-6), name


@pytest.mark.parametrize("right", ["constant", "variable"])
def test_a_matmuls_tile_mask_covers_the_rows_one_pixel_moves(right, executor):
    """x @ m (4-D, square trailing axes: as shaped as x) then a conv, one pixel of x moving a step: the
    product's increment fills the pixel's whole row, so its tile mask is taken from the data, not from x's
    tiles (which left the row's other tiles out of the conv on the Triton executor)."""
    from onnx import helper, numpy_helper
    rng = np.random.default_rng(4)
    nodes = [helper.make_node("Relu", ["x"], ["r"]), helper.make_node("MatMul", ["x", "m" if right == "constant" else "r"],
                                                                      ["y"]),
             helper.make_node("Conv", ["y", "w"], ["out"], pads=[1, 1, 1, 1])]
    inits = [numpy_helper.from_array(rng.standard_normal((8, 8)).astype(np.float32), "m"),
             numpy_helper.from_array(rng.standard_normal((3, 2, 3, 3)).astype(np.float32), "w")]
    graph = helper.make_graph(nodes, "rows", [helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1, 2, 8, 8])],
                              [helper.make_tensor_value_info("out", onnx.TensorProto.FLOAT, [1, 3, 8, 8])], inits)
    model = ev.load_model(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)], ir_version=8))
    x = rng.standard_normal((1, 2, 8, 8)).astype(np.float32)

    def steps():
        for step in range(4):
            x[0, 0, 1, 1] += step
            yield {"x": x.copy()}

    session = IncrementalSession(model, threshold=0.0, refresh_every=1000, executor=executor)
    assert max(r["rel_l2"] for r in validate(session, steps())) <= 1e-5
