"""An event stream as the CLI and the report tools feed it to a model: file or synthetic scene,
encoding, sliding window, and the input shapes it binds."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np

from runtime.errors import StreamError
from runtime.events import Events, read_events, sliding_windows, synthetic_events

SYNTHETIC = "synthetic"


def parse_encoding(text: str) -> tuple[str, int | None]:
    """'voxel:5' -> ('voxel', 5); 'count' -> ('count', None)."""
    name, _, bins = text.partition(":")
    if bins and not bins.isdigit():
        raise StreamError(f"--encoding '{text}' is not NAME[:BINS]; e.g. voxel:5 or count")
    return name, int(bins) if bins else None


@dataclass
class EventStream:
    """Encoded sliding windows of an event recording (or of the bundled synthetic scene)."""
    source: str
    encoding: str = "voxel:5"
    window_ms: float = 50.0
    step_ms: float = 1.0
    steps: int | None = None

    def __post_init__(self):
        self.events: Events = synthetic_events() if self.source == SYNTHETIC else read_events(self.source)
        self.name, self.bins = parse_encoding(self.encoding)
        self.window_us, self.step_us = int(self.window_ms * 1000), int(self.step_ms * 1000)
        self.start_us = int(self.events.t[0]) if len(self.events) else 0

    def windows(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """(x(n), x↑(n)) per step (buffers the next step may overwrite)."""
        return sliding_windows(self.events, self.name, self.window_us, self.step_us, self.bins, steps=self.steps)

    def frames(self) -> Iterator[np.ndarray]:
        """x(n) per step."""
        return (x for x, _ in self.windows())

    def frame_shape(self) -> tuple:
        first, _ = next(sliding_windows(self.events, self.name, self.window_us, self.step_us, self.bins, steps=1))
        return first.shape

    def window_end_us(self, step: int) -> int:
        return self.start_us + self.window_us + step * self.step_us

    def shapes_for(self, model) -> dict:
        """The stream feeds the model's first input; its frame shape binds the symbolic dims of every input."""
        return {model.inputs[0].name: self.frame_shape()}

    def json(self) -> dict:
        return dict(events=self.source, encoding=self.encoding, window_ms=self.window_ms, step_ms=self.step_ms)
