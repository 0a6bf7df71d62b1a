"""The evconv command line: inspect and compare, dense or incremental (JSON outputs are a contract: extend, never break)."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

import evconv as ev

from ..calibration import calibrate, conv_skipped_fraction, load_calibration
from ..executors import resolve_device
from ..errors import EvconvError, FeedError, GraphError, ShapeError, ShapeInferenceError, SymbolicDimsError
from ..incremental import IncrementalSession, find_state_pairs
from ..ir import named_state_pairs
from ..inspection import inspect_report
from ..validation import random_walk, stream_report

from .default_model import HEIGHT, WIDTH, build_default_model, build_feedforward_model
from .images import image_like, write_frames
from .profile import (Probes, default_probe_layers, default_probe_steps, profile_stream, render_table, summary_line,
                      write_report)
from .streams import AUTO, SYNTHETIC, EventStream

DEFAULT_MODEL, FEEDFORWARD_MODEL = "default", "default-feedforward"
BUNDLED = {DEFAULT_MODEL: (build_default_model, "the bundled FireNet-like model"),  # name: (builder, what it is)
           FEEDFORWARD_MODEL: (build_feedforward_model, "the bundled feed-forward FireFlowNet-like model")}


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
    if args.model in BUNDLED:  # built at the demo's sensor size when it is given a recording
        size = getattr(args, "default_model_size", None) or (HEIGHT, WIDTH)
        build, what = BUNDLED[args.model]
        return ev.load_model(build(*size), strict=False, name=f"{args.model} ({what})")
    args.loaded_model = ev.load_model(args.model, strict=False)  # main() reports the batch dims it bound
    return args.loaded_model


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
        console.print(f"supported ops: {', '.join(ev.supported_ops())}")
        return 1
    mflops = lambda flops: "" if flops is None else f"{flops / 1e6:.2f}"  # noqa: E731  (None: symbolic shapes)
    table = Table("node", "op", "group", "output shape", "params", "MFLOPs", title="layers")
    for n in report["nodes"]:
        op = f"{n['op']} ({', '.join(n['fused'])})" if "fused" in n else n["op"]
        table.add_row(n["name"], op, n["group"] or "", " ".join(str(s) for s in n["output_shapes"]),
                      f"{n['params']:,}", mflops(n["flops"]))
    totals = report["totals"]
    table.add_row("total", "", "", "", f"{totals['params']:,}", mflops(totals["flops"]), style="bold")
    console.print(table)
    if "symbolic" in report:
        spec = next(i for i in report["inputs"] if i["name"] == report["symbolic"])
        console.print(f"shapes are symbolic: FLOPs need concrete ones{_shape_hint(spec['name'], spec['shape'])}")
    return 0


def _feeds(args, model, shapes):
    if args.inputs == "random":
        return ev.random_feeds(model, shapes or None, seed=args.seed)
    try:
        with np.load(args.inputs) as data:
            return {name: data[name] for name in data.files}
    except (OSError, ValueError) as exc:
        raise FeedError(f"--inputs {args.inputs}: not a readable .npz file of arrays named by input ({exc})") from None


def _stream(args) -> EventStream:
    args.stream = EventStream(args.events, args.encoding, args.window, args.step, args.steps,  # main() prints its notes
                              getattr(args, "batch", 1), getattr(args, "batch_offset", None), getattr(args, "fit", False))
    return args.stream


def _layer_thresholds(items: list[str] | None) -> dict[str, float]:
    thresholds = {}
    for item in items or []:
        name, sep, value = item.rpartition("=")
        try:
            thresholds[name] = float(value)
        except ValueError:
            sep = ""
        if not sep or not name:
            raise GraphError(f"--layer-threshold '{item}' is not LAYER=T; e.g. --layer-threshold /G1/update_gate/Conv=0.3")
    return thresholds


def _declared_states(args) -> dict[str, str]:
    pairs = {}
    for item in getattr(args, "state", None) or []:
        name, sep, output = item.partition("=")
        if not (sep and name and output):
            raise GraphError(f"--state '{item}' is not INPUT=OUTPUT; e.g. --state h0=h0_out")
        pairs[name] = output
    return pairs


def _session(args, model, shapes, **overrides) -> IncrementalSession:
    """On a GPU: the Triton executor, refreshed by the torch dense executor (checked against onnxruntime by
    compare and profile). A calibration file sets the gate and the thresholds; --state adds state pairs to
    those the names give."""
    args.device = resolve_device(getattr(args, "device", "cpu"))
    declared = _declared_states(args)
    if declared:
        shapes = model.input_shapes(shapes, declared)
        overrides = dict(state_map={**find_state_pairs(model.bind(shapes)), **declared}, **overrides)
    thresholds = _layer_thresholds(args.layer_threshold)
    if getattr(args, "calibration", None):
        calibration = load_calibration(args.calibration)
        args.gate, args.threshold = calibration["gate"], calibration["threshold"]
        thresholds = {**calibration["thresholds"], **thresholds}
    options = dict(threshold=args.threshold, thresholds=thresholds, refresh_every=args.refresh, device=args.device,
                   history=None, gate=args.gate,  # history: the commands report over all their --steps
                   budget=args.tile_budget, state_threshold=args.state_threshold,
                   precision=getattr(args, "precision", None),
                   overlap_refresh={"auto": None, "on": True, "off": False}[args.refresh_overlap])
    return IncrementalSession(model, shapes, **{**options, **overrides})


def _incremental_report(args, model, shapes) -> dict:
    """Incremental vs dense over an event stream, or over a random walk of every input (with progress)."""
    placement = {}
    if args.events is None:
        walk_shapes = model.input_shapes(shapes or None)
        session = _session(args, model, walk_shapes)
        frames = ({k: v for k, v in f.items() if k in session.inputs}  # the session feeds the state inputs
                  for f in random_walk(walk_shapes, args.steps, seed=args.seed))
    else:
        stream = _stream(args)
        model = stream.model_for(model)
        session = _fed_by_stream(_session(args, model, {**stream.shapes_for(model, _declared_states(args), shapes),
                                                         **shapes}))
        frames = ({session.inputs[0]: x} for x in stream.frames())
        placement = stream.placement()
    progress, advance = _progress(args.steps)
    with progress:
        report = stream_report(session, frames, on_step=advance)
    return dict(**report, threshold=args.threshold, refresh=args.refresh, events=args.events,
                gate=args.gate, tile_budget=args.tile_budget, state_threshold=args.state_threshold, **placement)


def _supported(model):
    if model.unsupported():
        u = model.unsupported()[0]
        raise ev.errors.UnsupportedOpError(u["node"], u["op"], u["domain"], u["opset"], ev.supported_ops())
    return model


class _LogProgress:
    """Progress where stderr is not a terminal (a log, CI): one line every `every` seconds."""

    def __init__(self, total: int | None, every: float = 5.0, unit: str = "steps"):
        self.total, self.every, self.done, self.unit = total, every, 0, unit
        self.start = self.last = time.monotonic()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def advance(self, *_):
        self.done += 1
        now = time.monotonic()
        if now - self.last < self.every:
            return
        self.last, rate = now, self.done / (now - self.start)
        of = f"/{self.total}" if self.total else ""
        left = f", about {(self.total - self.done) / rate:.0f} s left" if self.total else ""
        print(f"evconv: {self.done}{of} {self.unit}, {rate:.1f}/s{left}", file=sys.stderr, flush=True)


def _progress(total: int | None, unit: str = "steps"):
    """Progress on stderr (stdout stays clean for --json): a bar on a terminal, else a line every few
    seconds; returns (context manager, advance() to call per step, or per whatever `unit` counts)."""
    console = Console(stderr=True)
    if not console.is_terminal:
        log = _LogProgress(total, unit=unit)
        return log, log.advance
    progress = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                        console=console, transient=True)
    task = progress.add_task(unit, total=total)
    return progress, lambda *_: progress.advance(task)


def _stream_session(args):
    stream = _stream(args)
    model = stream.model_for(_supported(_load(args)))
    given = _parse_shapes(args.shape)
    session = _session(args, model, {**stream.shapes_for(model, _declared_states(args), given), **given})
    return model, stream, _fed_by_stream(session)


def _fed_by_stream(session: IncrementalSession) -> IncrementalSession:
    """The stream feeds one input; any other must be a recurrent state (else: which, and how to say so)."""
    fed, *others = session.inputs
    if others:
        shape = {name: session.graph.values[name].shape for name in others}
        alike = {name: [o for o in session.graph.outputs if session.graph.values[o].shape == shape[name]]
                 for name in others}
        raise GraphError(f"the stream feeds input '{fed}'; the model's other input(s) {others} are not recurrent "
                         "states by their names (no output shares the name's stem and shape): declare each with "
                         "--state INPUT=OUTPUT, the output fed back to it ("
                         + "; ".join(f"outputs shaped as '{n}': {alike[n] or 'none'}" for n in others) + ")")
    return session


def _profile_report(args) -> dict:
    """`evconv profile`'s run and report (its pictures written when --plots names a folder)."""
    model, stream, session = _stream_session(args)
    layers = args.layers.split(",") if args.layers else default_probe_layers(session)
    unknown = set(layers) - {n.name for n in session.graph.nodes}
    if unknown:
        raise GraphError(f"--layers: no layer named {sorted(unknown)} in the model; `evconv inspect` lists them")
    _check_compile_dense(args)
    probes = Probes(layers, default_probe_steps(args.steps, args.refresh)) if args.plots else None
    progress, advance = _progress(args.steps)
    with progress:
        report = profile_stream(session, ({session.inputs[0]: x} for x in stream.frames()), probes, advance,
                                compiled=args.compile_dense)
    report = dict(model=model.source, **stream.json(), threshold=args.threshold, refresh=args.refresh,
                  device=args.device, precision=session.executor.precision, gate=args.gate,
                  tile_budget=args.tile_budget,
                  state_threshold=args.state_threshold, **report)
    if args.plots:
        write_report(report, probes, args.plots)
    return report


