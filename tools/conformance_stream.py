"""t_p = 0 over long random walks: every model of the conformance set, incremental vs onnxruntime dense.

    python -m tools.conformance_stream [--steps 200] [--refresh 100] [--out results/conformance_stream.md] [MODEL.onnx ...]

Models default to onnx's light models (the conformance set of tests/test_conformance.py) with
seeded He-scaled random weights, compared on their logits (the final Softmax left out: see
evconv.session.logits_model); the input is a random walk changing 2% of its elements a step.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import copy

import numpy as np
import onnx
from onnx import helper, numpy_helper

import evconv as ev
from ..incremental import IncrementalSession
from ..session import logits_model
from ..validation import random_walk, validate
from . import run_tool

LIGHT = Path(onnx.__file__).parent / "backend" / "test" / "data" / "light"


def randomize_constant_of_shape_weights(proto: onnx.ModelProto, seed=0) -> onnx.ModelProto:
    """Replace the light models' ConstantOfShape(0.02) weights by seeded random ones of the same shapes.

    Weights into Conv/Gemm get He scaling so activations stay finite; BatchNorm
    scales and variances lie in [0.5, 1.5]; every other vector in [-0.1, 0.1].
    """
    model = copy.deepcopy(proto)
    rng = np.random.default_rng(seed)
    inits = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    uses = {}
    for node in model.graph.node:
        for index, name in enumerate(node.input):
            uses.setdefault(name, []).append((node, index))
    for node in model.graph.node:
        if node.op_type != "ConstantOfShape" or node.input[0] not in inits:
            continue
        shape = tuple(int(d) for d in inits[node.input[0]])
        users = uses.get(node.output[0], [])
        if any(u.op_type in ("Conv", "Gemm") and i == 1 for u, i in users):
            gemm = next((u for u, i in users if u.op_type == "Gemm"), None)
            trans_b = gemm is not None and any(a.name == "transB" and a.i for a in gemm.attribute)
            fan_in = int(np.prod(shape[1:])) if gemm is None or trans_b else shape[0]
            value = rng.standard_normal(shape) * np.sqrt(2.0 / fan_in)
        elif any(u.op_type == "BatchNormalization" and i in (1, 4) for u, i in users):
            value = rng.uniform(0.5, 1.5, shape)
        else:
            value = rng.uniform(-0.1, 0.1, shape)
        tensor = numpy_helper.from_array(value.astype(np.float32))
        node.op_type = "Constant"
        del node.input[:]
        del node.attribute[:]
        node.attribute.append(helper.make_attribute("value", tensor))
    return model


def light_models() -> list[Path]:
    return sorted(LIGHT.glob("*.onnx"))


def stream_model(proto: onnx.ModelProto, steps: int, refresh_every: int = 100, seed: int = 2) -> dict:
    """Incremental (t_p = 0, dense refresh every N steps) vs onnxruntime over a random walk: errors and time."""
    model = ev.load_model(proto)
    session = IncrementalSession(model, threshold=0.0, refresh_every=refresh_every)
    start = time.perf_counter()
    rows = validate(session, random_walk({s.name: s.shape for s in model.inputs}, steps, seed=seed))
    return dict(steps=len(rows), worst_rel_l2=max(r["rel_l2"] for r in rows), last_rel_l2=rows[-1]["rel_l2"],
                seconds_per_step=(time.perf_counter() - start) / len(rows))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("models", nargs="*", type=Path)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--refresh", type=int, default=100, help="dense refresh every N steps (0: only the first)")
    parser.add_argument("--out", type=Path, default=Path("results/conformance_stream.md"))
    args = parser.parse_args(argv)
    lines = [f"# t_p = 0, {args.steps} random-walk steps, refresh every {args.refresh or 'never'}: incremental (NumPy) "
             "vs onnxruntime dense, on the logits", "",
             "| model | steps | worst relative L2 | last | s/step (this machine) |", "| --- | --- | --- | --- | --- |"]
    for path in args.models or light_models():
        proto = logits_model(randomize_constant_of_shape_weights(onnx.load(str(path)), seed=1))
        result = stream_model(proto, args.steps, args.refresh)
        lines.append(f"| {path.name} | {result['steps']} | {result['worst_rel_l2']:.2e} | {result['last_rel_l2']:.2e} "
                     f"| {result['seconds_per_step']:.2f} |")
        print(lines[-1], flush=True)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    raise SystemExit(run_tool(main))
