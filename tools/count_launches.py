"""The kernels one fast step launches (no layer stats: what the captured CUDA graph replays), fused and
unfused, counted in Triton's interpreter on a CPU: each Triton launcher's calls (a masked conv is two
kernels: its mask and its product) and each torch op that computes (not views nor allocations).

    python -m evconv.tools.count_launches [MODEL.onnx] [--size 16] [--threshold 0.1] [--by-node] [--json]

Without a model, the bundled recurrent default. Symbolic input dims take --size; every conv runs masked
(a card would time each against cuDNN when it captures the step); the input increments are random with 5%
of the elements non-zero. A step on a card launches these and nothing else, so the count bounds a captured
step from below at ~4.6 us a kernel (H100 and H200, results/bench_gpu/NOTES.md). --by-node: the fused
step's launches by the graph node that made them ("(step)": between nodes, the input increments, the
accumulator updates and the output sums).
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import warnings
from collections import Counter

# the kernels run in the interpreter; set before triton is first imported
os.environ.setdefault("TRITON_INTERPRET", "1")

import numpy as np  # noqa: E402

from . import run_tool  # noqa: E402

LAUNCHERS = {"conv_gate": 1, "conv_unary": 1, "masked_conv": 2, "sparsify": 1, "binary_increment": 1,
             "unary_increment": 1, "tile_mask": 1, "product_sum_increment": 1, "concat": 1, "input_increment": 1}
METADATA_OPS = {"view", "_unsafe_view", "reshape", "empty", "empty_like", "empty_strided", "new_empty", "as_strided",
                "slice", "select", "expand", "alias", "detach", "lift_fresh", "unsqueeze", "squeeze", "permute",
                "transpose", "t", "unbind", "split", "split_with_sizes", "_local_scalar_dense",
                "set_", "copy_"}  # (by name: index_select computes; copy_ and set_ are the interpreter's own transfers)


def count_by_node(model, size: int = 16, threshold: float = 0.1, fuse: bool = True, seed: int = 0,
                  dense: bool = False) -> Counter:
    """{(node, kernel or torch op): launches} of one fast step after a first one, on the Triton executor: the
    node whose turn it was ("(step)" between nodes); `dense`: every conv dense (cuDNN, a torch conv here),
    as the card's measured choice runs them at full activity."""
    import torch
    from torch.utils._python_dispatch import TorchDispatchMode

    from ..executors import triton_incremental
    from ..executors.numpy_incremental import NumpyIncrementalExecutor
    from ..incremental import IncrementalSession
    from ..triton_kernels import interpreter
    from ..triton_kernels._common import set_within

    interpreter.speed_up()  # (what the tests run with)

    shapes = {s.name: tuple(d if isinstance(d, int) else size for d in s.shape) for s in model.inputs}
    session = IncrementalSession(model, shapes, threshold=threshold, executor="triton", layer_stats=False)
    executor = session.executor
    executor.dense_from, executor.fuse_layers = None, fuse
    if dense:
        executor.dense_convs = {n.name for n in executor.graph.nodes if n.op in ("Conv", "ConvTranspose")}
    rng = np.random.default_rng(seed)
    graph = executor.graph
    increments = {name: torch.as_tensor((rng.standard_normal(shape) * (rng.random(shape) < 0.05)).astype(np.float32))
                  for name in graph.inputs if name not in executor.state_map for shape in [graph.values[name].shape]}
    NumpyIncrementalExecutor.step(executor, increments)  # (the first step: the state moves off zero)
    counts, turn = Counter(), ["(step)"]
    node_increment = executor._node_increment

    def at_node(node, *args):
        turn.append(node.name)
        try:
            return node_increment(node, *args)
        finally:
            turn.pop()

    class TorchOps(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            name = func.overloadpacket.__name__
            if name not in METADATA_OPS and not launching:
                counts[turn[-1], f"torch {name}"] += 1
            return func(*args, **(kwargs or {}))

    launching = []  # inside a launcher: its torch ops are the interpreter's, not the step's
    with contextlib.ExitStack() as stack:
        for name, kernels in LAUNCHERS.items():
            real = getattr(triton_incremental, name)

            def counted(*args, _name=name, _kernels=kernels, _real=real, **kwargs):
                counts[turn[-1], _name] += _kernels
                launching.append(_name)
                try:
                    return _real(*args, **kwargs)
                finally:
                    launching.pop()
            stack.enter_context(set_within(triton_incremental, name, counted))
        stack.enter_context(set_within(executor, "_node_increment", at_node))
        with TorchOps():
            NumpyIncrementalExecutor.step(executor, increments)
    return counts


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", nargs="?", help="an ONNX model (default: the bundled recurrent model)")
    parser.add_argument("--size", type=int, default=16, help="height and width of symbolic input dims (16)")
    parser.add_argument("--threshold", type=float, default=0.1, help="t_p of every sparsifier (0.1)")
    parser.add_argument("--by-node", action="store_true", help="also the fused step's launches by node")
    parser.add_argument("--dense", action="store_true", help="every conv dense (the card's way at full activity)")
    parser.add_argument("--json", action="store_true", help="the counts as JSON")
    args = parser.parse_args(argv)
    # the interpreter's false alarm on the edge-bit shifts (pyproject.toml says why)
    warnings.filterwarnings("ignore", message=r"Value[\s\S]*exceeds the maximum bitwidth")
    warnings.filterwarnings("ignore", message="overflow encountered in exp")  # (a sigmoid's far tail, exact)
    from .. import load_model
    from .default_model import build_default_model

    model = load_model(args.model) if args.model else load_model(
        build_default_model(height=args.size, width=args.size), name="default")
    by_node = {way: count_by_node(model, args.size, args.threshold, fuse=way == "fused", dense=args.dense)
               for way in ("fused", "unfused")}
    ways = {way: Counter() for way in by_node}
    for way, counts in by_node.items():
        for (_, kernel), launches in counts.items():
            ways[way][kernel] += launches
    nodes = {}  # node: {kernel: launches}, in the order the step ran them
    for (node, kernel), launches in by_node["fused"].items():
        nodes.setdefault(node, {})[kernel] = launches
    if args.json:
        result = {way: {"total": sum(c.values()), "kernels": dict(c)} for way, c in ways.items()}
        print(json.dumps({**result, **({"nodes": nodes} if args.by_node else {})}, indent=1))
        return 0
    names = sorted(set(ways["fused"]) | set(ways["unfused"]))
    print("| kernel | fused | unfused |\n| --- | --- | --- |")
    for name in names:
        print(f"| {name} | {ways['fused'][name]} | {ways['unfused'][name]} |")
    print(f"| **a step** | **{sum(ways['fused'].values())}** | **{sum(ways['unfused'].values())}** |")
    if args.by_node:
        print("\n| node (fused step) | launches |\n| --- | --- |")
        for node, kernels in nodes.items():
            print(f"| {node} | {', '.join(f'{k} {n}' for k, n in kernels.items())} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_tool(main))
