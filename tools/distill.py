"""Realistic weights for the zoo (issue [model zoo] item 1): distil a trained teacher into the zoo's networks
on real recordings. The event_flow FireNet fixture's flow teaches FireFlowNet, EV-FlowNet and the Delayed
UNet; the FireNet fixture's reconstructed image teaches E2Depth, trained through time; with no classifier
among the fixtures, YOLE learns which of the recordings a window comes from (teacher `recordings`).

    python -m evconv.tools.distill TEACHER.onnx|recordings --events FILE [FILE...] [--check FILE]
        [--networks A,B] [--every 5] [--epochs 3] [--sequence 16] [--out DIR]

The teacher runs with onnxruntime along each recording (its own encoding, 50 ms window, 1 ms step, its own
recurrence); every --every-th step gives one sample: the student's encoding of the same window (counts or
voxel:5, tools/zoo.py) and the teacher's primary output. A flow (2 channels) is divided by `flow_scale` (the
99th percentile of |flow| over the samples, so the students' tanh outputs can reach it); an image (1
channel) is mapped from `image_range` (its 1st to 99th percentile) onto [0, 1], E2Depth's sigmoid range.
Each student trains with Adam on the MSE, on the CPU or the GPU, from its random He weights (tools/zoo.py
build); a recurrent one (E2Depth's ConvLSTM states) over runs of --sequence consecutive samples of a
recording, from zero states. --check (another recording) scores the student against the teacher there, a
recurrent student run along the whole recording: a flow's endpoint error in teacher pixels and relative to
the teacher's mean flow magnitude, an image's PSNR. Teacher `recordings`: a window's label is its
recording (cross-entropy on the logits); the last quarter of each recording's samples is the check (its
accuracy), the rest trains. Writes DIR/NAME.pt (a state dict: `zoo.export(...,
weights=)` and zoo_bench --weights read it) and DIR/distill.json (how the weights were made, and the check).
"""
from __future__ import annotations

import argparse
import datetime
import hashlib
import json
from pathlib import Path

import numpy as np
import torch

from ..errors import ShapeError, StreamError
from ..importers import load_model
from ..incremental import find_state_pairs
from ..session import onnxruntime_session
from ..validation import task_error
from . import run_tool
from . import zoo
from .streams import AUTO, EventStream

STUDENTS = {"flow": ("fireflownet", "evflownet", "delayed_unet"), "image": ("e2depth",), "class": ("yole",)}
RECORDINGS = "recordings"  # the teacher that labels each window with its recording
ENCODINGS = ("count", "voxel:5")  # the students'
MULTIPLE = 16  # the UNets halve the size four times
CACHE_LAYOUT = 2  # the cached samples' arrays (2: with each sample's recording); a new layout, a new key


def teacher_output(teacher, stream: EventStream):
    """The teacher bound to the stream's size, its state pairs, its event input, its primary output and what
    that is: "flow" (2 channels) or "image" (1)."""
    graph = teacher.bind(teacher.input_shapes(stream.shapes_for(teacher)))
    pairs = find_state_pairs(graph)
    fed = next(i for i in graph.inputs if i not in pairs)
    primary = next(o for o in graph.outputs if o not in pairs.values())
    shape = graph.values[primary].shape
    kinds = {2: "flow", 1: "image"}
    if len(shape) != 4 or shape[1] not in kinds:
        raise ShapeError(f"the teacher's output '{primary}' is {'x'.join(map(str, shape))}: distil from a 2-channel "
                         f"flow (N x 2 x H x W) or a 1-channel image (N x 1 x H x W)")
    return graph, pairs, fed, primary, kinds[shape[1]]


