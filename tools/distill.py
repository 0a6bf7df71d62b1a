"""Realistic weights for the zoo's flow networks (issue [model zoo] item 1): distil a trained teacher, the
event_flow FireNet fixture, into FireFlowNet, EV-FlowNet and the Delayed UNet on real recordings.

    python -m evconv.tools.distill TEACHER.onnx --events FILE [FILE...] --check FILE [--networks A,B]
        [--every 5] [--epochs 3] [--out DIR]

The teacher runs with onnxruntime along each recording (counts, 50 ms window, 1 ms step, its own
recurrence); every --every-th step gives one sample: the student's encoding of the same window (counts or
voxel:5, tools/zoo.py) and the teacher's flow divided by `flow_scale` (the 99th percentile of |flow| over
the samples, so the students' tanh outputs can reach it). Each student trains with Adam on the MSE, on the
CPU or the GPU, from its random He weights (tools/zoo.py build). --check (another recording) gives the
endpoint error of the student against the teacher there, in teacher pixels and relative to the teacher's
mean flow magnitude. Writes DIR/NAME.pt (a state dict: `zoo.export(..., weights=)` and zoo_bench
--weights read it) and DIR/distill.json (how the weights were made, and the check).
"""
from __future__ import annotations

import argparse
import datetime
import hashlib
import json
from pathlib import Path

import numpy as np
import torch

from ..errors import StreamError
from ..importers import load_model
from ..incremental import find_state_pairs
from ..session import onnxruntime_session
from . import run_tool
from . import zoo
from .streams import EventStream

FLOW_NETWORKS = ("fireflownet", "evflownet", "delayed_unet")
MULTIPLE = 16  # the UNets halve the size four times