def _check_compile_dense(args) -> None:
    if args.compile_dense and args.device != "cuda":  # (args.device resolved)
        raise EvconvError("--compile-dense times a dense run on the GPU: it needs --device cuda (or auto, with a GPU)")


def _print_profile(report: dict, plots: str | None, console) -> None:
    console.print(render_table(report, f"{report['model']}: {report['steps']} steps"))
    console.print(summary_line(report))
    if plots:
        console.print(f"pictures: {', '.join(report['plots'])} (report: {plots}/profile.json, profile.md)")


def cmd_profile(args, console) -> int:
    report = _profile_report(args)
    if args.json:
        print(json.dumps(report))
    else:
        _print_profile(report, args.plots, console)
    return 0


def _aligned_encoding(encoding: str) -> str:
    """voxel[:B] -> voxel_aligned[:B] (its bins on an absolute time grid: sparse increments); others as given."""
    name, sep, bins = encoding.partition(":")
    return f"voxel_aligned{sep}{bins}" if name == "voxel" else encoding


def cmd_demo(args, console) -> int:
    """The bundled recurrent model, then the bundled feed-forward one on the aligned encoding: where a recurrent
    state moves everywhere little is skipped; a feed-forward network skips what its input leaves unchanged."""
    args.model, args.shape = DEFAULT_MODEL, None
    args.device = resolve_device(args.device)
    _check_compile_dense(args)
    executor = "the Triton executor on the GPU" if args.device == "cuda" else "the NumPy executor on the CPU"
    scene = "the bundled synthetic event scene" if args.events == SYNTHETIC else args.events
    if args.events != SYNTHETIC:
        stream = _stream(args)
        args.default_model_size = (stream.height, stream.width)
    if not args.json:
        console.print(f"evconv demo: the bundled FireNet-like model on {scene}, "
                      f"incremental ({executor}) vs onnxruntime dense")
    recurrent = _profile_report(args)
    # the same stream and rule (a calibration's gate and t_p as the first run resolved them); per-layer
    # thresholds and probed layers name the first model's layers
    feedforward_args = argparse.Namespace(**{**vars(args), "model": FEEDFORWARD_MODEL, "layers": None,
                                             "calibration": None, "layer_threshold": None,
                                             "encoding": _aligned_encoding(recurrent["encoding"]),
                                             "plots": args.plots and str(Path(args.plots) / "feedforward")})
    if not args.json:
        _print_profile(recurrent, args.plots, console)
        console.print(f"\nthen the bundled feed-forward FireFlowNet-like model on the same scene, encoded "
                      f"{feedforward_args.encoding}:")
    feedforward = _profile_report(feedforward_args)
    if args.json:
        print(json.dumps({**recurrent, "feedforward": feedforward}))
        return 0
    _print_profile(feedforward, feedforward_args.plots, console)
    console.print(_demo_table(recurrent, feedforward))
    return 0


