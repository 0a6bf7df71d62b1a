"""Event input: readers against the fixtures' decoded references, encodings, windows, bad input."""
from __future__ import annotations

import numpy as np
import pytest

from evconv.errors import StreamError
from evconv.events import EventFileError, Events, encode, iter_events, read_events, sliding_windows, synthetic_events
from evconv.events.windows import StreamWindows
from evconv.events.readers import validate

from .helpers import FIXTURES, need_fixtures

PAIRS = [("ecd_slider_depth/events_chunk.txt", "ecd_slider_depth/events_chunk.npz"),
         ("dvxplorer_aedat4/sample.aedat4", "dvxplorer_aedat4/sample_aedat4_events.npz"),
         ("prophesee_gen4_evt3/evt3_sample.raw", "prophesee_gen4_evt3/evt3_sample.npy")]


@pytest.mark.parametrize("original,reference", PAIRS)
def test_decoded_events_equal_references(original, reference):
    need_fixtures()
    ours, ref = read_events(FIXTURES / "events" / original), read_events(FIXTURES / "events" / reference)
    for field in "txyp":
        np.testing.assert_array_equal(getattr(ours, field), getattr(ref, field))
    assert (ours.width, ours.height) == (ref.width, ref.height)


@pytest.mark.parametrize("name", ["cup-drop-400.h5", "cup-drop-1k.h5", "cup-drop-5k.h5"])
def test_hdf5_reads_with_sensor_resolution(name):
    need_fixtures()
    ev = read_events(FIXTURES / "events/evk4_h5" / name)
    assert len(ev) == int(name.split("-")[-1].replace("k", "000").replace(".h5", ""))
    assert (ev.width, ev.height) == (48, 24) and ev.t[-1] <= 16_000 and np.all(np.diff(ev.t) >= 0)


def test_every_dvs128_fixture_reads():
    need_fixtures()
    for path in sorted((FIXTURES / "events/dvs128_lifetime").glob("*.npz")):
        ev = read_events(path)
        assert (ev.width, ev.height) == (128, 128) and len(ev) > 100_000


@pytest.mark.parametrize("stream", ["stripes", "garfield", "flip", "building"])
@pytest.mark.parametrize("encoding", ["count", "frame"])
def test_enter_leave_increments_equal_full_encodings(stream, encoding):
    """Every step of the DVS128 streams: x(n-1) + increment == encoding of window n, exactly."""
    need_fixtures()
    ev = read_events(FIXTURES / f"events/dvs128_lifetime/{stream}.npz")
    t0, previous, steps = int(ev.t[0]), None, 0
    for n, (x, inc) in enumerate(sliding_windows(ev, encoding)):
        lo = t0 + n * 1000
        np.testing.assert_array_equal(x, encode(encoding, ev.window(lo, lo + 50_000), lo, lo + 50_000))
        if previous is not None:
            np.testing.assert_array_equal(previous + inc, x)
        previous, steps = x.copy(), steps + 1
    assert steps >= 650


