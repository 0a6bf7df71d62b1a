"""What an incremental run skipped, where, and what it saved: per-layer numbers, a rich table, pictures.

`profile_stream` drives a session over a stream against onnxruntime dense and
returns one JSON-ready report (the contract of `evconv profile --json`);
`render_table` prints it; `write_plots` draws the active-tile heatmaps, the
skipped fraction per layer and the error curve.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rich.table import Table

from ..incremental import IncrementalSession
from ..rules import SPARSIFIED_OPS
from ..validation import primary_summary, validate

PROBE_COUNT = 4  # heatmap layers and steps shown by default


@dataclass
class Probes:
    """Active-tile masks of chosen layers at chosen steps, with the input increment they came from."""
    layers: list[str]
    steps: list[int]
    masks: dict[tuple[int, str], np.ndarray] = field(default_factory=dict)  # (step, layer) -> (C blocks, th, tw)
    inputs: dict[int, np.ndarray] = field(default_factory=dict)  # step -> |x↑| summed over channels, (H, W)


def default_probe_layers(session: IncrementalSession, count: int = PROBE_COUNT) -> list[str]:
    """Evenly spaced convolution-like layers with 4-D outputs (the ones the heatmaps can draw)."""
    graph = session.graph
    spatial = [n.name for n in graph.nodes if n.op in SPARSIFIED_OPS and len(graph.values[n.outputs[0]].shape) == 4]
    if len(spatial) <= count:
        return spatial
    return [spatial[round(i * (len(spatial) - 1) / (count - 1))] for i in range(count)]


def default_probe_steps(steps: int, refresh: int, count: int = PROBE_COUNT) -> list[int]:
    """Evenly spaced incremental (not refresh) steps."""
    candidates = [s for s in range(1, steps) if not refresh or s % refresh]
    if len(candidates) <= count:
        return candidates
    return [candidates[round((i + 1) * (len(candidates) - 1) / count)] for i in range(count)]


def layer_rows(session: IncrementalSession) -> list[dict]:
    """Per layer over the incremental steps: tiles, skipped FLOPs, time, state bytes, sparsity lost."""
    graph = session.graph
    steps = [s for s in session.history if not s.refreshed]
    state_bytes = session.plan.bytes_by_node()
    activity: dict[str, np.ndarray] = {name: np.array([s.inputs.get(name, 0.0) for s in steps]) for name in graph.inputs}
    rows = []
    for i, node in enumerate(graph.nodes):
        layers = [s.layers[i] for s in steps]
        total_tiles = int(np.prod(session.tile.grid(graph.values[node.outputs[0]].shape)))
        active = np.array([l.active_tiles for l in layers], float) if layers else np.zeros(1)
        fraction = active / max(total_tiles, 1)
        activity[node.outputs[0]] = fraction
        upstream = [activity[v] for v in graph.variable_inputs(node) if v in activity]
        lost = float(np.mean(fraction - np.max(upstream, axis=0))) if upstream and layers else 0.0
        dense = sum(l.dense_flops for l in layers)
        executed = sum(l.executed_flops for l in layers)
        per_step = max(len(layers), 1)
        rows.append(dict(node=node.name, op=node.op, output_shape=list(graph.values[node.outputs[0]].shape),
                         total_tiles=total_tiles, active_tiles_mean=float(active.mean()),
                         active_tiles_p95=float(np.percentile(active, 95)), active_tile_fraction=float(fraction.mean()),
                         skipped_fraction=1 - executed / dense if dense else 0.0,
                         dense_mflops=dense / per_step / 1e6, executed_mflops=executed / per_step / 1e6,
                         ms_per_step=1e3 * sum(l.seconds for l in layers) / per_step,
                         dense_fallback=session.executor.rules[node.name].dense_fallback, state_bytes=state_bytes.get(node.name, 0),
                         sparsity_lost=lost))
    return rows


def profile_stream(session: IncrementalSession, frames, probes: Probes | None = None, on_step=None,
                   compiled: bool = False) -> dict:
    """Run frames through the session and onnxruntime; return the report (layers, totals, error, per step). On
    a GPU also the captured step and the dense torch runs on the last frame (bench_gpu.dense_baselines; with
    `compiled` torch.compile too), the fastest named: what the incremental step is to be weighed against
    there, since onnxruntime runs on the CPU."""
    first_input = session.inputs[0]
    previous = {}

    def collect(row, frame):
        x = frame[first_input]
        if probes and row["step"] in probes.steps and not row["refreshed"] and x.ndim == 4:
            probes.inputs[row["step"]] = np.abs(x[0] - previous["x"][0]).sum(axis=0)
            for layer, mask in session.executor.probed.items():
                probes.masks[(row["step"], layer)] = mask[0]
        if probes and row["step"] + 1 in probes.steps:
            previous["x"] = x.copy()  # event windows update their buffers in place
        previous["increment"] = x - previous["last"] if "last" in previous else None
        previous["last"] = x.copy()
        if on_step:
            on_step(row, frame)

    if probes:
        session.executor.probes = set(probes.layers)
    session.warm_up()  # the Triton kernels compile now, not inside the first steps' times
    rows = validate(session, frames, on_step=collect)
    session.executor.probes = set()
    last = {first_input: previous["increment"]} if rows and len(rows) > 1 else None
    captured = captured_step_ms(session, last) if last else None
    layers = layer_rows(session)
    device_ms = layer_device_ms(session, last) if captured is not None else None
    fused = session.executor.fused_nodes if device_ms else set()
    for layer in layers if device_ms else []:
        layer["device_ms_per_step"] = device_ms[layer["node"]]
        layer["dense_when_captured"] = layer["node"] in session.executor.dense_convs
        layer["dense_with"] = session.executor.dense_together.get(layer["node"])  # (its time is that conv's)
        layer["fused_when_captured"] = layer["node"] in fused
        layer["one_kernel_when_captured"] = layer["node"] in session.executor.one_kernel_convs
        layer["pixel_lists_when_captured"] = layer["node"] in session.executor.listed_layers
        if layer["node"] in session.executor.way_ms:  # (a conv, as the measured choice timed it)
            layer["ways_ms_when_captured"] = session.executor.way_ms[layer["node"]]
    incremental = [r for r in rows if not r["refreshed"]] or rows
    dense = sum(l["dense_mflops"] for l in layers)
    executed = sum(l["executed_mflops"] for l in layers)
    worst = max(layers, key=lambda l: l["sparsity_lost"])
    totals = dict(dense_mflops=dense, executed_mflops=executed, skipped_fraction=1 - executed / dense if dense else 0.0,
                  ms_per_step=1e3 * float(np.mean([r["seconds"] for r in incremental])),
                  onnxruntime_ms_per_step=1e3 * float(np.mean([r["reference_seconds"] for r in incremental])),
                  ms_per_step_median=1e3 * float(np.median([r["seconds"] for r in rows])),  # refreshes included
                  ms_per_step_p99=1e3 * float(np.percentile([r["seconds"] for r in rows], 99)),
                  state_bytes=session.plan.total_bytes, temporary_bytes=session.plan.temporaries.total_bytes,
                  executor_bytes=session.executor.own_bytes(), most_sparsity_lost=worst["node"])
    if captured is not None:
        from .bench_gpu import best_dense, dense_baselines

        totals["captured_ms_per_step"] = captured
        totals["dense_gpu"] = dense_baselines(session, previous["last"], compiled)
        best, ms = best_dense(totals["dense_gpu"])
        totals.update(best_dense_gpu_ms=ms, best_dense_gpu_run=run_name(best))
        if session.executor.choice_step_ms:  # (the whole step with each candidate choice of the capture)
            totals["choice_step_ms"] = session.executor.choice_step_ms
            totals["cudnn_benchmarked"] = session.executor.cudnn_benchmarked  # (False: its heuristics' algorithms)
    if device_ms:
        totals["device_ms_per_step"] = sum(device_ms.values())
    return dict(executor=session.executor.name, steps=len(rows), incremental_steps=sum(not r["refreshed"] for r in rows),
                tile=dict(height=session.tile.height, width=session.tile.width, channels=session.tile.channels),
                layers=layers, totals=totals,
                error=dict(worst_rel_l2=max(r["rel_l2"] for r in rows), mean_rel_l2=float(np.mean([r["rel_l2"] for r in rows])),
                           worst_max_abs=max(r["max_abs"] for r in rows), **primary_summary(rows)),
                rel_l2=[r["rel_l2"] for r in rows], skipped_fraction=[r["skipped_fraction"] for r in rows],
                refreshed=[r["refreshed"] for r in rows], refresh_overlap=session.overlap_refresh,
                refresh_started=[r["refresh_started"] for r in rows])


def captured_step_ms(session: IncrementalSession, increments: dict, repeats: int = 50) -> float | None:
    """On a GPU, the steady-state step as the captured CUDA graph runs it (no per-layer stats, nothing read
    back), timed by CUDA events over replays of the stream's last real input increment; None elsewhere. It
    advances the state, so it runs after the report's steps."""
    executor = _gpu_executor(session)
    if executor is None:
        return None
    import torch

    increments = {name: torch.from_numpy(v).to(executor.device) for name, v in increments.items()}
    collect, executor.collect_stats = executor.collect_stats, False
    try:
        executor.step(increments)  # capture
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        for _ in range(repeats):
            executor.step(increments)
        end.record()
        torch.cuda.synchronize()
        return start.elapsed_time(end) / repeats
    finally:
        executor.collect_stats = collect


