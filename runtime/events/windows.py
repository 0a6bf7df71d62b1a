"""Sliding windows over an event stream: x(n) and its increment x↑(n) = x(n) - x(n-1).

For additive encodings (count, frame) the increment is built from the events
that enter and leave the window, never by re-encoding the window. A voxel
grid's bins are relative to the window start, so sliding it moves every
event's weights: its increment is the difference of two encodings (dense).
The timestamp image is not additive either.
"""
from __future__ import annotations

from typing import Iterator

import numpy as np

from ..errors import StreamError
from .encodings import ADDITIVE, ENCODINGS, encode
from .stream import Events


def sliding_windows(events: Events, encoding: str = "count", window_us: int = 50_000, step_us: int = 1_000,
                    bins: int | None = None, start_us: int | None = None, steps: int | None = None
                    ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Yield (x(n), x↑(n)) for windows [t0 + n*step, t0 + n*step + window); x↑(0) is x(0).

    For additive encodings both arrays are buffers updated in place each step
    (the work per step is proportional to the events that enter and leave):
    copy them to keep them past the next iteration.
    """
    if encoding not in ENCODINGS:
        raise StreamError(f"unknown encoding '{encoding}'; known: {', '.join(ENCODINGS)}")
    if window_us <= 0 or step_us <= 0:
        raise StreamError(f"window ({window_us} us) and step ({step_us} us) must be positive")
    t0 = int(events.t[0]) if start_us is None and len(events) else int(start_us or 0)
    last = int(events.t[-1]) if len(events) else t0
    total = max((last - t0 - window_us) // step_us + 1, 1)
    total = total if steps is None else min(steps, total)
    current = encode(encoding, events.window(t0, t0 + window_us), t0, t0 + window_us, bins)
    if encoding not in ADDITIVE:
        yield current, current.copy()
        for n in range(1, total):
            lo, hi = t0 + n * step_us, t0 + n * step_us + window_us
            new = encode(encoding, events.window(lo, hi), lo, hi, bins)
            yield new, new - current
            current = new
        return
    contributions = ADDITIVE[encoding][1]
    increment = current.copy()
    yield current, increment
    flat_current, flat_increment = current.reshape(-1), increment.reshape(-1)
    flat_increment[...] = 0
    touched = np.zeros(0, np.int64)
    for n in range(1, total):
        lo, hi = t0 + n * step_us, t0 + n * step_us + window_us
        entering, enter_weight = contributions(events.window(hi - step_us, hi))
        leaving, leave_weight = contributions(events.window(lo - step_us, lo))
        flat_increment[touched] = 0
        touched = np.concatenate([entering, leaving])
        np.add.at(flat_increment, touched, np.concatenate([enter_weight, -leave_weight]))
        flat_current[touched] += flat_increment[touched]  # a repeated index writes the same sum again
        yield current, increment