def test_aligned_voxel_grid_is_built_from_entering_and_leaving_events(monkeypatch):
    """voxel_aligned: each step equals the window's own encoding; between the grid's points (every
    window / (B - 1)) the increment comes from the events entering and leaving (x(n-1) + x↑(n) == x(n)
    exactly), and only at a grid point is the window re-encoded."""
    from evconv.events import windows

    encoded = []
    monkeypatch.setattr(windows, "encode", lambda *a, **k: encoded.append(a[2]) or encode(*a, **k))
    ev = synthetic_events(duration_us=150_000, seed=3)
    t0, previous, steps = int(ev.t[0]), None, 0
    for n, (x, inc) in enumerate(sliding_windows(ev, "voxel_aligned", 20_000, 1_000, 5)):
        lo = t0 + n * 1000
        np.testing.assert_allclose(x, encode("voxel_aligned", ev.window(lo, lo + 20_000), lo, lo + 20_000, 5),
                                   rtol=0, atol=1e-5 * np.abs(x).max())
        if previous is not None and lo not in encoded:
            np.testing.assert_array_equal(previous + inc, x)
        assert np.abs(inc).max() > 0 and np.count_nonzero(inc) < 0.5 * inc.size or lo in encoded
        previous, steps = x.copy(), steps + 1
    grid_points = {lo for lo in range(t0 + 1000, t0 + steps * 1000, 1000) if (lo + 20_000) // 5000 != (lo + 19_000) // 5000}
    assert steps > 100 and set(encoded[1:]) == grid_points  # 20 ms / 4: a grid point every 5 ms


def chunks_of(ev, sizes):
    edges = np.cumsum([0] + list(sizes))
    return [ev.take(slice(a, b)) for a, b in zip(edges[:-1], edges[1:])]


@pytest.mark.parametrize("encoding,bins", [("count", None), ("frame", None), ("voxel", 3), ("voxel_aligned", 5),
                                           ("timestamp", None)])
def test_streaming_chunks_equal_the_in_memory_windows_with_bounded_memory(encoding, bins):
    """Chunks of random sizes (some empty) give the same x(n) and x↑(n) at every step as the whole recording,
    holding no more than one window (plus a step) and one chunk of events."""
    ev = synthetic_events(duration_us=150_000, seed=5)
    rng = np.random.default_rng(1)
    sizes = rng.integers(0, 3000, 400)
    sizes = sizes[np.cumsum(sizes) < len(ev)].tolist()
    sizes.append(len(ev) - sum(sizes))
    stream = StreamWindows(chunks_of(ev, sizes), encoding, 20_000, 1_000, bins)
    whole = [(x.copy(), inc.copy()) for x, inc in sliding_windows(ev, encoding, 20_000, 1_000, bins)]
    streamed = [(x.copy(), inc.copy()) for x, inc in stream]
    assert len(streamed) == len(whole) > 100
    for (x, inc), (x_ref, inc_ref) in zip(streamed, whole):
        np.testing.assert_array_equal(x, x_ref)
        np.testing.assert_array_equal(inc, inc_ref)
    window_events = max(len(ev.window(t, t + 21_000)) for t in range(int(ev.t[0]), int(ev.t[-1]), 1000))
    assert stream.peak_buffered <= window_events + max(sizes) + 1, (stream.peak_buffered, window_events)


def test_streaming_rejects_chunks_out_of_time_order():
    ev = synthetic_events(duration_us=80_000, seed=5)
    half = len(ev) // 2
    with pytest.raises(StreamError, match="out of time order"):
        list(StreamWindows([ev.take(slice(half, None)), ev.take(slice(0, half))], "count"))
    with pytest.raises(StreamError, match="no chunk"):
        list(StreamWindows([], "count"))


CHUNKED = ["ecd_slider_depth/events_chunk.txt", "dvxplorer_aedat4/sample.aedat4", "prophesee_gen4_evt3/evt3_sample.raw",
           "evk4_h5/cup-drop-5k.h5", "dvs128_lifetime/garfield.npz", "prophesee_gen4_evt3/evt3_sample.npy"]


@pytest.mark.parametrize("name", CHUNKED)
def test_chunked_reading_equals_whole_reading(name):
    """iter_events: validated chunks of about chunk_events that join into exactly what read_events gives,
    and feed StreamWindows to the same windows."""
    need_fixtures()
    path = FIXTURES / "events" / name
    whole = read_events(path)
    size = dict(width=whole.width, height=whole.height) if path.suffix in (".txt", ".npy") else {}
    chunk_events = max(len(whole) // 7, 1)
    chunks = list(iter_events(path, chunk_events, **size))
    assert len(chunks) >= 3 and all((c.width, c.height) == (whole.width, whole.height) for c in chunks)
    assert max(len(c) for c in chunks) <= 2 * chunk_events  # AEDAT 4 packets make chunks "about" the size
    for field in "txyp":
        np.testing.assert_array_equal(np.concatenate([getattr(c, field) for c in chunks]), getattr(whole, field))
    streamed = StreamWindows(iter_events(path, chunk_events, **size), "count", 20_000, 1_000, steps=30)
    for (x, inc), (x_ref, inc_ref) in zip(streamed, sliding_windows(whole, "count", 20_000, 1_000, steps=30)):
        np.testing.assert_array_equal(x, x_ref)
        np.testing.assert_array_equal(inc, inc_ref)


def test_chunked_reading_needs_a_sensor_size_and_sorted_chunks(tmp_path):
    text = tmp_path / "events.txt"
    text.write_text("0.001 1 1 1\n0.002 2 1 0\n0.0005 3 2 1\n0.003 1 2 1\n")
    with pytest.raises(EventFileError, match="sensor size"):
        next(iter_events(text, 2))
    with pytest.raises(EventFileError, match="chunk 1 starts at t=500 us, before the previous chunk"):
        list(iter_events(text, 2, width=4, height=4))


def test_voxel_grid_bilinear_in_time_and_signed():
    ev = Events(np.array([0, 50, 100]), np.array([0, 1, 1], np.uint16), np.array([0, 0, 1], np.uint16),
                np.array([1, 0, 1], np.uint8), 2, 2)
    grid = encode("voxel", ev, 0, 100, bins=3)[0]
    assert grid[0, 0, 0] == 1 and grid[1, 0, 1] == -1  # t=0 -> bin 0; t=50 -> exactly bin 1
    # t=100 lies at the window's end (bin 2 of 3): all weight to the last bin
    assert grid[2, 1, 1] == 1 and grid.sum() == 1
    assert encode("count", ev, 0, 101)[0, :, :, :].sum() == 3
    ts = encode("timestamp", ev, 0, 100)[0]
    assert ts[0, 1, 1] == pytest.approx(1.01) and ts[1, 0, 1] == pytest.approx(0.51) and ts[1, 0, 0] == 0


def test_aligned_voxel_grid_keeps_each_events_weights_between_grid_points():
    """voxel_aligned: centres on an absolute grid (window / (B - 1) apart). On the grid it is voxel_grid;
    between grid points an event's weights stay put (newer than the last centre: all in the last bin), so
    the increment is exactly the entering and leaving events'; crossing a grid point moves every bin down."""
    ev = synthetic_events(duration_us=120_000, seed=2)
    window, bins = 40_000, 5  # centres 10 ms apart
    on_grid = 60_000
    np.testing.assert_array_equal(encode("voxel_aligned", ev.window(on_grid - window, on_grid), on_grid - window,
                                         on_grid, bins), encode("voxel", ev.window(on_grid - window, on_grid),
                                                                on_grid - window, on_grid, bins))
    a, b = 63_000, 64_000  # one step between grid points
    x_a = encode("voxel_aligned", ev.window(a - window, a), a - window, a, bins)
    x_b = encode("voxel_aligned", ev.window(b - window, b), b - window, b, bins)
    stayed = ev.window(b - window, a)
    entered, left = ev.window(a, b), ev.window(a - window, b - window)
    assert len(entered) and len(left)
    weights = lambda part: encode("voxel_aligned", part, a - window, a, bins)  # noqa: E731 (a's centres)
    np.testing.assert_allclose(x_b - x_a, weights(entered) - weights(left), atol=1e-5)
    assert np.all(weights(entered)[0, :-1] == 0)  # newer than the last centre: the last bin only
    np.testing.assert_allclose(x_a, weights(stayed) + weights(left), atol=1e-5)
    relative = encode("voxel", ev.window(b - window, b), b - window, b, bins)
    touched = lambda x: np.count_nonzero(x)  # noqa: E731
    assert touched(x_b - x_a) < touched(relative - encode("voxel", ev.window(a - window, a), a - window, a, bins)) / 3
    # crossing the grid point at 70 ms: every bin moves down by one (the oldest leaves)
    c, d = 69_500, 70_500
    x_c = encode("voxel_aligned", ev.window(c - window, c), c - window, c, bins)
    x_d = encode("voxel_aligned", ev.window(d - window, d), d - window, d, bins)
    assert touched(x_d - x_c) > 3 * touched(weights(ev.window(c, d)))
    assert encode("voxel_aligned", ev, 0, 1000, bins=1).shape == (1, 1, ev.height, ev.width)


def test_synthetic_scene_is_deterministic_and_sparse():
    a, b = synthetic_events(duration_us=60_000, seed=3), synthetic_events(duration_us=60_000, seed=3)
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_array_equal(a.x, b.x)
    assert len(a) > 1000 and set(np.unique(a.p)) == {0, 1} and np.all(np.diff(a.t) >= 0)
    increments = [inc.copy() for _, inc in sliding_windows(a, "count", steps=5)][1:]
    assert 0 < np.mean([np.mean(i != 0) for i in increments]) < 0.05


def test_empty_window_gives_zero_increment():
    ev = Events(np.array([0, 200_000]), np.zeros(2, np.uint16), np.zeros(2, np.uint16), np.ones(2, np.uint8), 4, 4)
    frames = [(x.copy(), inc.copy()) for x, inc in sliding_windows(ev, "count", 50_000, 1_000, steps=120)]
    assert frames[0][0].sum() == 1 and frames[60][0].sum() == 0 and not frames[100][1].any()


@pytest.mark.parametrize("t,x,y,p,match", [
    ([0, 5, 3], [0, 0, 0], [0, 0, 0], [1, 1, 1], "not sorted.*index 2"),
    ([-1, 5], [0, 0], [0, 0], [1, 1], "negative timestamps"),
    ([0.0, np.nan], [0, 0], [0, 0], [1, 1], "NaN"),
    ([0, 1], [0, 9], [0, 0], [1, 1], "outside the 4x4 sensor"),
    ([0, 1], [0, 0], [0, 0], [2, 3], "polarity values \\[2, 3\\]"),
])
def test_bad_events_are_named(t, x, y, p, match):
    with pytest.raises(EventFileError, match=match):
        validate(np.array(t), np.array(x), np.array(y), np.array(p), 4, 4)


def test_minus_one_plus_one_polarity_is_mapped():
    ev = validate(np.array([0, 1]), np.array([0, 1]), np.array([0, 0]), np.array([-1, 1]))
    np.testing.assert_array_equal(ev.p, [0, 1])


def test_unreadable_files(tmp_path):
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not hdf5")
    for path, match in [(bad, "cannot read as .h5"), (tmp_path / "x.csv", "no such event file")]:
        with pytest.raises(EventFileError, match=match):
            read_events(path)
    unknown = tmp_path / "x.csv"
    unknown.write_text("1 2 3 4\n")
    with pytest.raises(EventFileError, match="unknown event format '.csv'"):
        read_events(unknown)
    text = tmp_path / "three.txt"
    text.write_text("0.1 1 2\n")
    with pytest.raises(EventFileError, match="4 columns"):
        read_events(text)


def _tonic_events(ev):
    structured = np.zeros(len(ev), dtype=[("x", np.int64), ("y", np.int64), ("t", np.int64), ("p", np.int64)])
    structured["x"], structured["y"], structured["t"], structured["p"] = ev.x, ev.y, ev.t, ev.p
    return structured, (ev.width, ev.height, 2)


def test_count_encoding_agrees_with_tonic():
    """tonic's frame of one time window holds the counts per polarity (OFF first); ours puts ON first."""
    functional = pytest.importorskip("tonic.functional")
    ev = synthetic_events(duration_us=40_000, seed=2)
    events, sensor = _tonic_events(ev)
    frames = functional.to_frame_numpy(events, sensor, time_window=40_001, start_time=int(ev.t[0]))
    np.testing.assert_array_equal(frames[0][::-1], encode("count", ev, int(ev.t[0]), int(ev.t[-1]) + 1)[0])


@pytest.mark.parametrize("bins", [2, 5])
def test_voxel_grid_agrees_with_tonic(bins):
    """tonic normalises time as B (t - t_first) / (t_last - t_first) and keeps bins 0..B-1; ours as
    (B' - 1)(t - t_start) / (t_end - t_start) (E2VID's): with B' = B + 1 over [t_first, t_last] they share
    weights, and tonic's grid is our first B bins."""
    functional = pytest.importorskip("tonic.functional")
    ev = synthetic_events(duration_us=30_000, seed=4)
    events, sensor = _tonic_events(ev)
    theirs = functional.to_voxel_grid_numpy(events, sensor, bins)[:, 0]
    ours = encode("voxel", ev, int(ev.t[0]), int(ev.t[-1]), bins=bins + 1)[0][:bins]
    np.testing.assert_allclose(ours, theirs, atol=1e-5)


def test_a_batch_stacks_streams_starting_one_offset_apart():
    """EventStream(batch=B): row b is the stream that starts b x offset later, step for step; the stream
    ends when its last row's recording does, and says so."""
    from evconv.tools.streams import EventStream

    single = [x.copy() for x in EventStream("synthetic", "count", 20.0, 2.0, 12).frames()]
    batch = EventStream("synthetic", "count", 20.0, 2.0, 6, batch=3, offset_ms=6.0)
    frames = [x.copy() for x in batch.frames()]
    assert batch.frame_shape() == (3,) + single[0].shape[1:] and len(frames) == 6
    for n, frame in enumerate(frames):
        for b in range(3):
            np.testing.assert_array_equal(frame[b], single[n + 3 * b][0])
    assert batch.json()["batch"] == 3 and batch.json()["batch_offset_ms"] == 6.0
    assert any(frame.any() for frame in frames) and not np.array_equal(frames[2][0], frames[2][1])
    long = EventStream("synthetic", "count", 20.0, 2.0, 10_000, batch=2)
    steps = sum(1 for _ in long.frames())
    assert steps < 10_000 and "the last of the batch's 2 streams starts 20 ms in" in long.notes[0]
    with pytest.raises(StreamError, match="--batch 0"):
        EventStream("synthetic", batch=0)


def test_a_fitted_stream_centres_each_window_cropped_or_padded(tmp_path):
    """--fit: the 96x128 synthetic scene for a model of 80x150 is cropped 8 rows top and bottom and padded 11
    columns left (and right): every window and increment equals the plain stream's so placed, the padding
    zero; without fit the refusal names both sizes and the option; a model of the sensor's size is fed as is."""
    import onnx

    from evconv.importers import load_model
    from evconv.tools.streams import EventStream

    from .helpers import one_node_model

    def model_of(height, width):
        path = tmp_path / f"relu_{height}x{width}.onnx"
        onnx.save(one_node_model("Relu", [(1, 2, height, width)]), path)
        return load_model(str(path))

    with pytest.raises(StreamError, match=r"input 'in0' takes 80x150 \(height x width\); synthetic is 96x128: "
                                          "pass --fit"):
        EventStream("synthetic", "count", 50.0, 1.0, 4).shapes_for(model_of(80, 150))
    fitted = EventStream("synthetic", "count", 50.0, 1.0, 6, fit=True)
    assert fitted.shapes_for(model_of(80, 150)) == {"in0": (1, 2, 80, 150)}
    assert fitted.frame_shape() == (1, 2, 80, 150) and fitted.placement() == dict(fitted_from=[96, 128],
                                                                               fitted_to=[80, 150])
    plain = EventStream("synthetic", "count", 50.0, 1.0, 6)
    moved = 0
    for (x, inc), (fx, finc) in zip(plain.windows(), fitted.windows()):
        for got, full in ((fx, x), (finc, inc)):
            want = np.zeros((1, 2, 80, 150), full.dtype)
            want[..., 11:139] = full[..., 8:88, :]
            np.testing.assert_array_equal(got, want)
        moved += int(np.abs(finc).sum() > 0)
    assert fitted.steps_done == 6 and moved >= 4 and np.abs(fx).sum() > 0
    same = EventStream("synthetic", "count", 50.0, 1.0, 2, fit=True)
    assert same.shapes_for(model_of(96, 128)) == {"in0": (1, 2, 96, 128)} and same.placement() == {}


def test_a_channels_last_input_takes_each_window_transposed_and_fitted(tmp_path):
    """An (N, H, W, C) input (tf2onnx's layout) of 80x150 on the 96x128 synthetic scene with fit: each window
    and increment is the plain stream's centred on 80x150 and transposed to channels last; an NCHW model of
    the sensor's size keeps channels first."""
    import onnx

    from evconv.importers import load_model
    from evconv.tools.streams import EventStream

    from .helpers import one_node_model

    path = tmp_path / "nhwc.onnx"
    onnx.save(one_node_model("Relu", [(1, 80, 150, 2)]), path)
    stream = EventStream("synthetic", "count", 50.0, 1.0, 4, fit=True)
    assert stream.shapes_for(load_model(str(path))) == {"in0": (1, 80, 150, 2)}
    assert stream.placement() == dict(fitted_from=[96, 128], fitted_to=[80, 150], channels_last=True)
    plain = EventStream("synthetic", "count", 50.0, 1.0, 4)
    for (x, inc), (cx, cinc) in zip(plain.windows(), stream.windows()):
        for got, full in ((cx, x), (cinc, inc)):
            want = np.zeros((1, 2, 80, 150), full.dtype)
            want[..., 11:139] = full[..., 8:88, :]
            np.testing.assert_array_equal(got, want.transpose(0, 2, 3, 1))
    assert stream.steps_done == 4 and np.abs(cx).sum() > 0
    onnx.save(one_node_model("Relu", [(1, 2, 96, 128)]), path)
    assert stream.shapes_for(load_model(str(path))) == {"in0": (1, 2, 96, 128)} and stream.placement() == {}


def test_an_integer_input_takes_whole_counts_and_refuses_what_its_type_cannot_hold(tmp_path):
    """An input of uint8 counts: the count windows and their increments go in as uint8 (an increment as the
    type's own difference, wrapped), a voxel grid's fractions are refused, and a window holding a count
    past 255 is refused naming it."""
    import onnx

    from evconv.importers import load_model
    from evconv.tools.streams import EventStream

    from .helpers import one_node_model

    def uint8_model(channels):
        path = tmp_path / f"counts_{channels}.onnx"
        model = one_node_model("Cast", [(1, channels, 96, 128)], {"to": onnx.TensorProto.FLOAT})
        model.graph.input[0].type.tensor_type.elem_type = onnx.TensorProto.UINT8
        onnx.save(model, path)
        return load_model(str(path))

    with pytest.raises(StreamError, match="input 'in0' takes uint8 values; --encoding voxel:5 gives fractions: "
                                          "try --encoding count"):
        EventStream("synthetic", "voxel:5", 50.0, 1.0, 2).shapes_for(uint8_model(5))
    counts = uint8_model(2)
    stream, plain = (EventStream("synthetic", "count", 50.0, 1.0, 3) for _ in range(2))
    stream.shapes_for(counts)
    previous = np.zeros((1, 2, 96, 128), np.uint8)
    for (x, inc), (px, pinc) in zip(stream.windows(), plain.windows()):
        assert x.dtype == inc.dtype == np.uint8
        np.testing.assert_array_equal(x, px)
        np.testing.assert_array_equal(inc, x - previous)  # (uint8 differences wrap)
        previous = x.copy()
    assert px.max() > 0 and (pinc < 0).any()
    n = 300  # events at one pixel within a millisecond: a count of 300
    busy = tmp_path / "busy.npz"
    np.savez(busy, t=np.arange(n, dtype=np.int64), x=np.zeros(n, np.uint16), y=np.zeros(n, np.uint16),
             p=np.ones(n, np.uint8), width=128, height=96)
    stream = EventStream(str(busy), "count", 1.0, 1.0, 1)
    stream.shapes_for(counts)
    with pytest.raises(StreamError, match="window 0 holds counts of 0 to 300, outside the input's uint8 "
                                          r"\(0 to 255\): a shorter --window"):
        list(stream.windows())


@pytest.mark.parametrize("shape, encoding, channels_last", [
    ((1, 2, 96, 128), "count", False), ((1, 5, "H", "W"), "voxel:5", False), ((1, 3, 96, 128), "voxel:3", False),
    ((1, 96, 128, 2), "count", True), ((1, 80, 150, 2), "count", True), ((1, "C", "H", "W"), "voxel:5", False)])
def test_the_auto_encoding_follows_the_channels_the_model_takes(tmp_path, shape, encoding, channels_last):
    """Encoding "auto" (the CLI's default): count for a 2-channel input (channels first or last), voxel:C for
    C channels, voxel:5 where they are not fixed; the stream then encodes so (its windows the model's
    channels) and a note names the choice."""
    import onnx

    from evconv.importers import load_model
    from evconv.tools.streams import EventStream

    from .helpers import one_node_model

    path = tmp_path / "m.onnx"
    onnx.save(one_node_model("Relu", [shape]), path)
    stream = EventStream("synthetic", "auto", 50.0, 1.0, 2, fit=True)
    (fed,) = stream.shapes_for(load_model(str(path))).values()
    assert stream.encoding == encoding and stream.json()["encoding"] == encoding
    assert stream.channels_last == channels_last
    x, _ = next(stream.windows())
    assert x.shape == fed and x.shape[3 if channels_last else 1] == (2 if encoding == "count" else int(encoding[6:]))
    assert stream.notes[0].startswith(f"--encoding {encoding} chosen for input 'in0'")
    assert ("not fixed" in stream.notes[0]) == (shape[1] == "C")