def layer_device_ms(session: IncrementalSession, increments: dict) -> dict[str, float] | None:
    """On a GPU, each layer's kernel time in a step on the stream's last increment (the torch profiler)."""
    executor = _gpu_executor(session)
    return None if executor is None else executor.layer_device_ms(increments)


def _gpu_executor(session: IncrementalSession):
    executor = session.executor
    return executor if getattr(executor, "device", None) is not None and executor.device.type == "cuda" else None


def _count(value: float) -> str:
    return f"{value:,.0f}" if value >= 10 else f"{value:.1f}"


def render_table(report: dict, title: str) -> Table:
    """The per-layer table; the layer that loses the most sparsity is marked."""
    gpu = "device_ms_per_step" in report["totals"]
    table = Table("layer", "op", "output", "active tiles", "p95", "of", "skipped", "dense MFLOPs", "executed MFLOPs",
                  "ms/step", *["GPU us/step", "GPU way"] * gpu, "fallback", "state KiB", title=title)
    worst = report["totals"]["most_sparsity_lost"]
    for l in report["layers"]:
        marked = l["node"] == worst
        table.add_row(l["node"] + (" ◀ most sparsity lost" if marked else ""), l["op"],
                      "x".join(str(d) for d in l["output_shape"]),
                      _count(l["active_tiles_mean"]), _count(l["active_tiles_p95"]), f"{l['total_tiles']:,}",
                      f"{l['skipped_fraction']:.1%}", f"{l['dense_mflops']:.2f}", f"{l['executed_mflops']:.2f}",
                      f"{l['ms_per_step']:.2f}", *_gpu_us(l, gpu), "yes" if l["dense_fallback"] else "",
                      f"{l['state_bytes'] / 1024:.0f}", style="bold red" if marked else None)
    t = report["totals"]
    table.add_row("total", "", "", "", "", "", f"{t['skipped_fraction']:.1%}", f"{t['dense_mflops']:.2f}",
                  f"{t['executed_mflops']:.2f}", f"{t['ms_per_step']:.2f}", *_gpu_us(t, gpu), "",
                  f"{t['state_bytes'] / 1024:.0f}", style="bold")
    return table


