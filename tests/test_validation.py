"""Errors that mean something: the primary outputs apart from the recurrent states, and task measures."""
from __future__ import annotations

import json

import numpy as np
import pytest

import evconv as ev
from evconv.incremental import IncrementalSession
from evconv.tools.default_model import build_default_model
from evconv.validation import random_walk, stream_report, task_error

from .helpers import cuda_available, one_node_model


def test_flow_error_is_the_mean_endpoint_error():
    reference = np.zeros((1, 2, 8, 8), np.float32)
    reference[:, 0] = 2.0  # 2 px to the right everywhere
    ours = reference.copy()
    ours[:, 1] = 0.5  # 0.5 px off vertically everywhere
    measures = task_error(ours, reference)
    assert np.isclose(measures["epe_px"], 0.5) and np.isclose(measures["relative_epe"], 0.25)
    last = task_error(np.moveaxis(ours, 1, 3), np.moveaxis(reference, 1, 3))  # channels last, as tf2onnx's
    assert last == measures
    rows = np.concatenate([reference, reference + np.float32([[[[0.0]], [[1.0]]]])])  # a batch: row 2 off by 1 px
    assert np.isclose(task_error(rows, np.concatenate([reference] * 2))["epe_px"], 0.5)


def test_image_error_is_psnr_over_the_references_range():
    reference = np.linspace(0, 1, 64, dtype=np.float32).reshape(1, 1, 8, 8)
    ours = reference + np.float32(0.01)
    assert np.isclose(task_error(ours, reference)["psnr_db"], 40.0, atol=1e-3)
    assert task_error(np.zeros((1, 32, 8, 8)), np.zeros((1, 32, 8, 8))) == {}  # a feature map: no task measure


def test_primary_outputs_exclude_the_recurrent_state():
    model = ev.load_model(build_default_model(height=12, width=16))
    session = IncrementalSession(model, threshold=0.3, refresh_every=100)
    assert session.primary_outputs == ["image"]
    report = stream_report(session, ({"voxel": f["voxel"]} for f in random_walk({"voxel": (1, 5, 12, 16)}, 6, 0.05)))
    per_output = report["outputs"]
    assert report["worst_primary_rel_l2"] == per_output["image"]["rel_l2"] > 0
    assert report["worst_rel_l2"] == max(o["rel_l2"] for o in per_output.values())
    assert set(report["task"]["image"]["psnr_db"]) == {"worst", "mean"}


def test_calibration_meets_its_budget_and_skips_at_least_the_common_threshold():
    from evconv.calibration import calibrate

    model = ev.load_model(build_default_model(height=12, width=16))
    walk = list(random_walk({"voxel": (1, 5, 12, 16)}, 8, 0.05, seed=2))

    def make_session(threshold, thresholds):
        return IncrementalSession(model, threshold=threshold, thresholds=thresholds, refresh_every=100, gate="tile")

    result = calibrate(make_session, lambda: ({"voxel": f["voxel"]} for f in walk), budget=0.02, ladder=(0.0, 1.0, 10.0))
    assert result["error"] <= 0.02
    common = [c for c in result["candidates"] if not c["thresholds"] and c["error"] <= 0.02]
    assert result["skipped"] >= max(c["skipped"] for c in common)
    assert all(c["error"] > 0.02 or c["skipped"] <= result["skipped"] for c in result["candidates"])


def test_calibration_keeps_the_threshold_that_skips_most_not_the_largest(monkeypatch):
    """A higher t_p need not skip more (the zoo FireFlowNet on building: t_p 0 skipped 86.5%, t_p 1 86.4% at
    4.5e-3): the common threshold and each layer's are kept only where they skip more by MIN_GAIN, so a
    smaller gain keeps the lower threshold and its smaller error. Scripted runs on a real session's layers."""
    from evconv import calibration

    model = ev.load_model(build_default_model(height=12, width=16))

    def make_session(threshold, thresholds):
        return IncrementalSession(model, threshold=threshold, thresholds=thresholds, gate="tile")

    layers = [n.name for n in make_session(0.0, {}).graph.nodes if n.op == "Conv"]
    # raising `helped` to 3 skips more, raising `flat` changes nothing, `hair` gains less than MIN_GAIN, and
    # everything else skips less as t_p grows
    helped, flat, hair = layers[-1], layers[0], layers[1]

    def scripted(make_session, frames, threshold, thresholds):
        others = sum(v for k, v in thresholds.items() if k not in (helped, flat, hair))
        skipped = 0.5 - 0.01 * threshold - 0.001 * others + (0.1 if thresholds.get(helped) == 3.0 else 0.0)
        return dict(skipped=skipped + (calibration.MIN_GAIN / 2 if hair in thresholds else 0.0),
                    error=0.001 * (threshold + sum(thresholds.values())))

    monkeypatch.setattr(calibration, "evaluate", scripted)
    result = calibration.calibrate(make_session, lambda: [], budget=0.02, ladder=(0.0, 0.1, 1.0, 3.0, 10.0, 30.0))
    assert result["threshold"] == 0.0 and result["thresholds"] == {helped: 3.0}
    assert result["skipped"] == pytest.approx(0.6) and result["error"] == pytest.approx(0.003)
    assert [c["threshold"] for c in result["candidates"][:5]] == [0.0, 0.1, 1.0, 3.0, 10.0]  # 30 breaks the budget


