"""Per-layer sparsifier thresholds chosen against an error budget on a calibration stream ([sparsity]
item 3).

Greedy and measured, not modelled: first the common t_p of a ladder that skips the most while the worst
relative L2 of the primary outputs (not the recurrent states) stays within the budget (the ladder climbs
until a run breaks it); then, sparsifier by sparsifier (the convs with the most dense FLOPs first), each
threshold is raised up the ladder while the budget still holds, and kept where it skips more, by at least
MIN_GAIN of the conv FLOPs. A higher threshold need not skip more (a held residual can land later in a tile
that was empty), so a smaller gain keeps the lower threshold and its smaller error; t_p = 0 is always a
candidate. Every candidate is one run of the calibration frames against onnxruntime, so the cost
is (ladder steps x sparsifiers) runs at most; the result is a JSON-able dict that sessions apply with
`calibration=`.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable, Iterable

from .errors import EvconvError
from .incremental import IncrementalSession
from .rules import SPARSIFIED_OPS
from .validation import primary_summary, validate

LADDER = (0.0, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0)
MIN_GAIN = 0.001  # a tenth of a point of the conv FLOPs: less is not worth a threshold's error


def conv_skipped_fraction(session: IncrementalSession) -> float:
    """1 - executed / dense FLOPs of the conv-like layers (Conv, ConvTranspose, Gemm), incremental steps only."""
    dense = executed = 0
    for step in session.history:
        if not step.refreshed:
            for layer in step.layers:
                if layer.op in SPARSIFIED_OPS:
                    dense += layer.dense_flops
                    executed += layer.executed_flops
    return 1 - executed / dense if dense else 0.0


def evaluate(make_session: Callable[..., IncrementalSession], frames: Callable[[], Iterable[dict]], threshold: float,
             thresholds: dict[str, float]) -> dict:
    session = make_session(threshold=threshold, thresholds=thresholds)
    rows = validate(session, frames())
    return dict(skipped=conv_skipped_fraction(session), error=primary_summary(rows)["worst_primary_rel_l2"])


def calibrate(make_session: Callable[..., IncrementalSession], frames: Callable[[], Iterable[dict]], budget: float,
              ladder=LADDER, on_candidate=None, min_gain: float = MIN_GAIN) -> dict:
    """make_session(threshold=, thresholds=) builds a session; frames() yields the calibration feeds afresh.
    Returns {threshold, thresholds: {layer: t_p}, budget, skipped, error, candidates}."""
    if budget <= 0:
        raise EvconvError(f"error budget {budget}: a relative L2 error, greater than 0")
    candidates = []

    def trial(threshold, thresholds):
        result = evaluate(make_session, frames, threshold, thresholds)
        candidates.append(dict(threshold=threshold, thresholds=dict(thresholds), **result))
        if on_candidate:
            on_candidate(candidates[-1])
        return result

    best = dict(threshold=0.0, thresholds={}, **trial(0.0, {}))
    for t in ladder[1:]:  # the common threshold
        result = trial(t, {})
        if result["error"] > budget:
            break
        if result["skipped"] >= best["skipped"] + min_gain:
            best = dict(threshold=t, thresholds={}, **result)
    probe = make_session(threshold=best["threshold"], thresholds={})
    sparsified = set(probe.sparsifiers)  # (each names its output value)
    layers = sorted((n for n in probe.graph.nodes if n.op in SPARSIFIED_OPS and n.inputs[0] in sparsified),
                    key=lambda n: -probe.executor.dense_flops[n.name])
    for node in layers:  # then each layer up the ladder while the budget holds
        for t in [t for t in ladder if t > best["thresholds"].get(node.name, best["threshold"])]:
            thresholds = {**best["thresholds"], node.name: t}
            result = trial(best["threshold"], thresholds)
            if result["error"] > budget:
                break
            if result["skipped"] >= best["skipped"] + min_gain:
                best = dict(threshold=best["threshold"], thresholds=thresholds, **result)
    return dict(best, budget=budget, candidates=candidates)


def load_calibration(path) -> dict:
    """{gate, threshold, thresholds} from a file `evconv calibrate` wrote."""
    try:
        data = json.loads(Path(path).read_text())
        return dict(gate=data["gate"], threshold=float(data["threshold"]),
                    thresholds={str(k): float(v) for k, v in data["thresholds"].items()})
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise EvconvError(f"calibration {path}: not a calibration file evconv wrote ({exc})") from None