def _gpu_us(row: dict, shown: bool) -> list[str]:
    """The GPU columns, where the report has them: the kernel time and how the captured step ran the node."""
    return [f"{1e3 * row['device_ms_per_step']:.1f}", _gpu_way(row)] if shown else []


def _gpu_way(row: dict) -> str:
    if row.get("dense_with"):
        return f"cuDNN, in {row['dense_with']}'s"
    if row.get("dense_when_captured"):
        return "cuDNN"
    if row.get("fused_when_captured"):
        return "fused kernel, pixel lists" if row.get("pixel_lists_when_captured") else "fused kernel"
    return "one masked kernel" if row.get("one_kernel_when_captured") else ""


def markdown_table(report: dict) -> str:
    gpu = "device_ms_per_step" in report["totals"]
    lines = ["| layer | op | output | active tiles (mean / p95 / total) | skipped FLOPs | dense MFLOPs | executed MFLOPs "
             "| ms/step |" + " GPU us/step | GPU way |" * gpu + " dense fallback | state KiB |",
             "| --- " * (10 + 2 * gpu) + "|"]
    for l in report["layers"]:
        mark = " (most sparsity lost)" if l["node"] == report["totals"]["most_sparsity_lost"] else ""
        lines.append(f"| {l['node']}{mark} | {l['op']} | {'x'.join(map(str, l['output_shape']))} "
                     f"| {_count(l['active_tiles_mean'])} / {_count(l['active_tiles_p95'])} / {l['total_tiles']} "
                     f"| {l['skipped_fraction']:.1%} | {l['dense_mflops']:.2f} | {l['executed_mflops']:.2f} "
                     f"| {l['ms_per_step']:.2f} |" + "".join(f" {v} |" for v in _gpu_us(l, gpu))
                     + f" {'yes' if l['dense_fallback'] else 'no'} | {l['state_bytes'] / 1024:.0f} |")
    t = report["totals"]
    lines.append(f"| total | | | | {t['skipped_fraction']:.1%} | {t['dense_mflops']:.2f} | {t['executed_mflops']:.2f} "
                 f"| {t['ms_per_step']:.2f} |" + "".join(f" {v} |" for v in _gpu_us(t, gpu))
                 + f" | {t['state_bytes'] / 1024:.0f} |")
    return "\n".join(lines) + "\n"


