"""The torch dense executor (the GPU refresh and dense baseline) equals the NumPy specification op by op."""
from __future__ import annotations

import numpy as np
import pytest

import evconv as ev
import evconv.importers
from evconv.executors import dense_executor, numpy_ref

from .helpers import FIXTURES, need_fixtures
from .test_ops import CASES, CHAINS, case_model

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


@pytest.mark.parametrize("name", sorted(CHAINS))
def test_chains_equal_the_numpy_specification(name):
    _assert_same(CHAINS[name](), {"x": (np.random.default_rng(0).standard_normal((2, 3, 4, 5)) * 5).astype(np.float32)})


def test_firenet_fixture_equals_the_numpy_specification():
    need_fixtures()
    model = ev.load_model(FIXTURES / "models/firenet/firenet_1000_dynamicHW.onnx")
    rng = np.random.default_rng(1)
    feeds = {"voxel": rng.standard_normal((1, 5, 20, 30)).astype(np.float32),
             "h0": rng.standard_normal((1, 16, 20, 30)).astype(np.float32),
             "h1": rng.standard_normal((1, 16, 20, 30)).astype(np.float32)}
    _assert_same(model, feeds, tol=1e-4)
