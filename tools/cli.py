"""The evconv command line: inspect and compare, dense or incremental (JSON outputs are a contract: extend, never break)."""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np
from rich.console import Console
from rich.table import Table

import runtime as ev
from runtime.cost import node_flops, node_params
from runtime.errors import EvconvError, FeedError, ShapeError

from runtime.events import read_events, sliding_windows, synthetic_events
from runtime.incremental import IncrementalSession
from runtime.validation import random_walk, validate

from .default_model import build_default_model
from .stream_report import parse_encoding, stream_shapes

DEFAULT_MODEL = "default"


def _parse_shapes(items: list[str]) -> dict[str, tuple[int, ...]]:
    shapes = {}
    for item in items or []:
        name, sep, dims = item.rpartition("=")
        try:
            shapes[name] = tuple(int(d) for d in dims.lower().split("x"))
        except ValueError:
            sep = ""
        if not sep or not name:
            raise ShapeError(f"--shape '{item}' is not NAME=D1xD2x...; e.g. --shape voxel=1x5x240x320")
    return shapes


def _load(args):
    if args.model == DEFAULT_MODEL:
        return ev.load_model(build_default_model(), strict=False, name="default (the bundled FireNet-like model)")
    return ev.load_model(args.model, strict=False)


def _value_json(graph, name):
    value = graph.values[name]
    return dict(name=name, shape=list(value.shape), dtype=str(value.dtype))


def inspect_report(model, shapes) -> dict:
    report = dict(model=model.source, opset=model.opset, unsupported=model.unsupported())
    report["inputs"] = [dict(name=s.name, shape=list(s.shape), dtype=str(s.dtype)) for s in model.inputs]
    if report["unsupported"]:
        return report
    graph = model.bind(model.input_shapes(shapes))
    report["outputs"] = [_value_json(graph, n) for n in graph.outputs]
    report["nodes"] = [dict(name=n.name, op=n.op, group=n.group.value, inputs=n.inputs, outputs=n.outputs,
                            output_shapes=[list(graph.values[o].shape) for o in n.outputs],
                            params=node_params(graph, n), flops=node_flops(graph, n)) for n in graph.nodes]
    report["totals"] = dict(nodes=len(graph.nodes), params=sum(n["params"] for n in report["nodes"]),
                            flops=sum(n["flops"] for n in report["nodes"]))
    return report


def cmd_inspect(args, console) -> int:
    report = inspect_report(_load(args), _parse_shapes(args.shape))
    if args.json:
        print(json.dumps(report))
        return 1 if report["unsupported"] else 0
    console.print(f"[bold]{report['model']}[/] opset {report['opset']}; inputs: "
                  + ", ".join(f"{i['name']} {i['shape']}" for i in report["inputs"]))
    if report["unsupported"]:
        table = Table("node", "op", "domain", title="unsupported ops")
        for u in report["unsupported"]:
            table.add_row(u["node"], u["op"], u["domain"])
        console.print(table)
        console.print(f"supported ops: {', '.join(ev.importers_supported_ops())}")
        return 1
    table = Table("node", "op", "group", "output shape", "params", "MFLOPs", title="layers")
    for n in report["nodes"]:
        table.add_row(n["name"], n["op"], n["group"], " ".join(str(s) for s in n["output_shapes"]),
                      f"{n['params']:,}", f"{n['flops'] / 1e6:.2f}")
    totals = report["totals"]
    table.add_row("total", "", "", "", f"{totals['params']:,}", f"{totals['flops'] / 1e6:.2f}", style="bold")
    console.print(table)
    return 0


def _feeds(args, model, shapes):
    if args.inputs == "random":
        return ev.random_feeds(model, shapes or None, seed=args.seed)
    try:
        with np.load(args.inputs) as data:
            return {name: data[name] for name in data.files}
    except (OSError, ValueError) as exc:
        raise FeedError(f"--inputs {args.inputs}: not a readable .npz file of arrays named by input ({exc})") from None


def _stream(args, model, shapes):
    """Frames for the incremental comparison: events through an encoding, or a random walk."""
    if args.events is None:
        return model.input_shapes(shapes or None), (
            {k: v for k, v in f.items()} for f in random_walk(model.input_shapes(shapes or None), args.steps,
                                                                 seed=args.seed))
    events = synthetic_events() if args.events == "synthetic" else read_events(args.events)
    encoding, bins = parse_encoding(args.encoding)
    window, step = int(args.window * 1000), int(args.step * 1000)
    first, _ = next(sliding_windows(events, encoding, window, step, bins, steps=1))
    name = model.inputs[0].name
    shapes = {**stream_shapes(model, name, first.shape), **shapes}
    return shapes, ({name: x} for x, _ in sliding_windows(events, encoding, window, step, bins, steps=args.steps))


