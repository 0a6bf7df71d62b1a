"""An event stream as the CLI and the report tools feed it to a model: file or synthetic scene,
encoding, sliding window, and the input shapes it binds."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np

from ..errors import StreamError
from ..events import (EventFileError, Events, StreamWindows, encode, iter_events, read_events,
                            synthetic_events)

SYNTHETIC = "synthetic"
CHUNK_EVENTS = 1_000_000  # events read at a time from a file


def parse_encoding(text: str) -> tuple[str, int | None]:
    """'voxel:5' -> ('voxel', 5); 'count' -> ('count', None)."""
    name, _, bins = text.partition(":")
    if bins and not bins.isdigit():
        raise StreamError(f"--encoding '{text}' is not NAME[:BINS]; e.g. voxel:5 or count")
    if bins and int(bins) < 1:
        raise StreamError(f"--encoding '{text}': a voxel grid needs at least 1 time bin; e.g. voxel:5")
    return name, int(bins) if bins else None


@dataclass
class EventStream:
    """Encoded sliding windows of an event recording (or of the bundled synthetic scene). A file whose
    sensor size is known is read in chunks as the windows advance, so a recording longer than memory
    streams; a text file (no size in it) is read whole and sized by its coordinates."""
    source: str
    encoding: str = "voxel:5"
    window_ms: float = 50.0
    step_ms: float = 1.0
    steps: int | None = None

    def __post_init__(self):
        self.name, self.bins = parse_encoding(self.encoding)
        self.window_us, self.step_us = int(self.window_ms * 1000), int(self.step_ms * 1000)
        self._whole: Events | None = None
        self._sized_from_coordinates = False
        self.steps_done = 0  # windows the last pass over the recording gave
        if self.source == SYNTHETIC:
            self._whole = synthetic_events()
        else:
            try:
                first = next(iter_events(self.source, CHUNK_EVENTS), None)
            except EventFileError as exc:
                if "sensor size" not in str(exc):
                    raise
                self._whole = read_events(self.source)
                self._sized_from_coordinates = True
            else:
                self.width, self.height = (first.width, first.height) if first is not None else (1, 1)
                self.start_us = int(first.t[0]) if first is not None and len(first) else 0
        if self._whole is not None:
            self.width, self.height = self._whole.width, self._whole.height
            self.start_us = int(self._whole.t[0]) if len(self._whole) else 0

    def windows(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """(x(n), x↑(n)) per step (buffers the next step may overwrite), counted in steps_done."""
        chunks = [self._whole] if self._whole is not None else iter_events(self.source, CHUNK_EVENTS)
        self.steps_done = 0
        for window in StreamWindows(chunks, self.name, self.window_us, self.step_us, self.bins, steps=self.steps):
            self.steps_done += 1
            yield window

    @property
    def notes(self) -> list[str]:
        """What a user should know about the stream (the CLI prints them): a size guessed from the events,
        a recording that ended before `steps`."""
        notes = []
        if self._sized_from_coordinates:
            notes.append(f"{self.source} does not say its sensor size: sized {self.width}x{self.height} from its "
                         "largest coordinates")
        if self.steps and self.steps_done < self.steps:
            notes.append(f"{self.source} ends after {self.steps_done} step(s) of {self.window_ms:g} ms windows "
                         f"moving {self.step_ms:g} ms; --steps asked for {self.steps}")
        return notes

    def frames(self) -> Iterator[np.ndarray]:
        """x(n) per step."""
        return (x for x, _ in self.windows())

    def frame_shape(self) -> tuple:
        nothing = Events(np.zeros(0, np.int64), *(np.zeros(0, dt) for dt in (np.uint16, np.uint16, np.uint8)),
                         self.width, self.height)
        return encode(self.name, nothing, 0, self.window_us, self.bins).shape

    def window_end_us(self, step: int) -> int:
        return self.start_us + self.window_us + step * self.step_us

    def shapes_for(self, model) -> dict:
        """The stream feeds the model's first input; its frame shape binds the symbolic dims of every input."""
        spec, shape = model.inputs[0], self.frame_shape()
        channels = spec.shape[1] if len(spec.shape) == 4 else None
        if isinstance(channels, int) and channels != shape[1]:
            fits = "count (2 channels: the polarities)" if channels == 2 else f"voxel:{channels}"
            raise StreamError(f"input '{spec.name}' takes {channels} channels; --encoding {self.encoding} gives "
                              f"{shape[1]}: try --encoding {fits}")
        return {spec.name: shape}

    def json(self) -> dict:
        return dict(events=self.source, encoding=self.encoding, window_ms=self.window_ms, step_ms=self.step_ms)