def _demo_table(*reports: dict) -> Table:
    gpu = any("best_dense_gpu_ms" in r["totals"] for r in reports)
    table = Table("bundled model", "encoding", "skipped FLOPs", "primary rel L2 (worst)", "evconv ms/step",
                  "onnxruntime ms/step (CPU)", *["best dense GPU ms/step"] * gpu,
                  title="what each bundled model skipped (a recurrent state that moves everywhere keeps the convs "
                  "after it dense)")
    for r in reports:
        t = r["totals"]
        captured = t.get("captured_ms_per_step")  # on a GPU: the step without stats, as a CUDA graph replays it
        speed = f"{t['ms_per_step']:.1f} ({r['executor']})" if captured is None else f"{captured:.3f} (captured graph)"
        dense = [f"{t['best_dense_gpu_ms']:.3f} ({t['best_dense_gpu_run']})" if "best_dense_gpu_ms" in t else ""]
        table.add_row(r["model"], r["encoding"], f"{t['skipped_fraction']:.1%}",
                      f"{r['error']['worst_primary_rel_l2']:.2e}", speed, f"{t['onnxruntime_ms_per_step']:.1f}",
                      *dense * gpu)
    return table


def _out_folder(out: str) -> None:
    """Make --out's folder before the run (so a bad path fails first, not after it)."""
    try:
        Path(out).resolve().parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise EvconvError(f"--out {out}: cannot make its folder {Path(out).parent} ({exc.strerror})") from None


