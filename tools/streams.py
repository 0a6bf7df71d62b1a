"""An event stream as the CLI and the report tools feed it to a model: file or synthetic scene,
encoding, sliding window, and the input shapes it binds."""
from __future__ import annotations

from dataclasses import dataclass
from itertools import islice
from typing import Iterator

import numpy as np

from ..errors import StreamError
from ..events import (EventFileError, Events, StreamWindows, encode, iter_events, read_events,
                            synthetic_events)
from ..incremental import stream_input

SYNTHETIC = "synthetic"
AUTO = "auto"  # the encoding chosen by the model's channels (shapes_for): count for 2, voxel:C for C
FALLBACK_ENCODING = "voxel:5"  # auto's, where the channels are not fixed (and its shape before shapes_for)
CHUNK_EVENTS = 1_000_000  # events read at a time from a file
WHOLE = ((slice(None),) * 2,) * 2  # (source, destination) slices of a window placed as it is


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
    streams; a text file (no size in it) is read whole and sized by its coordinates. A batch of B stacks B
    streams of the recording, stream b starting b x offset_ms later (default: one window), as batch rows.
    With `fit`, a model of another fixed height and width gets the windows centred on its canvas: cropped
    where the sensor is larger, zero-padded where it is smaller (shapes_for sets the canvas). Encoding "auto":
    chosen by shapes_for from the channels the model's input takes (count for 2, the polarities; voxel:C for
    another C up to 16), with a note."""
    source: str
    encoding: str = "voxel:5"
    window_ms: float = 50.0
    step_ms: float = 1.0
    steps: int | None = None
    batch: int = 1
    offset_ms: float | None = None
    fit: bool = False

    def __post_init__(self):
        self.chosen_encoding = None  # the note of an auto encoding, once shapes_for chose it
        self.name, self.bins = parse_encoding(FALLBACK_ENCODING if self.encoding == AUTO else self.encoding)
        self.window_us, self.step_us = int(self.window_ms * 1000), int(self.step_ms * 1000)
        if self.batch < 1:
            raise StreamError(f"--batch {self.batch}: a number of streams, >= 1")
        self.offset_ms = self.window_ms if self.offset_ms is None else self.offset_ms
        self.offset_steps = round(self.offset_ms / self.step_ms)
        self._whole: Events | None = None
        self._sized_from_coordinates = False
        self.steps_done = 0  # windows the last pass over the recording gave
        self.canvas: tuple[int, int] | None = None  # (height, width) the windows are fitted to
        self.channels_last = False  # the model takes (N, H, W, C) windows
        self.integers: np.dtype | None = None  # the integer type of an input of counts
        self._canvas_slices, self._placed_buffers = WHOLE, None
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
        """(x(n), x↑(n)) per step (buffers the next step may overwrite), counted in steps_done; with a batch,
        the streams' windows stacked."""
        streams = [islice(self._windows(None if self.steps is None else self.steps + b * self.offset_steps),
                          b * self.offset_steps, None) for b in range(self.batch)]
        self.steps_done, self._placed_buffers = 0, None  # (a pass starts from no window before)
        for windows in zip(*streams):
            self.steps_done += 1
            yield self._placed(windows[0] if self.batch == 1 else tuple(np.concatenate(parts) for parts in zip(*windows)))

    def _placed(self, pair: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """A window pair as the model takes it: centred on its canvas (fit), its channels last (an NHWC input),
        in the input's integer type (whole counts; the increment wraps as the type's own differences do, which
        the engine's integer accumulators undo)."""
        if self.canvas is None and not self.channels_last and self.integers is None:
            return pair
        if self.integers is not None:
            info, window = np.iinfo(self.integers), pair[0]
            if window.min() < info.min or window.max() > info.max:
                raise StreamError(f"window {self.steps_done - 1} holds counts of {window.min():g} to {window.max():g}, "
                                  f"outside the input's {self.integers} ({info.min} to {info.max}): a shorter --window")
        if self._placed_buffers is None:  # x, x↑ and, for integers, the x before (x↑ is their difference)
            types = tuple(a.dtype for a in pair) if self.integers is None else (self.integers,) * 3
            self._placed_buffers = tuple(np.zeros(self.frame_shape(), t) for t in types)
        x, increment, *before = self._placed_buffers
        source, destination = self._canvas_slices
        for window, out in zip(pair[:1] if before else pair, (x, increment)):
            nchw = out.transpose(0, 3, 1, 2) if self.channels_last else out  # (a padding stays zero: the same region)
            nchw[(...,) + destination] = window[(...,) + source]
        if before:  # the count's own difference in its type, wrapping as the engine's integer accumulators do
            np.subtract(x, before[0], out=increment)
            before[0][...] = x
        return x, increment

    def _windows(self, steps: int | None) -> StreamWindows:
        chunks = [self._whole] if self._whole is not None else iter_events(self.source, CHUNK_EVENTS)
        return StreamWindows(chunks, self.name, self.window_us, self.step_us, self.bins, steps=steps)

    @property
    def notes(self) -> list[str]:
        """What a user should know about the stream (the CLI prints them): a size guessed from the events,
        windows fitted to the model's size, a recording that ended before `steps`."""
        notes = [self.chosen_encoding] if self.chosen_encoding else []
        if self.canvas:
            (h, w), (ch, cw) = (self.height, self.width), self.canvas
            how = " and ".join(f"{what} {'cropped' if have > want else 'zero-padded'} {have} -> {want}"
                               for what, have, want in (("height", h, ch), ("width", w, cw)) if have != want)
            notes.append(f"{self.source}'s {h}x{w} windows are centred on the model's {ch}x{cw} (--fit): {how}")
        if self._sized_from_coordinates:
            notes.append(f"{self.source} does not say its sensor size: sized {self.width}x{self.height} from its "
                         "largest coordinates")
        if self.steps and self.steps_done < self.steps:
            late = (f" (the last of the batch's {self.batch} streams starts "
                    f"{(self.batch - 1) * self.offset_steps * self.step_ms:g} ms in)") if self.batch > 1 else ""
            notes.append(f"{self.source} ends after {self.steps_done} step(s) of {self.window_ms:g} ms windows "
                         f"moving {self.step_ms:g} ms{late}; --steps asked for {self.steps}")
        return notes

    def frames(self) -> Iterator[np.ndarray]:
        """x(n) per step."""
        return (x for x, _ in self.windows())

    def frame_shape(self) -> tuple:
        """The shape of the windows as the model takes them (shapes_for: fitted, channels last)."""
        n, c, h, w = self._encoded_shape()
        h, w = self.canvas or (h, w)
        return (n, h, w, c) if self.channels_last else (n, c, h, w)

    def _encoded_shape(self) -> tuple:
        nothing = Events(np.zeros(0, np.int64), *(np.zeros(0, dt) for dt in (np.uint16, np.uint16, np.uint8)),
                         self.width, self.height)
        return (self.batch,) + encode(self.name, nothing, 0, self.window_us, self.bins).shape[1:]

    def window_end_us(self, step: int) -> int:
        return self.start_us + self.window_us + step * self.step_us

    def model_for(self, model):
        """The model taking this stream's batch (OnnxModel.rebatched), itself for a batch of 1."""
        return model.rebatched(self.batch) if self.batch > 1 else model

    def shapes_for(self, model, states=(), given=None) -> dict:
        """The stream feeds the model's first input that is not a recurrent state (by name, or among `states`);
        its frame shape binds the symbolic dims of every input. `given`: shapes the user set (--shape); the
        stream's input's is the size to fit to."""
        fed = stream_input([i.name for i in model.inputs if i.name not in states], model.outputs)
        spec = next(i for i in model.inputs if i.name == fed)
        dims = tuple((given or {}).get(spec.name, spec.shape))
        dims = dims if len(dims) == 4 else (None,) * 4
        if self.encoding == AUTO:
            self._choose_encoding(spec.name, dims)
        shape = self._encoded_shape()
        # an (N, H, W, C) input (tf2onnx's layout): its second dim is not the encoding's channels, and its last is
        # or its middle two are the sensor's height and width
        self.channels_last = (isinstance(dims[1], int) and dims[1] != shape[1]
                              and (dims[3] == shape[1] or tuple(dims[1:3]) == shape[2:]))
        channels, size = (dims[3], dims[1:3]) if self.channels_last else (dims[1], dims[2:])
        if isinstance(channels, int) and channels != shape[1]:
            fits = "count (2 channels: the polarities)" if channels == 2 else f"voxel:{channels}"
            raise StreamError(f"input '{spec.name}' takes {channels} channels; --encoding {self.encoding} gives "
                              f"{shape[1]}: try --encoding {fits}")
        if isinstance(dims[0], int) and dims[0] != self.batch:
            raise StreamError(f"input '{spec.name}' takes a batch of {dims[0]}; the stream gives {self.batch}: pass "
                              f"--batch {dims[0]} ({dims[0]} streams of the recording, one a batch row)")
        self.integers = spec.dtype if np.issubdtype(spec.dtype, np.integer) else None
        if self.integers is not None and self.name != "count":
            raise StreamError(f"input '{spec.name}' takes {spec.dtype} values; --encoding {self.encoding} gives "
                              "fractions: try --encoding count (whole event counts)")
        self.canvas, self._canvas_slices, self._placed_buffers = None, WHOLE, None
        if all(isinstance(d, int) for d in size) and size != shape[2:]:
            if not self.fit:
                asked = spec.name in (given or {})
                raise StreamError(f"input '{spec.name}' takes {size[0]}x{size[1]} (height x width"
                                  f"{', as --shape gives it' if asked else ''}); {self.source} is {shape[2]}x{shape[3]}: "
                                  f"pass --fit to centre its windows on {size[0]}x{size[1]} (cropped where larger, "
                                  "zero-padded where smaller)"
                                  + ("" if asked else ", or export the model with a dynamic height and width"))
            self.canvas, self._canvas_slices = size, centred(shape[2:], size)
        return {spec.name: self.frame_shape()}

    def _choose_encoding(self, name: str, dims: tuple) -> None:
        """The encoding of `auto`: by the channels of an (N, C, H, W) input, or of an (N, H, W, C) one (its C
        the only small dim), count for 2 (the polarities), voxel:C for C up to 16; else voxel:5."""
        small = lambda d: isinstance(d, int) and 1 <= d <= 16  # noqa: E731  (a channel count, not a size)
        channels = dims[1] if small(dims[1]) else dims[3] if small(dims[3]) else None
        self.encoding = FALLBACK_ENCODING if channels is None else "count" if channels == 2 else f"voxel:{channels}"
        self.name, self.bins = parse_encoding(self.encoding)
        self.chosen_encoding = (f"--encoding {self.encoding} chosen for input '{name}'"
                                + (f" ({channels} channels{': the polarities' if channels == 2 else ''})"
                                   if channels else " (its channels are not fixed)") + "; --encoding sets another")

    def placement(self) -> dict:
        """The reports' record of how the windows were placed for the model: a fit (the sensor's height and
        width, the model's) and channels last, where either was needed ({} if neither)."""
        fitted = dict(fitted_from=[self.height, self.width], fitted_to=list(self.canvas)) if self.canvas else {}
        return {**fitted, **({"channels_last": True} if self.channels_last else {})}

    def json(self) -> dict:
        return dict(events=self.source, encoding=self.encoding, window_ms=self.window_ms, step_ms=self.step_ms,
                    batch=self.batch, batch_offset_ms=self.offset_ms, **self.placement())


def centred(size: tuple[int, int], canvas: tuple[int, int]) -> tuple[tuple[slice, ...], tuple[slice, ...]]:
    """(source, destination) slices of a frame of `size` centred on a canvas: each dimension cropped where
    the frame is larger, placed in the middle where it is smaller."""
    source, destination = [], []
    for have, want in zip(size, canvas):
        start = abs(have - want) // 2
        inner = slice(start, start + min(have, want))
        source.append(inner if have > want else slice(0, have))
        destination.append(slice(0, want) if have > want else inner)
    return tuple(source), tuple(destination)
