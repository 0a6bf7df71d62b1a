"""Run an event stream through a model incrementally and densely; write per-step errors,
per-layer skipped fractions (a Markdown table) and the error curve (PNG).

    python -m tools.stream_report MODEL --events FILE [--encoding voxel:5] [--steps 1000]
        [--threshold 0.1] [--refresh 100] [--out results/NAME]
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

import runtime as ev
from runtime.events import read_events, sliding_windows
from runtime.incremental import IncrementalSession
from runtime.validation import validate


def parse_encoding(text: str) -> tuple[str, int | None]:
    name, _, bins = text.partition(":")
    return name, int(bins) if bins else None


def stream_shapes(model, first_input: str, frame_shape) -> dict:
    """Bind the model's symbolic dims from the encoded frame's shape, for every input that shares them."""
    spec = {s.name: s for s in model.inputs}
    symbols = {d: v for d, v in zip(spec[first_input].shape, frame_shape) if not isinstance(d, int)}
    return {name: tuple(symbols.get(d, d) for d in s.shape) for name, s in spec.items()}


def layer_table(session: IncrementalSession) -> list[dict]:
    steps = [s for s in session.history if not s.refreshed]
    rows = []
    for i, node in enumerate(session.graph.nodes):
        layers = [s.layers[i] for s in steps]
        active = np.array([l.active_tiles / l.total_tiles for l in layers]) if layers else np.zeros(1)
        dense = sum(l.dense_flops for l in layers)
        executed = sum(l.executed_flops for l in layers)
        rows.append(dict(node=node.name, op=node.op, active_tile_fraction=float(active.mean()),
                         active_tile_fraction_p95=float(np.percentile(active, 95)),
                         skipped_flops_fraction=1 - executed / dense if dense else 0.0,
                         dense_mflops=dense / max(len(layers), 1) / 1e6,
                         executed_mflops=executed / max(len(layers), 1) / 1e6,
                         dense_fallback=layers[0].dense_fallback if layers else False))
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model")
    parser.add_argument("--events", required=True)
    parser.add_argument("--encoding", default="voxel:5")
    parser.add_argument("--window", type=float, default=50.0, help="ms")
    parser.add_argument("--step", type=float, default=1.0, help="ms")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--threshold", type=float, default=0.1)
    parser.add_argument("--refresh", type=int, default=100)
    parser.add_argument("--out", default="results/stream")
    args = parser.parse_args(argv)

    events = read_events(args.events)
    encoding, bins = parse_encoding(args.encoding)
    frames = sliding_windows(events, encoding, int(args.window * 1000), int(args.step * 1000), bins, steps=args.steps)
    first, _ = next(iter(sliding_windows(events, encoding, int(args.window * 1000), int(args.step * 1000), bins, steps=1)))
    model = ev.load_model(args.model)
    shapes = stream_shapes(model, model.inputs[0].name, first.shape)  # the events feed the first input
    session = IncrementalSession(model, shapes, threshold=args.threshold, refresh_every=args.refresh)
    bar = tqdm(total=args.steps, desc="steps", unit="step")
    rows = validate(session, ({session.inputs[0]: x} for x, _ in frames), on_step=lambda r: bar.update())
    bar.close()

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    path = lambda suffix: out.parent / (out.name + suffix)  # noqa: E731 (names like "tp0.1" keep their dot)
    layers = layer_table(session)
    incremental = [r for r in rows if not r["refreshed"]]
    summary = dict(model=str(args.model), events=str(args.events), encoding=args.encoding, window_ms=args.window,
                   step_ms=args.step, threshold=args.threshold, refresh=args.refresh, steps=len(rows),
                   worst_rel_l2=max(r["rel_l2"] for r in rows), mean_rel_l2=float(np.mean([r["rel_l2"] for r in rows])),
                   mean_skipped_fraction=float(np.mean([r["skipped_fraction"] for r in incremental])) if incremental else 0.0,
                   rel_l2=[r["rel_l2"] for r in rows], skipped_fraction=[r["skipped_fraction"] for r in rows],
                   layers=layers)
    path(".json").write_text(json.dumps(summary, indent=1))
    lines = [f"# {Path(args.model).name} on {Path(args.events).name}: {args.encoding}, {args.window} ms window, "
             f"{args.step} ms step, t_p={args.threshold}, refresh every {args.refresh}, {len(rows)} steps", "",
             f"worst relative L2 error {summary['worst_rel_l2']:.4f}, mean {summary['mean_rel_l2']:.4f}; "
             f"mean skipped FLOPs {summary['mean_skipped_fraction']:.1%}", "",
             "| layer | op | active tiles (mean) | p95 | skipped FLOPs | dense MFLOPs | executed MFLOPs | dense fallback |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in layers:
        lines.append(f"| {r['node']} | {r['op']} | {r['active_tile_fraction']:.1%} | {r['active_tile_fraction_p95']:.1%} "
                     f"| {r['skipped_flops_fraction']:.1%} | {r['dense_mflops']:.2f} | {r['executed_mflops']:.2f} "
                     f"| {'yes' if r['dense_fallback'] else 'no'} |")
    path(".md").write_text("\n".join(lines) + "\n")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    ax1.semilogy([r["step"] for r in rows], [max(r["rel_l2"], 1e-9) for r in rows])
    ax1.set_ylabel("relative L2 error")
    ax1.set_title(f"{Path(args.model).name}: incremental vs onnxruntime (t_p={args.threshold}, refresh {args.refresh})")
    ax2.plot([r["step"] for r in rows], [r["skipped_fraction"] for r in rows])
    ax2.set_ylabel("skipped FLOPs")
    ax2.set_xlabel("step (1 ms)")
    fig.tight_layout()
    fig.savefig(path(".png"), dpi=100)
    print("\n".join(lines[:3]))


if __name__ == "__main__":
    main()