def cmd_run(args, console) -> int:
    _out_folder(args.out)
    model, stream, session = _stream_session(args)
    states = set(session.state_map.values())
    names = [n for n in session.graph.outputs if args.states or n not in states]
    shown = [n for n in names if n not in states and image_like(session.graph.values[n].shape)]
    if args.images and not shown:
        raise EvconvError(f"--images: no output is an image (1 x 1-3 x H x W, or 1 x H x W x 1-3): "
                          f"{session.graph.outputs}")
    collected: dict[str, list] = {name: [] for name in names}
    progress, advance = _progress(args.steps)
    with progress:
        for outputs in session.run_events(stream.windows()):
            for name in names:
                collected[name].append(outputs[name])
            advance()
    arrays = {name: np.stack(values) for name, values in collected.items()}
    steps = len(session.history)
    arrays["window_end_us"] = np.array([stream.window_end_us(n) for n in range(steps)], np.int64)
    arrays["skipped_fraction"] = np.array([s.skipped_fraction for s in session.history])
    try:
        np.savez(args.out, **arrays)
    except OSError as exc:
        raise EvconvError(f"--out {args.out}: cannot write ({exc.strerror})") from None
    report = dict(model=model.source, **stream.json(), threshold=args.threshold, refresh=args.refresh, steps=steps,
                  out=args.out, arrays={n: list(a.shape) for n, a in arrays.items()}, images=[])
    if args.images:
        report["images"] = [p for n in shown for p in write_frames(n, arrays[n], Path(args.images))]
    if args.json:
        print(json.dumps(report))
        return 0
    console.print(f"{steps} steps of {model.source} written to {args.out}: "
                  + ", ".join(f"{n} {shape}" for n, shape in report["arrays"].items()))
    if args.images:
        console.print(f"{len(report['images'])} PNG frames of {', '.join(shown)} written to {args.images}")
    return 0