def samples(teacher, events: str, every: int, steps: int | None) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Per every-th step: each student encoding of the window (crop to a multiple of 16), and the
    teacher's flow on the same window."""
    streams = {encoding: EventStream(events, encoding, 50.0, 1.0, steps) for encoding in ("count", "voxel:5")}
    graph = teacher.bind(teacher.input_shapes(streams["count"].shapes_for(teacher)))
    pairs = find_state_pairs(graph)
    flow = next(o for o in graph.outputs if o not in pairs.values())
    reference = onnxruntime_session(teacher)
    state = {s: np.zeros(graph.values[s].shape, np.float32) for s in pairs}
    inputs: dict[str, list] = {name: [] for name in streams}
    targets = []
    for n, (count, voxel) in enumerate(zip(streams["count"].frames(), streams["voxel:5"].frames())):
        outputs = dict(zip(graph.outputs, reference.run(graph.outputs, {graph.inputs[0]: count, **state})))
        state = {s: outputs[o] for s, o in pairs.items()}
        if n % every == 0:
            h, w = (count.shape[2] // MULTIPLE) * MULTIPLE, (count.shape[3] // MULTIPLE) * MULTIPLE
            inputs["count"].append(count[0, :, :h, :w].copy())
            inputs["voxel:5"].append(voxel[0, :, :h, :w].copy())
            targets.append(outputs[flow][0, :, :h, :w])
    return {name: np.stack(x) for name, x in inputs.items()}, np.stack(targets)


def gather(teacher, recordings: list[str], every: int, steps: int | None):
    parts = [samples(teacher, events, every, steps) for events in recordings]
    sizes = {p[1].shape[2:] for p in parts}
    if len(sizes) > 1:
        raise StreamError(f"the recordings have different sizes {sorted(sizes)}: distil on one sensor's recordings")
    return {name: np.concatenate([p[0][name] for p in parts]) for name in parts[0][0]}, np.concatenate([p[1] for p in parts])


def endpoint_error(student_flow: np.ndarray, teacher_flow: np.ndarray) -> dict:
    epe = float(np.mean(np.linalg.norm(student_flow - teacher_flow, axis=1)))
    magnitude = float(np.mean(np.linalg.norm(teacher_flow, axis=1)))
    return dict(epe_px=epe, mean_flow_px=magnitude, relative_epe=epe / magnitude if magnitude else float("nan"))


def train(name: str, inputs: np.ndarray, targets: np.ndarray, epochs: int, device: str, batch: int = 8,
          lr: float = 1e-3) -> tuple[torch.nn.Module, list[float]]:
    net = zoo.build(name).to(device).train()
    optimiser = torch.optim.Adam(net.parameters(), lr=lr)
    x_all, y_all = torch.from_numpy(inputs), torch.from_numpy(targets)
    losses = []
    generator = torch.Generator().manual_seed(0)
    for _ in range(epochs):
        order, total = torch.randperm(len(x_all), generator=generator), 0.0
        for start in range(0, len(order), batch):
            index = order[start:start + batch]
            x, y = x_all[index].to(device), y_all[index].to(device)
            loss = torch.nn.functional.mse_loss(net(x), y)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            total += loss.item() * len(index)
        losses.append(total / len(order))
        print(f"{name}: epoch {len(losses)}/{epochs}, loss {losses[-1]:.4g}", flush=True)
    return net.eval().cpu(), losses


def predict(net: torch.nn.Module, inputs: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return np.concatenate([net(torch.from_numpy(inputs[i:i + 8])).numpy() for i in range(0, len(inputs), 8)])


def cached_samples(args, out: Path):
    """The training and check samples; kept in DIR/samples-KEY.npz (the teacher's run over every step is
    most of a short distillation's time), KEY naming the teacher, the recordings and the sampling."""
    key = hashlib.sha1(json.dumps([Path(args.teacher).name, args.events, args.check, args.every, args.steps])
                       .encode()).hexdigest()[:12]
    path = out / f"samples-{key}.npz"
    if path.is_file():
        with np.load(path) as z:
            return ({e: z[f"train_{e}"] for e in ("count", "voxel:5")}, z["train_targets"],
                    {e: z[f"check_{e}"] for e in ("count", "voxel:5")}, z["check_targets"])
    teacher = load_model(args.teacher)
    inputs, targets = gather(teacher, args.events, args.every, args.steps)
    check_inputs, check_targets = gather(teacher, [args.check], args.every, args.steps)
    np.savez(path, train_targets=targets, check_targets=check_targets, **{f"train_{e}": x for e, x in inputs.items()},
             **{f"check_{e}": x for e, x in check_inputs.items()})
    return inputs, targets, check_inputs, check_targets


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evconv.tools.distill", description=__doc__.splitlines()[0])
    parser.add_argument("teacher", help="the event_flow FireNet fixture (counts in, flow out)")
    parser.add_argument("--events", nargs="+", required=True, help="training recordings (one sensor size)")
    parser.add_argument("--check", required=True, help="another recording of that sensor: the endpoint error there")
    parser.add_argument("--networks", default=",".join(FLOW_NETWORKS))
    parser.add_argument("--every", type=int, default=5, help="one sample every N steps of 1 ms (default 5)")
    parser.add_argument("--steps", type=int, help="steps per recording (default: all)")
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--lr", type=float, default=1e-3, help="Adam's learning rate (default 1e-3)")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--out", default="evconv-out/distilled")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    inputs, targets, check_inputs, check_targets = cached_samples(args, out)
    flow_scale = float(np.percentile(np.abs(targets), 99)) or 1.0
    record = dict(teacher=Path(args.teacher).name, events=[Path(e).name for e in args.events],
                  check=Path(args.check).name, every=args.every, samples=len(targets), size=list(targets.shape[2:]),
                  flow_scale=flow_scale, networks={})
    previous = out / "distill.json"
    if previous.is_file():  # networks distilled earlier into DIR from the same samples stay listed
        earlier = json.loads(previous.read_text())
        if {k: earlier.get(k) for k in record if k != "networks"} == {k: v for k, v in record.items() if k != "networks"}:
            record["networks"] = earlier["networks"]
    for name in args.networks.split(","):
        encoding = "count" if "count" in zoo.NETWORKS[name].inputs else "voxel:5"
        net, losses = train(name, inputs[encoding], targets / flow_scale, args.epochs, args.device, lr=args.lr)
        torch.save(net.state_dict(), out / f"{name}.pt")
        check = endpoint_error(flow_scale * predict(net, check_inputs[encoding]), check_targets)
        zero = float(np.mean((targets / flow_scale) ** 2))  # the loss of predicting no flow
        record["networks"][name] = dict(encoding=encoding, epochs=args.epochs, lr=args.lr, device=args.device,
                                        date=datetime.date.today().isoformat(), losses=losses, zero_flow_loss=zero,
                                        check=check)
        print(f"{name}: on {record['check']} endpoint error {check['epe_px']:.3f} px against a mean teacher flow "
              f"of {check['mean_flow_px']:.3f} px ({check['relative_epe']:.0%})", flush=True)
        (out / "distill.json").write_text(json.dumps(record, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(run_tool(main))