def _incremental_report(args, model, shapes) -> dict:
    shapes, frames = _stream(args, model, shapes)
    session = IncrementalSession(model, shapes, threshold=args.threshold, refresh_every=args.refresh)
    if args.events is None:  # the random walk also drives state inputs; keep only the session's inputs
        frames = ({k: v for k, v in f.items() if k in session.inputs} for f in frames)
    rows = validate(session, frames)
    outputs = {name: {key: max(r["outputs"][name][key] for r in rows) for key in ("max_abs", "rel_l2")}
               for name in rows[0]["outputs"]}
    return dict(outputs=outputs, worst_rel_l2=max(r["rel_l2"] for r in rows), steps=len(rows),
                threshold=args.threshold, refresh=args.refresh, events=args.events,
                rel_l2=[r["rel_l2"] for r in rows], skipped_fraction=[r["skipped_fraction"] for r in rows],
                refreshed=[r["refreshed"] for r in rows])


def cmd_compare(args, console) -> int:
    model = _load(args)
    if model.unsupported():
        u = model.unsupported()[0]
        raise ev.errors.UnsupportedOpError(u["node"], u["op"], u["domain"], u["opset"], ev.importers_supported_ops())
    shapes = _parse_shapes(args.shape)
    if args.steps or args.events:
        args.steps = args.steps or 100
        report = dict(model=model.source, inputs="events" if args.events else "random-walk",
                      **_incremental_report(args, model, shapes))
    else:
        feeds = _feeds(args, model, shapes)
        report = dict(model=model.source, inputs=args.inputs, **ev.compare_with_onnxruntime(model, feeds))
    failed = args.tol is not None and report["worst_rel_l2"] > args.tol
    if args.json:
        print(json.dumps(report))
        return 1 if failed else 0
    table = Table("output", "max abs error", "relative L2 error", title=f"evconv (NumPy) vs onnxruntime: {model.source}")
    for name, stats in report["outputs"].items():
        table.add_row(name, f"{stats['max_abs']:.3e}", f"{stats['rel_l2']:.3e}")
    console.print(table)
    if "steps" in report:
        incremental = [f for f, r in zip(report["skipped_fraction"], report["refreshed"]) if not r]
        console.print(f"{report['steps']} steps, t_p={report['threshold']}, refresh every {report['refresh']}: "
                      f"mean skipped FLOPs {np.mean(incremental) if incremental else 0:.1%} (incremental steps)")
    console.print(f"worst relative L2 error: {report['worst_rel_l2']:.3e}"
                  + (f" [red]> --tol {args.tol}[/]" if failed else ""))
    return 1 if failed else 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="evconv", description="Incremental CNN inference on event-camera streams.")
    sub = parser.add_subparsers(dest="command", required=True)

    def model_command(name, help_text):
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.add_argument("model", nargs="?", default=DEFAULT_MODEL,
                       help=f"an ONNX file, or '{DEFAULT_MODEL}' (the bundled FireNet-like model; the default)")
        p.add_argument("--shape", action="append", metavar="NAME=D1xD2x..",
                       help="concrete shape of an input with symbolic dims (repeatable)")
        p.add_argument("--json", action="store_true", help="print one JSON object on stdout instead of tables")
        return p

    model_command("inspect", "List ops, shapes, parameters and FLOPs per layer, and any unsupported op.")
    compare = model_command("compare", "Run the NumPy interpreter and onnxruntime on the same inputs; print errors.")
    compare.add_argument("--inputs", default="random", metavar="random|FILE.npz",
                         help="seeded random inputs (default) or an .npz with one array per input name")
    compare.add_argument("--seed", type=int, default=0, help="seed of the random inputs")
    compare.add_argument("--tol", type=float, help="exit 1 when the worst relative L2 error exceeds this")
    compare.add_argument("--steps", type=int, help="run this many steps incrementally vs dense (default 100 with --events)")
    compare.add_argument("--threshold", type=float, default=0.1, help="t_p of the sparsifiers (0: exact)")
    compare.add_argument("--refresh", type=int, default=100, help="dense refresh every N steps")
    compare.add_argument("--events", metavar="FILE|synthetic",
                         help="an event file (.txt .npz .npy .h5 .aedat4 .raw) or 'synthetic' (the bundled scene)")
    compare.add_argument("--encoding", default="voxel:5", metavar="NAME[:BINS]",
                         help="voxel[:B], count, timestamp or frame (default voxel:5)")
    compare.add_argument("--window", type=float, default=50.0, help="window length in ms (default 50)")
    compare.add_argument("--step", type=float, default=1.0, help="window step in ms (default 1)")
    return parser


COMMANDS = {"inspect": cmd_inspect, "compare": cmd_compare}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    console = Console(stderr=False)
    try:
        return COMMANDS[args.command](args, console)
    except EvconvError as exc:
        print(f"evconv: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