def cmd_calibrate(args, console) -> int:
    """Per-layer thresholds for the gate that keep the primary error within --budget on the stream; then
    the result checked on --check (another recording), if given."""
    _out_folder(args.out)
    model, stream, _ = _stream_session(args)
    given = _parse_shapes(args.shape)
    fed = stream.shapes_for(model, _declared_states(args), given)
    shapes, first = {**fed, **given}, next(iter(fed))

    def make_session(threshold, thresholds):
        return _session(args, model, shapes, threshold=threshold, thresholds=thresholds)

    def frames():
        return ({first: x} for x in stream.frames())

    progress, advance = _progress(None, "candidate runs")  # the greedy search stops when the budget is reached
    with progress:
        result = calibrate(make_session, frames, args.budget, on_candidate=advance)
    report = dict(model=model.source, **stream.json(), gate=args.gate, refresh=args.refresh, **result)
    if args.check:
        check = EventStream(args.check, stream.encoding, args.window, args.step, args.steps, stream.batch, stream.offset_ms,
                            args.fit)
        check.shapes_for(model, _declared_states(args), shapes)  # (fitted, laid out as the model takes it)
        session = make_session(result["threshold"], result["thresholds"])
        checked = stream_report(session, ({first: x} for x in check.frames()))
        report["check"] = dict(events=args.check, skipped=conv_skipped_fraction(session),
                               error=checked["worst_primary_rel_l2"])
    Path(args.out).write_text(json.dumps(report, indent=1))
    if args.json:
        print(json.dumps(report))
        return 0
    console.print(f"{model.source}, gate {args.gate}: t_p {result['threshold']} and {len(result['thresholds'])} "
                  f"per-layer thresholds skip {result['skipped']:.1%} of the conv FLOPs at {result['error']:.2e} worst "
                  f"primary relative L2 (budget {args.budget}) over {len(result['candidates'])} candidate runs; "
                  f"written to {args.out}")
    if "check" in report:
        console.print(f"on {args.check}: skipped {report['check']['skipped']:.1%}, error {report['check']['error']:.2e}")
    return 0


def cmd_compare(args, console) -> int:
    model = _supported(_load(args))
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
    for name, stats in report.get("logits", {}).items():  # a classifier: its probabilities may saturate
        table.add_row(f"{name} (logits: the final Softmax's input)", f"{stats['max_abs']:.3e}", f"{stats['rel_l2']:.3e}")
    console.print(table)
    if "steps" in report:
        incremental = [f for f, r in zip(report["skipped_fraction"], report["refreshed"]) if not r]
        console.print(f"{report['steps']} steps, t_p={report['threshold']}, refresh every {report['refresh']}"
                      f"{' (overlapped)' if report.get('refresh_overlap') else ''}: "
                      f"mean skipped FLOPs {np.mean(incremental) if incremental else 0:.1%} (incremental steps)")
    console.print(f"worst relative L2 error: {report['worst_rel_l2']:.3e}"
                  + (f" [red]> --tol {args.tol}[/]" if failed else ""))
    return 1 if failed else 0


class _Parser(argparse.ArgumentParser):
    """Bad options are one line on stderr and exit 2, like every other evconv error."""

    def error(self, message):
        self.exit(2, f"evconv: error: {self.prog}: {message} (see {self.prog} --help)\n")


