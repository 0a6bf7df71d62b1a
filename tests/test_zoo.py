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


def test_zoo_benchmark_quick_writes_the_paper_table(tmp_path):
    """`python -m evconv.tools.zoo_bench --quick` (what CI runs): every zoo network, a dense and an
    incremental row each, CSV and plot beside the table; the numbers are measured, not placeholders."""
    import csv

    from evconv.tools import zoo
    from evconv.tools.zoo_bench import main

    assert main(["--quick", "--device", "cpu", "--out", str(tmp_path)]) == 0
    rows = list(csv.DictReader(open(tmp_path / "zoo_bench.csv")))
    assert [r["network"] for r in rows] == list(zoo.NETWORKS)
    for r in rows:
        assert float(r["dense_ms"]) > 0 and float(r["incremental_ms"]) > 0
        assert 0 < float(r["executed_mflops"]) <= float(r["dense_mflops"])
        assert 0 <= float(r["worst_primary_rel_l2"]) < 0.05
    table = (tmp_path / "zoo_bench.md").read_text()
    assert table.count("dense (onnxruntime)") == len(rows) and table.count("incremental (numpy") == len(rows)
    assert (tmp_path / "zoo_bench.png").stat().st_size > 10_000