def test_soak_loops_the_recording_and_samples_memory_and_error(tmp_path):
    """The CI-sized soak (the 10,000-step one is in results/soak_firenet/): 30 steps of the bundled model
    on the synthetic scene with 20 ms steps, which ends after 13, so the loop restarts it twice."""
    from evconv.tools.soak import looped_frames, main
    from evconv.tools.streams import EventStream

    stream = EventStream("synthetic", "voxel:5", 50.0, 20.0)
    frames = [f["voxel"].copy() for f in looped_frames(stream, "voxel", 30)]  # (each step overwrites the buffer)
    assert len(frames) == 30 and np.array_equal(frames[0], frames[13]) and not np.array_equal(frames[0], frames[12])
    assert main(["--steps", "30", "--every", "10", "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "soak.json").read_text())
    assert [s["step"] for s in report["samples"]] == [10, 20, 30]
    assert all(s["rss_mib"] > 10 for s in report["samples"]) and abs(report["rss_growth_mib"]) < 200
    assert 0 < report["worst_primary_rel_l2"] < 0.05
    assert (tmp_path / "soak.png").stat().st_size > 10_000 and "rss_growth_mib" in (tmp_path / "soak.md").read_text()


def test_sweep_runs_each_budget_of_the_budget_gate(tmp_path):
    import onnx

    from evconv.tools.sweep import main

    path = tmp_path / "default.onnx"
    onnx.save(build_default_model(), path)
    main([str(path), "--events", "synthetic", "--steps", "3", "--gates", "element,budget", "--thresholds", "0,0.3",
          "--budgets", "0.1,0.5", "--out", str(tmp_path / "sweep")])
    points = json.loads((tmp_path / "sweep" / "frontier.json").read_text())
    assert sorted((p["gate"], p["threshold"], p["budget"]) for p in points) == [
        ("budget", 0.0, 0.1), ("budget", 0.0, 0.5), ("budget", 0.3, 0.1), ("budget", 0.3, 0.5),
        ("element", 0.0, 1.0), ("element", 0.3, 1.0)]
    exact, capped = ([p for p in points if p["threshold"] == 0 and p["gate"] == gate] for gate in ("element", "budget"))
    assert exact[0]["worst_primary_rel_l2"] <= 1e-5  # a budget below 1 holds tiles back even at t_p = 0:
    assert all(p["conv_skipped"] > exact[0]["conv_skipped"] for p in capped)  # more skipped, some error
    assert all(p["worst_primary_rel_l2"] > 1e-5 for p in capped)
    assert (tmp_path / "sweep" / "frontier.png").stat().st_size > 10_000


def test_sweep_ablates_step_length_and_refresh_period(tmp_path):
    """The paper's ablations (model zoo item 3): the cross product of the step lengths and refresh periods,
    each point measured (latency of both runs), exact at t_p = 0 for every setting, and the ablation plot."""
    import onnx

    from evconv.tools.sweep import main

    path = tmp_path / "default.onnx"
    onnx.save(build_default_model(), path)
    main([str(path), "--events", "synthetic", "--steps", "4", "--gates", "element", "--thresholds", "0,0.3",
          "--step-ms", "1,5", "--refresh", "2,never", "--out", str(tmp_path / "sweep")])
    points = json.loads((tmp_path / "sweep" / "frontier.json").read_text())
    assert sorted((p["threshold"], p["step_ms"], p["refresh"]) for p in points) == [
        (t, s, r) for t in (0.0, 0.3) for s in (1.0, 5.0) for r in (0, 2)]
    assert all(p["steps"] == 4 and p["ms_per_step"] > 0 and p["dense_ms"] > 0 for p in points)
    assert all(p["worst_primary_rel_l2"] <= 1e-5 for p in points if p["threshold"] == 0)
    assert all(p["worst_primary_rel_l2"] > 1e-5 for p in points if p["threshold"] == 0.3)
    assert "never" in (tmp_path / "sweep" / "frontier.md").read_text()
    assert (tmp_path / "sweep" / "ablation.png").stat().st_size > 10_000
    # --window-ms: a shorter window (for recordings shorter than 50 ms and the steps) is a different input
    main([str(path), "--events", "synthetic", "--steps", "4", "--gates", "element", "--thresholds", "0",
          "--window-ms", "5", "--out", str(tmp_path / "short")])
    short, = json.loads((tmp_path / "short" / "frontier.json").read_text())
    assert short["window_ms"] == 5 and short["worst_primary_rel_l2"] <= 1e-5
    assert short["conv_skipped"] != next(p for p in points if p["step_ms"] == 1 and p["refresh"] == 2
                                         and p["threshold"] == 0)["conv_skipped"]
    assert "5 ms window" in (tmp_path / "short" / "frontier.md").read_text()
    # tools/frontier_summary: every run's points, per model, beside the target
    from evconv.tools.frontier_summary import main as summary

    assert summary([str(tmp_path / "sweep"), str(tmp_path / "short"), "--out", str(tmp_path / "all")]) == 0
    table = (tmp_path / "all" / "frontier_summary.md").read_text()
    assert "## default.onnx" in table and f"{len(points) + 1} points" in table and table.count("| synthetic |") == 9
    assert (tmp_path / "all" / "default.png").stat().st_size > 10_000
    # results/frontier_* matches the summary's own folder (and any other): those are skipped, not a traceback
    (tmp_path / "frontier_notes").mkdir()
    assert summary([str(tmp_path / "sweep"), str(tmp_path / "all"), str(tmp_path / "frontier_notes"),
                    "--out", str(tmp_path / "all")]) == 0
    assert f"{len(points)} points" in (tmp_path / "all" / "frontier_summary.md").read_text()
    with pytest.raises(ev.EvconvError, match="no sweep points in .*frontier_notes"):
        summary([str(tmp_path / "frontier_notes"), "--out", str(tmp_path / "none")])


def test_granularity_counts_each_mask_exactly(tmp_path):
    """t_p = 0 under every mask: exact; coarser masks never skip more than evconv's 4x4 x 32-channel tiles."""
    import onnx

    from evconv.tools.granularity import granularities, main

    path = tmp_path / "default.onnx"
    onnx.save(build_default_model(), path)
    main([str(path), "--events", "synthetic", "--steps", "3", "--encoding", "voxel:5", "--out", str(tmp_path / "g")])
    points = {p["granularity"]: p for p in json.loads((tmp_path / "g" / "granularity.json").read_text())}
    assert sorted(points) == sorted(granularities(16))
    assert all(p["worst_primary_rel_l2"] <= 1e-5 for p in points.values())
    fine = points["evconv 4x4 x 32 ch"]["conv_skipped"]
    assert fine > 0 and all(points[k]["conv_skipped"] <= fine for k in ("8x8 x 32 ch", "16x16 x 32 ch", "4x4 x all ch"))
    # each mask is really used: coarser tiles skip less, per-pixel masks more (1.2%, 0.0%, 2.5% here)
    assert points["16x16 x 32 ch"]["conv_skipped"] < fine < points["DeltaCNN-style 1x1 x all ch"]["conv_skipped"]


def test_granularity_runs_the_masks_named_and_names_an_unknown_one(tmp_path, capsys):
    """--masks: only the masks named, in that order; an unknown name is refused with the list of names."""
    import onnx

    from evconv.tools.granularity import main

    path = tmp_path / "default.onnx"
    onnx.save(build_default_model(), path)
    main([str(path), "--events", "synthetic", "--steps", "2", "--encoding", "voxel:5", "--masks", "pixel,8x8",
          "--out", str(tmp_path / "g")])
    points = json.loads((tmp_path / "g" / "granularity.json").read_text())
    assert [p["granularity"] for p in points] == ["DeltaCNN-style 1x1 x all ch", "8x8 x 32 ch"]
    with pytest.raises(SystemExit):
        main([str(path), "--events", "synthetic", "--masks", "4x4,2x2", "--out", str(tmp_path / "bad")])
    assert "no mask 2x2; masks: 4x4, 4x4-all, 8x8, 16x16, pixel" in capsys.readouterr().err


@pytest.mark.skipif(not cuda_available(), reason="the GPU latency columns need a CUDA GPU")
def test_granularity_on_a_gpu_times_each_mask_against_dense(tmp_path):
    """--device cuda: each granularity's captured step and the best dense torch run, both measured, in the
    table; the error is still exact."""
    import onnx

    from evconv.tools.granularity import main

    path = tmp_path / "default.onnx"
    onnx.save(build_default_model(), path)
    main([str(path), "--events", "synthetic", "--steps", "6", "--encoding", "voxel:5", "--device", "cuda",
          "--out", str(tmp_path / "g")])
    points = json.loads((tmp_path / "g" / "granularity.json").read_text())
    assert all(p["captured_step_ms"] > 0 and p["best_dense_gpu_ms"] > 0 for p in points)
    assert all(p["worst_primary_rel_l2"] <= 1e-5 for p in points)
    assert "dense / captured" in (tmp_path / "g" / "granularity.md").read_text()


@pytest.mark.parametrize("shape,pads", [((1, 3, 9, 11), (1, 1, 1, 1)), ((2, 5, 8, 5), (0, 2, 1, 0))])
def test_winograd_conv_is_the_conv(shape, pads):
    """tools/precision's Winograd F(4x4, 3x3) conv: the direct conv in float64 on odd sizes and pads; in float32
    its rounding is larger than the direct conv's, as cuDNN's Winograd algorithms' is."""
    from evconv.executors import numpy_ref
    from evconv.ir import Node
    from evconv.tools.precision import winograd_conv

    rng = np.random.default_rng(shape[1])
    x, w = rng.standard_normal(shape), rng.standard_normal((4, shape[1], 3, 3))
    node = Node("Conv", "c", [], [], dict(strides=(1, 1), pads=pads, dilations=(1, 1), group=1))
    exact = numpy_ref.conv(node, x, w).astype(np.float64)
    np.testing.assert_allclose(winograd_conv(x, w, pads), exact, rtol=1e-6, atol=1e-6)
    err32 = np.linalg.norm(winograd_conv(x.astype(np.float32), w.astype(np.float32), pads) - exact)
    assert np.linalg.norm(numpy_ref.conv(node, x.astype(np.float32), w.astype(np.float32)) - exact) < err32


def test_precision_emulates_each_rounding_source_and_keeps_refreshes_exact(tmp_path):
    """tools/precision (what reduced precision costs the incremental outputs): float64 convs stay near the
    NumPy executor's float32 (the fp32 floor), fp16 or TF32 roundings leave fp16-sized errors that the
    integration of increments carries until a refresh, which is exact on a feed-forward model (error 0 at
    every refresh step; a recurrent model's refresh keeps its state's error)."""
    import onnx

    from evconv.tools.default_model import build_feedforward_model
    from evconv.tools.precision import SOURCES, main

    path = tmp_path / "feedforward.onnx"
    onnx.save(build_feedforward_model(), path)
    assert main([str(path), "--events", "synthetic", "--encoding", "voxel:5", "--steps", "9", "--refresh", "4",
                 "--out", str(tmp_path / "p")]) == 0
    rows = {r["source"]: r for r in json.loads((tmp_path / "p" / "precision.json").read_text())["rows"]}
    assert list(rows) == list(SOURCES) and all(r["steps"] == 9 for r in rows.values())
    assert 0 < rows["float64 convs"]["worst_rel_l2"] < rows["Winograd convs"]["worst_rel_l2"] < 1e-4
    for source in ("fp16 weights", "fp16 conv outputs", "fp16 weights and outputs", "TF32 convs", "TF32 weights",
                   "TF32, y↑ rounded in the sparsifier"):
        per_step = rows[source]["per_step"]
        assert 1e-5 < rows[source]["worst_rel_l2"] < 1e-2 and rows[source]["worst_rel_l2"] == max(per_step), source
        assert [per_step[i] for i in (0, 4, 8)] == [0, 0, 0] and min(per_step[1:4]) > 0, source
    assert set(rows["fp16 weights"]["worst_per_output"]) == {"flow"}


def test_state_motion_counts_the_state_units_that_move(tmp_path):
    """tools/state_motion (the floor on state-path work): per state, the share of units moving more than
    a x RMS(state) shrinks as a grows, measured over the steps after --skip; a model with no state is named."""
    import onnx

    from evconv.errors import GraphError
    from evconv.tools.state_motion import main

    path = tmp_path / "default.onnx"
    onnx.save(build_default_model(), path)
    assert main([str(path), "--events", "synthetic", "--encoding", "voxel:5", "--steps", "8", "--skip", "3",
                 "--fractions", "0.001,0.1,10", "--out", str(tmp_path / "motion")]) == 0
    rows = json.loads((tmp_path / "motion" / "state_motion.json").read_text())["rows"]
    assert [r["state"] for r in rows] == ["state"] and rows[0]["steps"] == 5
    moved = list(rows[0]["moved"].values())
    assert moved == sorted(moved, reverse=True) and 0 < moved[0] <= 1 and moved[-1] == 0
    assert rows[0]["increment_rms_over_state_rms"] > 0
    stateless = tmp_path / "relu.onnx"
    onnx.save(one_node_model("Relu", [(1, 5, "H", "W")]), stateless)
    with pytest.raises(GraphError, match="has no recurrent state"):
        main([str(stateless), "--events", "synthetic", "--encoding", "voxel:5", "--out", str(tmp_path / "none")])