def _positive(text: str) -> int:
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"'{text}' is not a positive whole number")
    return int(text)


def _count(text: str) -> int:
    if not text.isdigit():
        raise argparse.ArgumentTypeError(f"'{text}' is not a whole number >= 0")
    return int(text)


def _non_negative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number >= 0")
    return value


def _stream_options(p, steps_default, events_default=SYNTHETIC):
    p.add_argument("--events", default=events_default, metavar="FILE|synthetic",
                   help="an event file (.txt .npz .npy .h5 .aedat4 .raw) or 'synthetic' (the bundled scene)"
                        + (f"; default {events_default}" if events_default else ""))
    p.add_argument("--encoding", default=AUTO, metavar="NAME[:BINS]",
                   help="voxel[:B] (B time bins), voxel_aligned[:B] (its bins on an absolute time grid: "
                        "sparse increments), count, timestamp or frame; default auto: count for a 2-channel "
                        "input (the polarities), voxel:C for C channels, voxel:5 where they are not fixed")
    p.add_argument("--state", action="append", metavar="INPUT=OUTPUT",
                   help="a recurrent state whose names do not pair it: the graph output fed back as that graph "
                        "input each step (repeatable; default: found by name stem and shape, as h0 -> h0_out)")
    p.add_argument("--fit", action="store_true",
                   help="a model of another fixed height and width: centre the windows on its size, cropped where "
                        "the sensor is larger, zero-padded where it is smaller (default: refuse, naming both sizes)")
    p.add_argument("--window", type=float, default=50.0, metavar="MS", help="window length in ms (default 50)")
    p.add_argument("--step", type=float, default=1.0, metavar="MS", help="window step in ms (default 1)")
    p.add_argument("--steps", type=_positive, default=steps_default, metavar="N",
                   help=f"number of steps (default {steps_default or '100 with --events'}; fewer if the recording ends)")
    p.add_argument("--batch", type=_positive, default=1, metavar="B",
                   help="run B streams of the recording at once, as the batch rows of one step (default 1); the "
                        "model's batch of 1 becomes B")
    p.add_argument("--batch-offset", type=_non_negative, metavar="MS",
                   help="with --batch: how much later each stream starts than the one before (default: one window)")
    p.add_argument("--threshold", type=_non_negative, default=0.1, metavar="T",
                   help="t_p of the sparsifiers: k = t_p x RMS of the rolling average of each one's input "
                        "increments (0: exact; default 0.1)")
    p.add_argument("--refresh", type=_count, default=100, metavar="N",
                   help="dense refresh every N steps (default 100; 0: only the first step is dense)")
    p.add_argument("--refresh-overlap", choices=("auto", "on", "off"), default="auto",
                   help="a due refresh's dense pass runs beside that step's incremental one (on a GPU on a second "
                        "CUDA stream) and is loaded before the next step, whose output is then as after a "
                        "refresh (auto, the default: on where the refresh runs on a CUDA device)")
    p.add_argument("--gate", choices=("element", "tile", "budget"), default="element",
                   help="what a sparsifier emits: element (each changed value rounded to a multiple of k, an unchanged one "
                        "holding its residual; default), tile "
                        "(whole 4x4 x 32-channel tiles whose carried RMS passes k, the rest held) or budget (the "
                        "same, at most --tile-budget of the tiles per step)")
    p.add_argument("--tile-budget", type=float, default=1.0, metavar="F",
                   help="with --gate budget: the largest fraction of tiles a sparsifier emits per step (default 1)")
    p.add_argument("--state-threshold", type=_non_negative, metavar="T",
                   help="t_p of a sparsifier on each recurrent state input, with the same gate (default: none, the "
                        "fed-back state increment goes in whole)")
    p.add_argument("--calibration", metavar="CAL.json",
                   help="gate and per-layer thresholds from `evconv calibrate` (instead of --gate/--threshold)")
    p.add_argument("--layer-threshold", action="append", metavar="LAYER=T",
                   help="t_p of the sparsifier before one layer (a Conv, ConvTranspose or Gemm named as "
                        "`evconv inspect` lists it), overriding --threshold (repeatable)")


