"""The torch dense executor (the GPU refresh and dense baseline) equals the NumPy specification op by op."""
from __future__ import annotations

import numpy as np
import pytest

import evconv as ev
import evconv.importers
from evconv.executors import dense_executor, numpy_ref

from .helpers import FIXTURES, need_fixtures
from .test_ops import BOOLEAN, CASES, CHAINS, case_model, chain_feeds

torch = pytest.importorskip("torch")


def _assert_same(model, feeds=None, tol=1e-5):
    model = model if isinstance(model, ev.importers.OnnxModel) else ev.load_model(model)
    feeds = ev.random_feeds(model) if feeds is None else feeds
    graph = model.bind({k: v.shape for k, v in feeds.items()})
    ours = dense_executor("torch", "cpu").run(graph, feeds)
    spec = numpy_ref.run(graph, feeds)
    for name in graph.outputs:
        np.testing.assert_allclose(ours[name], spec[name], rtol=tol, atol=tol * max(1.0, np.abs(spec[name]).max()),
                                   err_msg=name)


@pytest.mark.parametrize("name", sorted(CASES))
def test_every_op_equals_the_numpy_specification(name):
    _assert_same(case_model(name))


@pytest.mark.parametrize("name", sorted(CASES))
def test_every_op_runs_channels_last_as_laid_out(name):
    """The channels-last dense baseline (4-D constants and feeds channels last, as a camera's frames may come):
    every op on such tensors equals the NumPy specification (a view that needs contiguous memory would raise)."""
    from evconv.executors.torch_ref import TorchDenseExecutor
    model = case_model(name)
    model = model if isinstance(model, ev.importers.OnnxModel) else ev.load_model(model)
    feeds = ev.random_feeds(model)
    graph = model.bind({k: v.shape for k, v in feeds.items()})
    laid = {k: torch.from_numpy(v).contiguous(memory_format=torch.channels_last) if v.ndim == 4
            else torch.from_numpy(v) for k, v in feeds.items()}
    executor = TorchDenseExecutor("cpu", channels_last=True)
    ours = executor.run_tensors(graph, laid)
    assert all(v.is_contiguous(memory_format=torch.channels_last) for v in executor.constants(graph).values()
               if v.dim() == 4)
    spec = numpy_ref.run(graph, feeds)
    for output in graph.outputs:
        np.testing.assert_allclose(ours[output].numpy(), spec[output], rtol=1e-5,
                                   atol=1e-5 * max(1.0, np.abs(spec[output]).max(initial=0)), err_msg=output)


@pytest.mark.parametrize("name", sorted(CASES))
def test_every_op_stays_half_in_a_half_precision_run(name):
    """The fp16 dense baseline (half constants, half feeds): every floating output is float16 (a weight
    made on the host in float32 promoted a linear Resize's output, and the conv after it refused the mix)
    and within fp16's rounding of the NumPy specification on the same, fp16-rounded, feeds."""
    from evconv.executors.torch_ref import TorchDenseExecutor

    model = case_model(name)
    model = model if isinstance(model, ev.importers.OnnxModel) else ev.load_model(model)
    feeds = ev.random_feeds(model)
    graph = model.bind({k: v.shape for k, v in feeds.items()})
    rounded = {k: v.astype(np.float16) if v.dtype == np.float32 else v for k, v in feeds.items()}
    ours = TorchDenseExecutor("cpu", half=True).run_tensors(graph, {k: torch.from_numpy(v) for k, v in rounded.items()})
    spec = numpy_ref.run(graph, {k: v.astype(np.float32) if v.dtype == np.float16 else v for k, v in rounded.items()})
    for output in graph.outputs:
        value = ours[output]
        if value.is_floating_point():
            assert value.dtype == torch.float16, output
            value = value.float()
        scale = max(1.0, float(np.abs(spec[output]).max(initial=0)))
        np.testing.assert_allclose(value.numpy(), spec[output], rtol=0, atol=2e-2 * scale, err_msg=output)


@pytest.mark.parametrize("name", sorted(CHAINS) + sorted(BOOLEAN))
def test_chains_equal_the_numpy_specification(name):
    model = {**CHAINS, **BOOLEAN}[name]()
    _assert_same(model, chain_feeds(model))


def test_firenet_fixture_equals_the_numpy_specification():
    need_fixtures()
    model = ev.load_model(FIXTURES / "models/firenet/firenet_1000_dynamicHW.onnx")
    rng = np.random.default_rng(1)
    feeds = {"voxel": rng.standard_normal((1, 5, 20, 30)).astype(np.float32),
             "h0": rng.standard_normal((1, 16, 20, 30)).astype(np.float32),
             "h1": rng.standard_normal((1, 16, 20, 30)).astype(np.float32)}
    _assert_same(model, feeds, tol=1e-4)


