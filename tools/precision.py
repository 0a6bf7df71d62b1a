"""What reduced precision costs a model's incremental outputs, emulated on the NumPy executor: the error each
rounding source alone leaves against the NumPy executor over a stream (issue [GPU executor]: fp32 within
1e-5 of it, fp16 within 1e-3).

    python -m evconv.tools.precision MODEL --events FILE --encoding count [--steps 60] [--threshold 0]
        [--refresh 100] --out DIR

An incremental step sums each conv's increment into accumulators, so a conv's rounding is carried forward
and adds up, step after step, until a refresh: unlike a dense run's, the error grows with the steps. The
sources, each applied to every conv of the increment step (refreshes stay exact, as the GPU executor's):
  float64 convs      each conv summed in float64 and rounded once: how far any float32 implementation of
                     the step may drift from the NumPy executor's, the floor of the fp32 target;
  Winograd convs     each 3x3 stride-1 conv by Winograd's F(4x4, 3x3) in float32 (cuDNN's fastest fp32
                     3x3 algorithms are of this family; about 13x a direct conv's rounding);
  fp16 weights       the weights rounded to fp16, as the fp16 executor's kernels and cuDNN convs take them;
  fp16 conv outputs  each conv's y↑ rounded to fp16, as a dense fp16 cuDNN conv returns it (the masked
                     kernels sum and write float32; a sparsifier's residual carries fp16 storage of its y↑);
  fp16 weights and outputs;
  TF32 convs         each conv's x↑ and weights rounded to TF32 (10 mantissa bits), as the tf32 precision's
                     cuDNN convs and tl.dot take them: x↑'s rounding is new each step and adds up;
  TF32 weights       the weights alone rounded: the same rounding every step, as a dense TF32 run's;
  TF32, y↑ rounded in the sparsifier
                     TF32 convs, with each sparsifier's y↑ rounded to TF32 and the rounding kept in its
                     residual (as fp16 storage keeps it): the convs then round the weights alone.
Writes DIR/precision.md and .json: per source, the worst relative L2 over the steps (every output, states
too, and each output), the last step's and each step's.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from ..importers import load_model
from ..incremental import IncrementalSession
from ..session import error_stats
from ..triton_kernels._common import to_tf32
from . import run_tool, write_report
from .streams import EventStream
from .tables import markdown_table

SOURCES = {"float64 convs": dict(float64=True), "Winograd convs": dict(winograd=True), "fp16 weights": dict(weights=True),
           "fp16 conv outputs": dict(outputs=True), "fp16 weights and outputs": dict(weights=True, outputs=True),
           "TF32 convs": dict(tf32_inputs=True, tf32_weights=True), "TF32 weights": dict(tf32_weights=True),
           "TF32, y↑ rounded in the sparsifier": dict(tf32_weights=True, tf32_sparsifier=True)}


def _fp16(a: np.ndarray) -> np.ndarray:
    return a.astype(np.float16).astype(np.float32)


def tf32(a: np.ndarray) -> np.ndarray:
    """float32 values rounded to the nearest TF32 one, as the tf32 precision rounds them."""
    return to_tf32(torch.tensor(a, dtype=torch.float32)).numpy()


# Winograd F(4x4, 3x3) (Lavin and Gray 2016): a 4x4 output tile is A^T [(G g G^T) * (B^T d B)] A of its 6x6
# input tile d and the 3x3 kernel g (float64 here, in x's dtype where used)
WINOGRAD_BT = np.array([[4, 0, -5, 0, 1, 0], [0, -4, -4, 1, 1, 0], [0, 4, -4, -1, 1, 0], [0, -2, -1, 2, 1, 0],
                        [0, 2, -1, -2, 1, 0], [0, 4, 0, -5, 0, 1]])
WINOGRAD_G = np.array([[1 / 4, 0, 0], [-1 / 6, -1 / 6, -1 / 6], [-1 / 6, 1 / 6, -1 / 6], [1 / 24, 1 / 12, 1 / 6],
                       [1 / 24, -1 / 12, 1 / 6], [0, 0, 1]])
WINOGRAD_AT = np.array([[1, 1, 1, 1, 1, 0], [0, 1, -1, 2, -2, 0], [0, 1, 1, 4, 4, 0], [0, 1, -1, 8, -8, 1]], float)


def winograd_conv(x: np.ndarray, w: np.ndarray, pads) -> np.ndarray:
    """A 3x3 stride-1 conv (group 1, no bias) by F(4x4, 3x3), every transform and sum in x's dtype."""
    n, _, h, wd = x.shape
    ho, wo = h + pads[0] + pads[2] - 2, wd + pads[1] + pads[3] - 2
    th, tw = -(-ho // 4), -(-wo // 4)
    padded = np.pad(x, ((0, 0), (0, 0), (pads[0], 4 * th + 2 - h - pads[0]), (pads[1], 4 * tw + 2 - wd - pads[1])))
    d = np.lib.stride_tricks.sliding_window_view(padded, (6, 6), axis=(2, 3))[:, :, ::4, ::4]
    bt, g, at = (m.astype(x.dtype) for m in (WINOGRAD_BT, WINOGRAD_G, WINOGRAD_AT))
    v = np.einsum("ij,nchwjk,lk->nchwil", bt, d, bt)
    u = np.einsum("ij,ocjk,lk->ocil", g, w.astype(x.dtype), g)
    y = np.einsum("ij,nohwjk,lk->nohwil", at, np.einsum("ocij,nchwij->nohwij", u, v), at)
    return y.transpose(0, 1, 2, 4, 3, 5).reshape(n, w.shape[0], 4 * th, 4 * tw)[:, :, :ho, :wo]


def _winograd_takes(node, w) -> bool:
    a = node.attrs
    return (node.op == "Conv" and w.shape[2:] == (3, 3) and a["group"] == 1 and tuple(a["strides"]) == (1, 1)
            and tuple(a["dilations"]) == (1, 1))


def emulate(session: IncrementalSession, float64: bool = False, winograd: bool = False, weights: bool = False,
            outputs: bool = False, tf32_inputs: bool = False, tf32_weights: bool = False,
            tf32_sparsifier: bool = False):
    """Round the convs (and sparsifiers) of the session's (NumPy) increment step as a source of SOURCES says."""
    executor = session.executor
    conv, sparsify = executor._conv, executor._sparsify

    def rounded(node, args, in_mask):
        x, w, *rest = args
        if float64:
            x, w = x.astype(np.float64), w.astype(np.float64)
        w = _fp16(w) if weights else tf32(w) if tf32_weights else w
        ys, masks, work = conv(node, [tf32(x) if tf32_inputs else x, w, *rest], in_mask)
        if winograd and _winograd_takes(node, w):
            ys = [winograd_conv(x, w, node.attrs["pads"])]  # (zero wherever the masked conv's is)
        return [_fp16(y) for y in ys] if outputs else ys, masks, work

    def rounded_in_the_sparsifier(node, x):
        (emitted,), masks, work = sparsify(node, x)
        stored = tf32(emitted)  # (never 0 where emitted is not: the mask stands)
        executor.state[("residual", node.outputs[0])] += emitted - stored
        return [stored], masks, work

    executor._conv = rounded
    if tf32_sparsifier:
        executor._sparsify = rounded_in_the_sparsifier


def precision_errors(model, events: str, encoding: str, steps: int, threshold: float, refresh: int) -> list[dict]:
    """Per source: the worst and the last step's relative L2 against the NumPy executor, over every output
    and per output, and each step's (every output)."""
    stream = EventStream(events, encoding, 50.0, 1.0, steps)
    model = stream.model_for(model)

    def session(source=None):
        s = IncrementalSession(model, stream.shapes_for(model), threshold=threshold, refresh_every=refresh)
        if source is not None:
            emulate(s, **SOURCES[source])
        return s

    spec, emulated = session(), {source: session(source) for source in SOURCES}
    errors = {source: [] for source in SOURCES}
    for x in stream.frames():
        want = spec.step({spec.inputs[0]: x})
        for source, s in emulated.items():
            got = s.step({s.inputs[0]: x})
            errors[source].append({o: error_stats(got[o], want[o])["rel_l2"] for o in want})
    rows = []
    for source, per_step in errors.items():
        worst = {o: max(e[o] for e in per_step) for o in per_step[0]}
        rows.append(dict(source=source, steps=len(per_step), worst_rel_l2=max(worst.values()),
                         last_rel_l2=max(per_step[-1].values()), worst_per_output=worst,
                         per_step=[max(e.values()) for e in per_step]))
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evconv.tools.precision", description=__doc__.splitlines()[0])
    parser.add_argument("model")
    parser.add_argument("--events", required=True)
    parser.add_argument("--encoding", default="count")
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--threshold", type=float, default=0.0)
    parser.add_argument("--refresh", type=int, default=100)
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    rows = precision_errors(load_model(args.model), args.events, args.encoding, args.steps, args.threshold,
                            args.refresh)
    title = (f"Reduced precision emulated on the NumPy executor: {Path(args.model).name} on "
             f"{Path(args.events).name}, {args.encoding}, t_p {args.threshold:g}, {rows[0]['steps']} steps, "
             f"refresh every {args.refresh}")
    outputs = list(rows[0]["worst_per_output"])
    write_report(args.out, "precision", title, markdown_table(
        ["source", "worst rel L2", "last step's"] + [f"worst {o}" for o in outputs],
        [[r["source"], f"{r['worst_rel_l2']:.2e}", f"{r['last_rel_l2']:.2e}"]
         + [f"{r['worst_per_output'][o]:.2e}" for o in outputs] for r in rows]), rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(run_tool(main))