def _device_option(p):
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                   help="auto (default: cuda when a GPU is visible), cpu (the NumPy reference executor) or cuda "
                        "(the Triton executor; its refresh runs the torch dense executor)")
    p.add_argument("--precision", choices=("fp32", "tf32", "fp16"),
                   help="of the convolutions on cuda: fp32 (default; fp32's accuracy, as three TF32 products on "
                        "tensor cores), tf32 (as torch's cuDNN by default: increments and weights rounded to "
                        "TF32, the increments' rounding kept in the sparsifiers' residuals; 2.6e-3 on event_flow "
                        "FireNet at t_p 0 on an H200, faster where cuDNN's convs dominate) or fp16 (half-precision "
                        "increments, fp32 weights and sums; the increments' rounding stays in the sparsifiers' "
                        "residuals); the CPU computes in fp32")


def _profile_options(p):
    _device_option(p)
    p.add_argument("--plots", metavar="DIR", help="write heatmaps.png, skipped_per_layer.png, error.png and the report "
                        "(profile.json, profile.md) into DIR")
    p.add_argument("--layers", metavar="A,B,..", help="layers shown in the heatmaps (default: 4 evenly spaced convs)")
    p.add_argument("--compile-dense", action="store_true",
                   help="on a GPU, also time torch.compile of the dense graph among the dense runs (inductor, fp16 "
                        "channels last; compiling takes a minute): on the zoo FireFlowNet it was the fastest, 1.5x the "
                        "channels-last CUDA graph")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="evconv", description="Incremental CNN inference on event-camera streams: import an ONNX "
                     "CNN, run it on increments of an event stream, see what was skipped and how close it stays to "
                     "onnxruntime.", epilog="Start with `evconv demo`; then `evconv profile MODEL.onnx --events "
                     "RECORDING --plots DIR` on your own model and recording. `evconv COMMAND --help` for options.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    def model_command(name, help_text, model=True):
        p = sub.add_parser(name, help=help_text, description=help_text)
        if model:
            p.add_argument("model", nargs="?", default=DEFAULT_MODEL,
                           help=f"an ONNX file, or '{DEFAULT_MODEL}' (the bundled FireNet-like recurrent model; the default) "
                                f"or '{FEEDFORWARD_MODEL}' (the bundled feed-forward one)")
            p.add_argument("--shape", action="append", metavar="NAME=D1xD2x..",
                           help="concrete shape of an input with symbolic dims (repeatable)")
        p.add_argument("--json", action="store_true", help="print one JSON object on stdout instead of tables")
        return p

    model_command("inspect", "List ops, shapes, parameters and FLOPs per layer, and any unsupported op.")
    compare = model_command("compare", "Run the NumPy interpreter (dense, or incremental with --steps/--events) and "
                                       "onnxruntime on the same inputs; print errors.")
    compare.add_argument("--inputs", default="random", metavar="random|FILE.npz",
                         help="seeded random inputs (default) or an .npz with one array per input name")
    compare.add_argument("--seed", type=int, default=0, help="seed of the random inputs")
    compare.add_argument("--tol", type=float, help="exit 1 when the worst relative L2 error exceeds this")
    _stream_options(compare, None, events_default=None)
    _device_option(compare)
    profile = model_command("profile", "Run an event stream incrementally and densely; per layer: active tiles, "
                                       "skipped FLOPs, time, state bytes; the layer that loses most sparsity marked.")
    _stream_options(profile, 100)
    _profile_options(profile)
    run = model_command("run", "Run an event stream incrementally; write every step's outputs to an .npz "
                               "(and image-like outputs as PNG frames).")
    _stream_options(run, 100)
    run.add_argument("--out", required=True, metavar="OUT.npz",
                     help="one array per output (recurrent states only with --states), (steps, ...), plus "
                          "window_end_us and skipped_fraction")
    run.add_argument("--images", metavar="DIR", help="write image-like outputs as PNG frames (flow as a colour wheel)")
    run.add_argument("--states", action="store_true", help="also keep the recurrent state outputs in OUT.npz")
    _device_option(run)
    cal = model_command("calibrate", "Choose per-layer sparsifier thresholds that skip the most conv FLOPs while the "
                                     "primary outputs stay within an error budget on a stream; write them as JSON.")
    _stream_options(cal, 50)
    _device_option(cal)
    cal.add_argument("--budget", type=float, required=True, metavar="E",
                     help="the worst relative L2 error of the primary outputs allowed over the stream, e.g. 0.01")
    cal.add_argument("--out", required=True, metavar="CAL.json", help="where the thresholds go (--calibration reads it)")
    cal.add_argument("--check", metavar="FILE", help="another recording to check the calibration on")
    demo = model_command("demo", "The bundled models on the bundled synthetic scene: the recurrent one, then the "
                                 "feed-forward one (voxel encodings aligned): profile tables, error, pictures.",
                         model=False)
    _stream_options(demo, 100)
    _profile_options(demo)
    demo.set_defaults(plots="evconv-demo")
    return parser