def test_a_captured_dense_run_follows_new_feeds_like_an_eager_one():
    """run_captured (a refresh on the GPU: one CUDA graph, replayed on new feeds) equals run_tensors on each
    of several feeds, intermediates kept included; on a CPU it is run_tensors itself."""
    from evconv.tools.default_model import build_default_model

    model = ev.load_model(build_default_model(height=12, width=20), name="default")
    device = "cuda" if torch.cuda.is_available() else "cpu"
    executor = dense_executor("torch", device)
    graph = model.bind({"voxel": (1, 5, 12, 20), "state": (1, 16, 12, 20)})
    keep = {graph.nodes[3].outputs[0]}
    for seed in range(3):
        feeds = {k: torch.from_numpy(v).to(device) for k, v in ev.random_feeds(model, seed=seed).items()}
        eager = {k: v.clone() for k, v in executor.run_tensors(graph, feeds, keep).items()}
        captured = executor.run_captured(graph, feeds, keep)
        assert sorted(captured) == sorted(eager)
        for name in eager:
            torch.testing.assert_close(captured[name], eager[name], rtol=1e-5, atol=1e-6)


def test_cudnn_flags_benchmark_unless_deterministic_and_set_tf32():
    """The executors' cuDNN convs take the fastest algorithm for their shapes (an H100 user's event_flow
    FireNet step took 0.566 ms without it, 0.414 with), unless cudnn.deterministic asks for reproducible
    ones; TF32 only where asked; the flags as they were afterwards."""
    torch = pytest.importorskip("torch")
    from evconv.executors.torch_ref import cudnn_flags

    b = torch.backends.cudnn
    kept = b.benchmark, b.deterministic, b.allow_tf32
    try:
        for deterministic in (False, True):
            b.benchmark, b.deterministic, b.allow_tf32 = False, deterministic, True
            for tf32 in (False, True):
                with cudnn_flags(tf32):
                    assert (b.benchmark, b.deterministic, b.allow_tf32) == (not deterministic, deterministic, tf32)
                assert (b.benchmark, b.deterministic, b.allow_tf32) == (False, deterministic, True)
    finally:
        b.benchmark, b.deterministic, b.allow_tf32 = kept


@pytest.mark.parametrize("dims", [1, 2, 3])
@pytest.mark.parametrize("stride, dilation, group", [(1, 1, 1), (1, 2, 2), (2, 1, 1), (2, 2, 2)])
def test_the_specifications_conv_equals_torchs_in_every_form(dims, stride, dilation, group):
    """numpy_ref's Conv (at stride 1 flat shifted runs of the padded input, computed on its rows and
    cropped; else strided slices) against torch's convNd in float64: 1-, 2- and 3-D, odd sizes, padding
    that differs at the two ends of every axis (torch pads both alike: the input is padded first)."""
    import torch.nn.functional as F

    from evconv.ir import Node

    rng = np.random.default_rng(dims * 10 + stride + dilation + group)
    size, kernel = (9, 7, 5)[:dims], (3, 2, 3)[:dims]
    pads = [1, 0, 2][:dims] + [2, 1, 0][:dims]
    x = rng.standard_normal((2, 4, *size)).astype(np.float32)
    w, b = rng.standard_normal((6, 4 // group, *kernel)).astype(np.float32), rng.standard_normal(6).astype(np.float32)
    node = Node("Conv", "conv", ["x", "w", "b"], ["y"], dict(group=group, strides=(stride,) * dims,
                                                             dilations=(dilation,) * dims, pads=pads, kernel_shape=kernel))
    order = [p for i in reversed(range(dims)) for p in (pads[i], pads[dims + i])]
    padded = F.pad(torch.from_numpy(x).double(), order)
    conv = (F.conv1d, F.conv2d, F.conv3d)[dims - 1]
    want = conv(padded, torch.from_numpy(w).double(), torch.from_numpy(b).double(), stride, 0, dilation, group).numpy()
    got = numpy_ref.conv(node, x, w, b)
    assert got.shape == want.shape and got.dtype == np.float32
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_the_traced_dense_graph_follows_new_feeds():
    """bench_gpu's torch.compile baseline compiles the dense graph traced once into aten ops (traced_dense):
    on feeds other than those it was traced on it equals the executor, channels last (the graph holds the
    ops, not the feeds' values), and a recurrent model's state inputs are inputs of the trace too. The
    constants enter it on the device and laid out: no call copies them (a CPU -> GPU copy each call was what
    kept the compiled run out of a CUDA graph)."""
    from evconv.executors.torch_ref import TorchDenseExecutor
    from evconv.tools.bench_gpu import traced_dense
    need_fixtures()
    model = ev.load_model(FIXTURES / "models/event_flow_firenet/firenet_flow_cnt2_128x128.onnx")
    feeds = ev.random_feeds(model, {"event_cnt": (1, 2, 24, 40)})
    graph = model.bind({k: v.shape for k, v in feeds.items()})
    executor = TorchDenseExecutor("cpu", channels_last=True)
    laid = {k: torch.from_numpy(v).contiguous(memory_format=torch.channels_last) for k, v in feeds.items()}
    traced = traced_dense(executor, graph, laid)
    copies = [n for n in traced.graph.nodes if "copy" in str(n.target)]
    assert not copies, copies
    fresh = {k: torch.randn_like(v) for k, v in laid.items()}
    want = executor.run_tensors(graph, fresh)
    for name, value in zip(graph.outputs, traced(*fresh.values())):
        torch.testing.assert_close(value, want[name], rtol=1e-5, atol=1e-5)
