"""How much a recurrent model's state moves per step (issue [sparsity] item 4): the bound on what any gate
on the state path can skip. Runs the model densely (onnxruntime, its own recurrence) on real streams and,
per state and per step, counts the (channel block, tile) units whose increment RMS exceeds a fraction a
of the state's RMS.

    python -m evconv.tools.state_motion MODEL --events FILE [FILE...] --encoding count --steps 300
        [--fractions 0.001,0.003,0.01,0.03] --out DIR

A unit whose state moves by less than a x RMS(state) is what a gate with an error of about a could hold;
one that moves more must be computed (or the error grows past a). So the share of units over a is a floor
on the state-path work at an error near a, whatever gate or threshold is chosen. The first --skip steps
(default 100) are left out: the state starts from zeros. Writes DIR/state_motion.md and .json.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ..errors import GraphError, StreamError
from ..importers import load_model
from ..incremental import find_state_pairs
from ..session import onnxruntime_session
from ..tiles import TileSpec, tile_rms
from . import run_tool, write_report
from .streams import EventStream
from .tables import markdown_table


def state_motion(model, events: str, encoding: str, steps: int, fractions: list[float], skip: int,
                 tile: TileSpec = TileSpec()) -> list[dict]:
    """Per state: the mean (over steps after `skip`) share of units moving more than a x RMS(state), per a,
    and the mean RMS(increment) / RMS(state)."""
    stream = EventStream(events, encoding, 50.0, 1.0, steps)
    graph = model.bind(model.input_shapes(stream.shapes_for(model)))
    pairs = find_state_pairs(graph)
    if not pairs:
        raise GraphError(f"{model.source} has no recurrent state (no input/output pair of one shape and stem)")
    reference = onnxruntime_session(model)
    state = {s: np.zeros(graph.values[s].shape, np.float32) for s in pairs}
    moved = {s: [] for s in pairs}
    relative = {s: [] for s in pairs}
    for n, x in enumerate(stream.frames()):
        outputs = dict(zip(graph.outputs, reference.run(graph.outputs, {graph.inputs[0]: x, **state})))
        new = {s: outputs[o] for s, o in pairs.items()}
        if n >= skip:
            for s in pairs:
                scale = float(np.sqrt(np.mean(np.square(state[s], dtype=np.float64))))
                norms = tile_rms(new[s] - state[s], tile)
                moved[s].append([float(np.mean(norms > a * scale)) for a in fractions])
                relative[s].append(float(np.sqrt(np.mean(np.square(new[s] - state[s], dtype=np.float64)))) / scale)
        state = new
    if not relative[next(iter(pairs))]:
        raise StreamError(f"{events}: only {stream.steps_done} steps, none after --skip {skip}")
    return [dict(events=Path(events).name, state=s, steps=len(relative[s]),
                 moved={str(a): float(v) for a, v in zip(fractions, np.mean(moved[s], axis=0))},
                 increment_rms_over_state_rms=float(np.mean(relative[s]))) for s in pairs]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evconv.tools.state_motion", description=__doc__.splitlines()[0])
    parser.add_argument("model")
    parser.add_argument("--events", nargs="+", required=True)
    parser.add_argument("--encoding", default="count")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--skip", type=int, default=100, help="first steps left out (the state warms up)")
    parser.add_argument("--fractions", default="0.001,0.003,0.01,0.03")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    model = load_model(args.model)
    fractions = [float(a) for a in args.fractions.split(",")]
    rows = [r for events in args.events
            for r in state_motion(model, events, args.encoding, args.steps, fractions, args.skip)]
    title = (f"State motion per 1 ms step: {Path(args.model).name}, {args.encoding}, 50 ms window, steps "
             f"{args.skip}-{args.steps}, 4x4 x 32-channel units")
    write_report(args.out, "state_motion", title, markdown_table(
        ["recording", "state", "steps", "RMS(increment) / RMS(state)"]
        + [f"units moving > {a:g} x RMS(state)" for a in fractions],
        [[r["events"], r["state"], r["steps"], f"{r['increment_rms_over_state_rms']:.2%}"]
         + [f"{r['moved'][str(a)]:.1%}" for a in fractions] for r in rows]), rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(run_tool(main))