def _shape_hint(name: str, shape, events: bool = False, model=None) -> str:
    """A --shape that can be pasted: the model's static dims, 1 for a symbolic batch (the leading dim of a
    rank 3 or more input), 128 for each other symbolic one; without a recording, --events too (it sizes the
    dims the event input names); with one, for an input no output's name pairs with, --state (a recurrent
    state takes its output's shape)."""
    example = "x".join(str(d) if isinstance(d, int) and d > 0 else "1" if i == 0 and len(shape) > 2 else "128"
                       for i, d in enumerate(shape))
    if not events:
        return f", e.g. --shape {name}={example} (or --events FILE, which sizes it from the recording)"
    unpaired = model is not None and not named_state_pairs([name], model.outputs)[name]
    return f", e.g. --shape {name}={example}" + (f" (or, if it is a recurrent state, --state {name}=OUTPUT: the "
                                                  "output fed back to it sizes it)" if unpaired else "")


def _hint(exc: EvconvError, args) -> str:
    """What to type, for errors whose fix is a CLI option."""
    if isinstance(exc, SymbolicDimsError):
        return _shape_hint(exc.name, exc.shape, getattr(args, "events", None) is not None,
                           getattr(args, "loaded_model", None))
    if isinstance(exc, ShapeInferenceError) and getattr(args, "events", None) is not None:
        return ("; a network that halves its input k times wants a height and width divisible by 2^k: --shape "
                "INPUT=NxCxHxW of such a size with --fit centres the recording's windows on it")
    return ""


COMMANDS = {"inspect": cmd_inspect, "compare": cmd_compare, "profile": cmd_profile, "run": cmd_run,
            "demo": cmd_demo, "calibrate": cmd_calibrate}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    console = Console()
    if not console.is_terminal:  # piped or captured: wide enough for the profile table
        console = Console(width=180)
    try:
        code = COMMANDS[args.command](args, console)
    except EvconvError as exc:
        print(f"evconv: error: {exc}{_hint(exc, args)}", file=sys.stderr)
        return 2
    model = getattr(args, "loaded_model", None)
    notes = [f"input '{name}' has a symbolic batch dim {dim}, bound to 1 (--shape sets it)"
             for name, dim in getattr(model, "batch_defaults", {}).items()]
    notes += [f"state input '{name}' has symbolic dims: sized {'x'.join(map(str, shape))} as the output '{output}' "
              "fed back to it (--shape sets it)" for name, (output, shape) in getattr(model, "state_sizes", {}).items()]
    for note in notes + getattr(getattr(args, "stream", None), "notes", []):
        print(f"evconv: note: {note}", file=sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main())