def cropped(frame: np.ndarray) -> np.ndarray:
    """A copy of batch row 0, cropped to a multiple of 16 (the UNets' size)."""
    return frame[0, :, :frame.shape[2] // MULTIPLE * MULTIPLE, :frame.shape[3] // MULTIPLE * MULTIPLE].copy()


def student_windows(events: str, steps: int | None):
    """Each student encoding of every window of the recording (50 ms, 1 ms steps), cropped: a dict a step."""
    streams = [EventStream(events, encoding, 50.0, 1.0, steps) for encoding in ENCODINGS]
    for encoded in zip(*(s.frames() for s in streams)):
        yield {encoding: cropped(frame) for encoding, frame in zip(ENCODINGS, encoded)}


def stacked(rows: list[dict]) -> dict[str, np.ndarray]:
    return {encoding: np.stack([row[encoding] for row in rows]) for encoding in ENCODINGS}


def samples(teacher, events: str, every: int, steps: int | None) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Per every-th step: each student encoding of the window, and the teacher's primary output on the
    same window."""
    taught = EventStream(events, AUTO, 50.0, 1.0, steps)
    graph, pairs, fed, primary, _ = teacher_output(teacher, taught)
    reference = onnxruntime_session(teacher)
    state = {s: np.zeros(graph.values[s].shape, np.float32) for s in pairs}
    inputs, targets = [], []
    for n, (x, windows) in enumerate(zip(taught.frames(), student_windows(events, steps))):
        outputs = dict(zip(graph.outputs, reference.run(graph.outputs, {fed: x, **state})))
        state = {s: outputs[o] for s, o in pairs.items()}
        if n % every == 0:
            inputs.append(windows)
            targets.append(cropped(outputs[primary]))
    return stacked(inputs), np.stack(targets)


def one_sensor(sizes: set) -> None:
    if len(sizes) > 1:
        raise StreamError(f"the recordings have different sizes {sorted(sizes)}: train on one sensor's recordings")


def labelled(recordings: list[str], every: int, steps: int | None):
    """Teacher `recordings`: every every-th window of each recording, labelled with the recording's index;
    the first three quarters of each recording's samples train, the last quarter checks."""
    train, check = ([], []), ([], [])
    for label, events in enumerate(recordings):
        rows = [w for n, w in enumerate(student_windows(events, steps)) if n % every == 0]
        cut = len(rows) * 3 // 4
        for (inputs, labels), part in ((train, rows[:cut]), (check, rows[cut:])):
            inputs += part
            labels += [label] * len(part)
    one_sensor({row["count"].shape[1:] for row in train[0] + check[0]})
    (inputs, labels), (check_inputs, check_labels) = train, check
    return stacked(inputs), np.array(labels), np.array(labels), stacked(check_inputs), np.array(check_labels)


def gather(teacher, recordings: list[str], every: int, steps: int | None):
    """Every recording's samples, one after another, and the recording each came from (its index)."""
    parts = [samples(teacher, events, every, steps) for events in recordings]
    one_sensor({p[1].shape[2:] for p in parts})
    recording = np.concatenate([np.full(len(p[1]), i) for i, p in enumerate(parts)])
    return ({name: np.concatenate([p[0][name] for p in parts]) for name in ENCODINGS},
            np.concatenate([p[1] for p in parts]), recording)


def sequences(values: np.ndarray, recording: np.ndarray, length: int) -> np.ndarray:
    """Runs of `length` consecutive samples of one recording, (runs, length, ...); a recording's last
    samples that make no whole run are left out."""
    runs = []
    for r in np.unique(recording):
        part = values[recording == r]
        whole = len(part) // length * length
        runs.append(part[:whole].reshape(-1, length, *part.shape[1:]))
    return np.concatenate(runs)


def through_time(net: torch.nn.Module, x: torch.Tensor) -> torch.Tensor:
    """A recurrent student over (B, L, C, H, W) runs from zero states: its primary outputs, (B, L, ...)."""
    state = [torch.zeros(len(x), *shape[1:], device=x.device)
             for shape in net.state_shapes(*x.shape[3:]) for _ in ("h", "c")]
    outputs = []
    for t in range(x.shape[1]):
        out, *state = net(x[:, t], *state)
        outputs.append(out)
    return torch.stack(outputs, 1)


def forward(net: torch.nn.Module, x: torch.Tensor) -> torch.Tensor:
    return through_time(net, x) if isinstance(net, zoo.E2Depth) else net(x)


def train(name: str, inputs: np.ndarray, targets: np.ndarray, epochs: int, device: str, batch: int = 8,
          lr: float = 1e-3) -> tuple[torch.nn.Module, list[float]]:
    """`inputs` and `targets`: samples (N, C, H, W), or runs of them (N, L, C, H, W) for a recurrent net;
    integer targets are class labels (cross-entropy), others are matched by their MSE."""
    net = zoo.build(name).to(device).train()
    optimiser = torch.optim.Adam(net.parameters(), lr=lr)
    x_all, y_all = torch.from_numpy(inputs), torch.from_numpy(targets)
    classes = not torch.is_floating_point(y_all)
    losses = []
    generator = torch.Generator().manual_seed(0)
    for _ in range(epochs):
        order, total = torch.randperm(len(x_all), generator=generator), 0.0
        for start in range(0, len(order), batch):
            index = order[start:start + batch]
            x, y = x_all[index].to(device), y_all[index].to(device)
            loss = (torch.nn.functional.cross_entropy if classes else torch.nn.functional.mse_loss)(forward(net, x), y)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            total += loss.item() * len(index)
        losses.append(total / len(order))
        print(f"{name}: epoch {len(losses)}/{epochs}, loss {losses[-1]:.4g}", flush=True)
    return net.eval().cpu(), losses


def predict(net: torch.nn.Module, inputs: np.ndarray) -> np.ndarray:
    """The student's outputs on consecutive samples; a recurrent one runs along all of them, as a stream."""
    with torch.no_grad():
        if isinstance(net, zoo.E2Depth):
            return through_time(net, torch.from_numpy(inputs)[None])[0].numpy()
        return np.concatenate([net(torch.from_numpy(inputs[i:i + 8])).numpy() for i in range(0, len(inputs), 8)])


def cached_samples(args, teacher, out: Path):
    """The training and check samples; kept in DIR/samples-KEY.npz (the teacher's run over every step is
    most of a short distillation's time), KEY naming the teacher, the recordings and the sampling."""
    key = hashlib.sha1(json.dumps([Path(args.teacher).name, args.events, args.check, args.every, args.steps,
                                   CACHE_LAYOUT])
                       .encode()).hexdigest()[:12]
    path = out / f"samples-{key}.npz"
    if path.is_file():
        with np.load(path) as z:
            return ({e: z[f"train_{e}"] for e in ENCODINGS}, z["train_targets"], z["train_recording"],
                    {e: z[f"check_{e}"] for e in ENCODINGS}, z["check_targets"])
    inputs, targets, recording = gather(teacher, args.events, args.every, args.steps)
    check_inputs, check_targets, _ = gather(teacher, [args.check], args.every, args.steps)
    np.savez(path, train_targets=targets, train_recording=recording, check_targets=check_targets,
             **{f"train_{e}": x for e, x in inputs.items()}, **{f"check_{e}": x for e, x in check_inputs.items()})
    return inputs, targets, recording, check_inputs, check_targets


def scaling(kind: str, targets: np.ndarray) -> tuple[dict, callable]:
    """The record of how the teacher's outputs become the students' targets, and that map."""
    if kind == "class":
        return {}, lambda t: t
    if kind == "flow":
        scale = float(np.percentile(np.abs(targets), 99)) or 1.0
        return dict(flow_scale=scale), lambda t: t / scale
    low, high = (float(v) for v in np.percentile(targets, [1, 99]))
    span = high - low or 1.0
    return dict(image_range=[low, high]), lambda t: np.clip((t - low) / span, 0.0, 1.0).astype(np.float32)


def scored(kind: str, scaled: dict, student: np.ndarray, truth: np.ndarray, taught: np.ndarray):
    """The check of a student's outputs against the truth, the training loss of a trivial student (where one
    says something), and the line to print."""
    if kind == "flow":
        check = dict(task_error(scaled["flow_scale"] * student, truth),  # the endpoint error, and the scale:
                     mean_flow_px=float(np.mean(np.linalg.norm(truth, axis=1))))
        return check, dict(zero_flow_loss=float(np.mean(taught ** 2))), (  # the loss of predicting no flow
            f"endpoint error {check['epe_px']:.3f} px against a mean teacher flow of {check['mean_flow_px']:.3f} px "
            f"({check['relative_epe']:.0%})")
    if kind == "image":
        low, high = scaled["image_range"]
        check = task_error(low + (high - low) * student, truth)
        return check, dict(mean_image_loss=float(np.var(taught))), (  # the loss of predicting the mean image
            f"PSNR {check['psnr_db']:.1f} dB against the teacher's image")
    check = dict(accuracy=float(np.mean(student.argmax(1) == truth)),
                 majority=float(np.mean(truth == np.bincount(taught).argmax())))  # always the commonest label
    return check, {}, f"accuracy {check['accuracy']:.0%} (always the commonest training label: {check['majority']:.0%})"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evconv.tools.distill", description=__doc__.splitlines()[0])
    parser.add_argument("teacher", help="a trained model of flow (the event_flow FireNet fixture) or of an image "
                        f"(the FireNet fixture), or '{RECORDINGS}' (a window's label is its recording)")
    parser.add_argument("--events", nargs="+", required=True, help="training recordings (one sensor size)")
    parser.add_argument("--check", help="another recording of that sensor: the student's error there (a model "
                        f"teacher's; '{RECORDINGS}' checks on the last quarter of each)")
    parser.add_argument("--networks", help="students (default: every zoo network the teacher teaches: "
                        + "; ".join(f"{kind} {', '.join(names)}" for kind, names in STUDENTS.items()) + ")")
    parser.add_argument("--every", type=int, default=5, help="one sample every N steps of 1 ms (default 5)")
    parser.add_argument("--steps", type=int, help="steps per recording (default: all)")
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--sequence", type=int, default=16, help="a recurrent student's runs: consecutive samples "
                        "(default 16)")
    parser.add_argument("--lr", type=float, default=1e-3, help="Adam's learning rate (default 1e-3)")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--out", default="evconv-out/distilled")
    args = parser.parse_args(argv)
    if args.teacher == RECORDINGS:
        teacher, kind = None, "class"
        if args.check:
            parser.error(f"--check: the teacher '{RECORDINGS}' checks on the last quarter of each --events recording")
    elif not args.check:
        parser.error("--check: another recording of the sensor, to score the students on")
    else:
        teacher = load_model(args.teacher)
        kind = teacher_output(teacher, EventStream(args.check, AUTO, 50.0, 1.0, 1))[4]
    networks = args.networks.split(",") if args.networks else list(STUDENTS[kind])
    wrong = [n for n in networks if n not in STUDENTS[kind]]
    if wrong:
        parser.error(f"--networks {','.join(wrong)}: a teacher of {kind} teaches {', '.join(STUDENTS[kind])}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    inputs, targets, recording, check_inputs, check_targets = (
        labelled(args.events, args.every, args.steps) if teacher is None else cached_samples(args, teacher, out))
    scaled, to_target = scaling(kind, targets)
    record = dict(teacher=Path(args.teacher).name, teacher_output=kind, events=[Path(e).name for e in args.events],
                  check=Path(args.check).name if args.check else "the last quarter of each recording",
                  every=args.every, samples=len(targets), size=list(inputs["count"].shape[2:]), **scaled, networks={})
    previous = out / "distill.json"
    if previous.is_file():  # networks distilled earlier into DIR from the same samples stay listed
        earlier = json.loads(previous.read_text())
        if {k: earlier.get(k) for k in record if k != "networks"} == {k: v for k, v in record.items() if k != "networks"}:
            record["networks"] = earlier["networks"]
    taught = to_target(targets)
    for name in networks:
        encoding = "count" if "count" in zoo.NETWORKS[name].inputs else "voxel:5"
        x, y = inputs[encoding], taught
        recurrent = issubclass(zoo.NETWORKS[name], zoo.E2Depth)
        if recurrent:
            x, y = sequences(x, recording, args.sequence), sequences(y, recording, args.sequence)
        net, losses = train(name, x, y, args.epochs, args.device, lr=args.lr)
        torch.save(net.state_dict(), out / f"{name}.pt")
        check, trivial, line = scored(kind, scaled, predict(net, check_inputs[encoding]), check_targets, taught)
        record["networks"][name] = dict(encoding=encoding, epochs=args.epochs, lr=args.lr, device=args.device,
                                        date=datetime.date.today().isoformat(), losses=losses, **trivial, check=check,
                                        **({"sequence": args.sequence} if recurrent else {}))
        print(f"{name}: on {record['check']} {line}", flush=True)
        (out / "distill.json").write_text(json.dumps(record, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(run_tool(main))
