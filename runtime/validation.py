"""Incremental vs dense: run a stream through both, per-step errors."""
from __future__ import annotations

import time
from typing import Iterable, Iterator

import numpy as np

from .incremental import IncrementalSession
from .session import error_stats, onnxruntime_session


def random_walk(shapes: dict[str, tuple], steps: int, density: float = 0.02, seed: int = 0) -> Iterable[dict]:
    """Tensors that change at a `density` fraction of their elements each step (until events feed them)."""
    rng = np.random.default_rng(seed)
    current = {n: rng.standard_normal(s).astype(np.float32) for n, s in shapes.items()}
    for _ in range(steps):
        yield {n: v.copy() for n, v in current.items()}
        for v in current.values():
            where = rng.random(v.shape) < density
            v[where] += rng.standard_normal(np.count_nonzero(where)).astype(np.float32) * 0.5


def channels_last(shape: tuple) -> bool:
    """An (N, H, W, C) map of 1-3 channels: its last dim is 1-3 and its second is not."""
    return len(shape) == 4 and shape[3] in (1, 2, 3) and shape[1] not in (1, 2, 3)


def task_error(ours: np.ndarray, reference: np.ndarray) -> dict:
    """What the error means for the task, where the output's shape says what it is: a 2-channel map is
    optical flow (mean endpoint error in pixels, and relative to the mean flow magnitude); a 1- or
    3-channel map is an image (PSNR in dB over the reference's value range). Channels first or last (an
    (N, H, W, C) map of 1-3 channels and at least 4 rows), over every batch row. Else {}."""
    if channels_last(ours.shape):
        ours, reference = np.moveaxis(ours, 3, 1), np.moveaxis(reference, 3, 1)
    if ours.ndim != 4 or ours.shape[1] not in (1, 2, 3) or min(ours.shape[2:]) < 4:
        return {}
    if ours.shape[1] == 2:
        epe = float(np.mean(np.linalg.norm(ours - reference, axis=1)))
        magnitude = float(np.mean(np.linalg.norm(reference, axis=1)))
        return dict(epe_px=epe, relative_epe=epe / magnitude if magnitude > 0 else float(epe > 0))
    mse = float(np.mean(np.square(ours.astype(np.float64) - reference)))
    peak = float(reference.max() - reference.min())
    return dict(psnr_db=10 * np.log10(peak**2 / mse) if mse > 0 and peak > 0 else float("inf"))


def validate(session: IncrementalSession, frames: Iterable[dict], on_step=None) -> list[dict]:
    """Each frame through the session and through onnxruntime dense (its own recurrence); per-step errors
    and wall times (`seconds` ours, `reference_seconds` onnxruntime's). on_step(row, frame) sees each step."""
    rows = []
    for row, frame in validation_rows(session, frames):
        rows.append(row)
        if on_step:
            on_step(row, frame)
    return rows


def validation_rows(session: IncrementalSession, frames: Iterable[dict]) -> Iterator[tuple[dict, dict]]:
    """validate's (row, frame) one step at a time, keeping nothing: for streams with no end."""
    reference = onnxruntime_session(session.model)
    names = [o.name for o in reference.get_outputs()]
    state = {s: np.zeros(session.graph.values[s].shape, np.float32) for s in session.state_map}
    for frame in frames:
        frame = session.checked(frame)  # (a float16 model's float16 frames, widened as evconv runs it)
        start = time.perf_counter()
        ours = session.step(frame)
        middle = time.perf_counter()
        theirs = dict(zip(names, reference.run(None, {**frame, **state})))
        seconds, reference_seconds = middle - start, time.perf_counter() - middle
        state = {s_in: theirs[s_out] for s_in, s_out in session.state_map.items()}
        errors = {n: error_stats(ours[n], theirs[n]) for n in ours}
        primary = session.primary_outputs
        tasks = {n: task_error(ours[n], theirs[n]) for n in primary}
        last = session.history[-1]
        yield dict(step=last.step, refreshed=last.refreshed, refresh_started=last.refresh_started,
                   skipped_fraction=last.skipped_fraction,
                   rel_l2=max(e["rel_l2"] for e in errors.values()),
                   max_abs=max(e["max_abs"] for e in errors.values()), outputs=errors,
                   primary_rel_l2=max(errors[n]["rel_l2"] for n in primary),
                   task={n: t for n, t in tasks.items() if t},
                   seconds=seconds, reference_seconds=reference_seconds), frame


def stream_report(session: IncrementalSession, frames: Iterable[dict], on_step=None) -> dict:
    """The incremental run of `evconv compare --steps/--events`: worst errors per output over the stream,
    per-step relative L2, skipped fraction and refreshes. on_step(row, frame) as in validate."""
    rows = validate(session, frames, on_step)
    outputs = {name: {key: max(r["outputs"][name][key] for r in rows) for key in ("max_abs", "rel_l2")}
               for name in rows[0]["outputs"]}
    return dict(outputs=outputs, worst_rel_l2=max(r["rel_l2"] for r in rows), steps=len(rows),
                rel_l2=[r["rel_l2"] for r in rows], skipped_fraction=[r["skipped_fraction"] for r in rows],
                refreshed=[r["refreshed"] for r in rows], refresh_started=[r["refresh_started"] for r in rows],
                refresh_overlap=session.overlap_refresh, **primary_summary(rows))


def primary_summary(rows: list[dict]) -> dict:
    """Errors of the primary outputs (not recurrent states) over a run: worst and mean relative L2, per
    step, and each task measure's worst (largest EPE, lowest PSNR) and mean."""
    out = dict(worst_primary_rel_l2=max(r["primary_rel_l2"] for r in rows),
               mean_primary_rel_l2=float(np.mean([r["primary_rel_l2"] for r in rows])),
               primary_rel_l2=[r["primary_rel_l2"] for r in rows], task={})
    for name in rows[0]["task"]:
        for key in rows[0]["task"][name]:
            values = [r["task"][name][key] for r in rows if name in r["task"]]
            finite = [v for v in values if np.isfinite(v)]
            worst = min(values) if key == "psnr_db" else max(values)
            out["task"].setdefault(name, {})[key] = dict(worst=worst, mean=float(np.mean(finite)) if finite else worst)
    return out