def summary_line(report: dict) -> str:
    """One paragraph: what was skipped, where sparsity was lost, time against onnxruntime, error, memory."""
    t, e = report["totals"], report["error"]
    return (f"{report['steps']} steps of {report['step_ms']} ms ({report['events']}, {report['encoding']}, "
            f"{report['window_ms']} ms window), t_p={report['threshold']}, refresh every {report['refresh']}"
            f"{' (overlapped)' if report.get('refresh_overlap') else ''}: "
            f"skipped {t['skipped_fraction']:.1%} of {t['dense_mflops']:.1f} MFLOPs per step; most sparsity lost at "
            f"{t['most_sparsity_lost']}; {t['ms_per_step']:.1f} ms/step ({report['executor']} executor{_captured(t)}) vs "
            f"{t['onnxruntime_ms_per_step']:.1f} ms/step onnxruntime dense; error vs onnxruntime: worst relative L2 "
            f"{e['worst_rel_l2']:.2e}, mean {e['mean_rel_l2']:.2e} (primary outputs {e['worst_primary_rel_l2']:.2e}, "
            f"mean {e['mean_primary_rel_l2']:.2e}{_task_text(e['task'])}); planned memory: state {t['state_bytes'] / 2**20:.1f} MiB, "
            f"step temporaries {t['temporary_bytes'] / 2**20:.1f} MiB"
            + (f", the executor's own buffers {t['executor_bytes'] / 2**20:.1f} MiB" if t.get("executor_bytes") else ""))


def _task_text(task: dict) -> str:
    parts = []
    for name, measures in task.items():
        for key, v in measures.items():
            unit = {"epe_px": " px EPE", "relative_epe": " relative EPE", "psnr_db": " dB PSNR"}[key]
            parts.append(f"{name}: {v['mean']:.3g}{unit} (worst {v['worst']:.3g})")
    return "; " + ", ".join(parts) if parts else ""


