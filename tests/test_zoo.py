"""The zoo's networks (tools/zoo.py) export to ONNX, import with no per-model code, match onnxruntime
densely, and run incrementally at t_p = 0 equal to dense (small inputs; the paper's sizes are the default)."""
from __future__ import annotations

import pytest

import evconv as ev
from evconv.validation import random_walk, validate

torch = pytest.importorskip("torch")
from evconv.tools.zoo import NETWORKS, export  # noqa: E402


@pytest.mark.parametrize("name", sorted(NETWORKS))
def test_zoo_network_imports_and_runs_incrementally(name, tmp_path):
    model = ev.load_model(export(name, tmp_path / f"{name}.onnx", 32, 48))
    assert not model.unsupported()
    feeds = ev.random_feeds(model)
    assert ev.compare_with_onnxruntime(model, feeds)["worst_rel_l2"] <= 1e-4
    session = ev.IncrementalSession(model, threshold=0.0, refresh_every=1000)
    assert len(session.state_map) == (6 if name == "e2depth" else 0)  # h and c of three ConvLSTMs
    walk = random_walk({i: feeds[i].shape for i in session.inputs}, 4, density=0.05)
    assert max(r["rel_l2"] for r in validate(session, walk)) <= 1e-5