def _captured(totals: dict) -> str:
    ms = totals.get("captured_ms_per_step")
    if ms is None:
        return ""
    dense = totals.get("best_dense_gpu_ms")
    against = "" if dense is None else (f", against {dense:.3f} ms for the best dense torch run on the GPU "
                                        f"({totals['best_dense_gpu_run']}: {dense / ms:.2f}x)")
    algorithms = "" if totals.get("cudnn_benchmarked", True) else ", its dense convs on cuDNN's heuristics' algorithms"
    return f" with per-layer stats; {ms:.3f} ms as one captured CUDA graph{algorithms}{against}"


def run_name(key: str) -> str:
    """dense_graph_fp16_ms -> "graph fp16"."""
    return key.removeprefix("dense_").removesuffix("_ms").replace("_", " ")


def write_report(report: dict, probes: Probes | None, directory: str | Path) -> None:
    """The pictures, profile.md (summary and table) and profile.json into `directory`; report["plots"] lists
    the pictures."""
    report["plots"] = write_plots(report, probes, directory)
    Path(directory, "profile.md").write_text(f"# {report['model']}\n\n{summary_line(report)}\n\n{markdown_table(report)}")
    Path(directory, "profile.json").write_text(json.dumps(report, indent=1))


def write_plots(report: dict, probes: Probes | None, directory: str | Path) -> list[str]:
    """heatmaps.png (active tiles over the input increment), skipped_per_layer.png, error.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    written = []

    def save(fig, name):
        fig.tight_layout()
        fig.savefig(directory / name, dpi=100)
        plt.close(fig)
        written.append(str(directory / name))

    if probes and probes.inputs:
        steps = sorted(probes.inputs)
        fig, axes = plt.subplots(len(probes.layers), len(steps), squeeze=False,
                                 figsize=(3 * len(steps), 2.6 * len(probes.layers)))
        for col, step in enumerate(steps):
            events = probes.inputs[step]
            h, w = events.shape
            for row, layer in enumerate(probes.layers):
                ax = axes[row][col]
                mask = probes.masks.get((step, layer))
                if mask is not None:  # fraction of channel blocks active per tile, stretched over the input
                    active = np.ma.masked_equal(mask.mean(axis=0), 0)
                    ax.imshow(active, cmap="autumn_r", vmin=0, vmax=1, extent=(0, w, h, 0), interpolation="nearest")
                ax.imshow(np.ma.masked_equal(events > 0, False), cmap="Blues", vmin=0, vmax=1, extent=(0, w, h, 0),
                          interpolation="nearest")
                ax.set_facecolor("white")
                if mask is not None:
                    ax.set_title(f"{layer} step {step}: {mask.mean():.0%} active", fontsize=8)
                ax.set_xticks([])
                ax.set_yticks([])
        fig.suptitle("active tiles (yellow: few channel blocks, red: all) and the pixels the input increment "
                     "touched (blue)", fontsize=9)
        save(fig, "heatmaps.png")

    layers = [l for l in report["layers"] if l["op"] in SPARSIFIED_OPS] or report["layers"]
    fig, ax = plt.subplots(figsize=(max(6.0, 0.25 * len(layers)), 3.5))
    x = np.arange(len(layers))
    ax.bar(x, [100 * l["skipped_fraction"] for l in layers], label="skipped FLOPs")
    ax.plot(x, [100 * l["active_tile_fraction"] for l in layers], "o-", color="C3", label="active tiles")
    ax.set_xticks(x, [l["node"] for l in layers], rotation=90, fontsize=6)
    ax.set_ylabel("%")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=8)
    ax.set_title("along the network (incremental steps)")
    save(fig, "skipped_per_layer.png")

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    steps = np.arange(len(report["rel_l2"]))
    top.semilogy(steps, np.maximum(report["rel_l2"], 1e-9))
    refreshes = np.array(report["refreshed"], bool) | np.array(report["refresh_started"], bool)
    for s in steps[refreshes]:
        top.axvline(s, color="0.8", lw=0.5)
    top.set_ylabel("relative L2 vs onnxruntime")
    bottom.plot(steps, report["skipped_fraction"])
    bottom.set_ylabel("skipped FLOPs")
    bottom.set_xlabel("step (grey lines: dense refresh, or an overlapped one started)")
    save(fig, "error.png")
    return written
