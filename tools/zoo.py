"""The paper's networks as PyTorch modules, each exported to ONNX by one command at the paper's input size
(issue [model zoo], item 1: architectures; random He-scaled weights, or distilled ones from tools/distill.py).

    python -m evconv.tools.zoo [--out DIR] [--height H --width W] [--weights DIR] [NAME ...]

- fireflownet: FireFlowNet, a stride-1 stack of 32-channel 3x3 convs with two residual blocks; flow out.
- evflownet: EV-FlowNet, a 4-level UNet (64-512 channels, stride-2 encoders, two residual blocks,
  decoders upsampling and concatenating the skip and the coarser flow prediction).
- e2depth: E2Depth, a UNet whose 3 encoders are ConvLSTMs (their h and c are graph inputs and outputs:
  state_h0 -> state_h0_out ...), depth out through a sigmoid.
- yole: a YOLE-style classifier (strided convs, global average pooling, a linear layer), logits out.
- delayed_unet: the paper's Delayed Multires-UNet: decoders take only their skip and the upsampled coarser
  prediction (not the coarser decoder's output); every decoder output and every prediction is upsampled
  to full size, concatenated, and goes through two final convs.
- evflownet_count, delayed_unet_count: the two UNets on 2-channel event counts.
Inputs are 5-bin voxel grids ("voxel", 1 x 5 x H x W; yole, fireflownet and the _count UNets take 2-channel
counts, "count").
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from . import run_tool

SIZES = {"fireflownet": (260, 346), "evflownet": (256, 336), "e2depth": (256, 336), "yole": (180, 240),
         "delayed_unet": (256, 336), "evflownet_count": (256, 336), "delayed_unet_count": (256, 336)}  # the paper's sensors, cropped to multiples of 16 where a UNet needs it


def conv(cin, cout, stride=1, k=3):
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, k // 2), nn.ReLU())


class Residual(nn.Module):
    def __init__(self, channels):
        super().__init__()
        self.a, self.b = nn.Conv2d(channels, channels, 3, 1, 1), nn.Conv2d(channels, channels, 3, 1, 1)

    def forward(self, x):
        return F.relu(x + self.b(F.relu(self.a(x))))


class FireFlowNet(nn.Module):
    inputs = {"count": 2}

    def __init__(self):
        super().__init__()
        self.body = nn.Sequential(conv(2, 32), conv(32, 32), Residual(32), conv(32, 32), Residual(32))
        self.pred = nn.Conv2d(32, 2, 1)

    def forward(self, count):
        return torch.tanh(self.pred(self.body(count)))


class Decoder(nn.Module):
    """Upsample by 2, then a conv over the upsampled input, the skip and (if any) a coarser prediction."""

    def __init__(self, cin, skip, cout, extra=0):
        super().__init__()
        self.conv = conv(cin + skip + extra, cout)
        self.pred = nn.Conv2d(cout, 2, 1)

    def forward(self, x, skip, coarse=None):
        parts = [skip] + [F.interpolate(t, scale_factor=2.0, mode="nearest") for t in (x, coarse) if t is not None]
        y = self.conv(torch.cat(parts, 1))
        return y, torch.tanh(self.pred(y))


class EVFlowNet(nn.Module):
    inputs = {"voxel": 5}
    widths = (64, 128, 256, 512)

    def __init__(self):
        super().__init__()
        w, (c,) = self.widths, self.inputs.values()
        self.encoders = nn.ModuleList([conv(c, w[0], 2), conv(w[0], w[1], 2), conv(w[1], w[2], 2), conv(w[2], w[3], 2)])
        self.res = nn.Sequential(Residual(w[3]), Residual(w[3]))
        self.decoders = nn.ModuleList([Decoder(w[3], w[2], w[2]), Decoder(w[2], w[1], w[1], 2),
                                       Decoder(w[1], w[0], w[0], 2), Decoder(w[0], c, 32, 2)])

    def forward(self, voxel):
        skips, x = [voxel], voxel
        for encoder in self.encoders:
            x = encoder(x)
            skips.append(x)
        x, flow = self.res(x), None
        for decoder, skip in zip(self.decoders, reversed(skips[:-1])):
            x, flow = decoder(x, skip, flow)
        return flow


class ConvLSTM(nn.Module):
    def __init__(self, cin, hidden, stride=2):
        super().__init__()
        self.down = conv(cin, hidden, stride)
        self.gates = nn.Conv2d(2 * hidden, 4 * hidden, 3, 1, 1)

    def forward(self, x, h, c):
        x = self.down(x)
        i, f, o, g = torch.chunk(self.gates(torch.cat([x, h], 1)), 4, 1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h = torch.sigmoid(o) * torch.tanh(c)
        return h, c


class E2Depth(nn.Module):
    inputs = {"voxel": 5}
    widths = (32, 64, 128)

    def __init__(self):
        super().__init__()
        w = self.widths
        self.head = conv(5, 16, k=5)
        self.encoders = nn.ModuleList([ConvLSTM(16, w[0]), ConvLSTM(w[0], w[1]), ConvLSTM(w[1], w[2])])
        self.res = nn.Sequential(Residual(w[2]), Residual(w[2]))
        self.decoders = nn.ModuleList([conv(w[2] + w[1], w[1]), conv(w[1] + w[0], w[0]), conv(w[0] + 16, 16)])
        self.pred = nn.Conv2d(16, 1, 1)

    def state_shapes(self, height, width):
        return [(1, c, height >> (i + 1), width >> (i + 1)) for i, c in enumerate(self.widths)]

    def forward(self, voxel, *state):
        x = self.head(voxel)
        skips, out_state = [x], []
        for i, encoder in enumerate(self.encoders):
            h, c = encoder(skips[-1], state[2 * i], state[2 * i + 1])
            skips.append(h)
            out_state += [h, c]
        x = self.res(skips[-1])
        for decoder, skip in zip(self.decoders, reversed(skips[:-1])):
            x = decoder(torch.cat([F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False), skip], 1))
        return (torch.sigmoid(self.pred(x)), *out_state)


class Yole(nn.Module):
    inputs = {"count": 2}

    def __init__(self, classes=101):
        super().__init__()
        self.body = nn.Sequential(conv(2, 16, 2), conv(16, 32, 2), conv(32, 64, 2), conv(64, 64, 2), conv(64, 128, 2))
        self.fc = nn.Linear(128, classes)

    def forward(self, count):
        return self.fc(torch.flatten(F.adaptive_avg_pool2d(self.body(count), 1), 1))


class DelayedUNet(EVFlowNet):
    """EV-FlowNet's encoders; each decoder level sees its skip and the upsampled coarser prediction only;
    the decoder outputs and predictions meet at full size in two final convs."""

    def __init__(self):
        super().__init__()
        w, (c,) = self.widths, self.inputs.values()
        self.decoders = nn.ModuleList([Decoder(w[3], w[2], 32), Decoder(0, w[1], 32, 2), Decoder(0, w[0], 32, 2),
                                       Decoder(0, c, 32, 2)])
        self.final = nn.Sequential(conv(4 * (32 + 2), 32), nn.Conv2d(32, 2, 3, 1, 1))

    def forward(self, voxel):
        skips, x = [voxel], voxel
        for encoder in self.encoders:
            x = encoder(x)
            skips.append(x)
        x, flow, gathered = self.res(x), None, []
        for level, (decoder, skip) in enumerate(zip(self.decoders, reversed(skips[:-1]))):
            y, flow = decoder(x if level == 0 else None, skip, flow)  # the delay: y is not fed to the next level
            scale = 2.0 ** (len(self.decoders) - 1 - level)
            gathered += [t if scale == 1 else F.interpolate(t, scale_factor=scale, mode="nearest") for t in (y, flow)]
        return torch.tanh(self.final(torch.cat(gathered, 1)))


class EVFlowNetCount(EVFlowNet):
    """EV-FlowNet on event counts (2 channels), as FireFlowNet takes them."""
    inputs = {"count": 2}


class DelayedUNetCount(DelayedUNet):
    inputs = {"count": 2}


NETWORKS = {"fireflownet": FireFlowNet, "evflownet": EVFlowNet, "e2depth": E2Depth, "yole": Yole,
            "delayed_unet": DelayedUNet, "evflownet_count": EVFlowNetCount, "delayed_unet_count": DelayedUNetCount}
PAPER = ("fireflownet", "evflownet", "e2depth", "yole", "delayed_unet")  # the paper's five, the tables' default
# the paper's own numbers (its Tables I-III, RTX 3060, 346x260 / 240x180): network, dense and incremental latency
# (ms), dense and incremental MFLOPs
PAPER_TABLES = {"fireflownet": ("FireFlowNet", 4.4, 3.8, 122.4, 15.9), "evflownet": ("EVFlowNet", 9.5, 8.91, 364.0, 62.5),
                "e2depth": ("ConvLSTM-UNet (E2Depth)", 18.0, 12.0, 1023.9, 44.1), "yole": ("YOLE", 26.0, 24.6, 58.9, 6.8),
                "delayed_unet": ("Delayed Multires-UNet", 8.1, 6.6, 416.7, 51.9)}


def build(name: str, seed: int = 0) -> nn.Module:
    torch.manual_seed(seed)
    net = NETWORKS[name]().eval()
    for module in net.modules():  # He-scaled weights, small biases
        if isinstance(module, (nn.Conv2d, nn.Linear)):
            nn.init.kaiming_normal_(module.weight, nonlinearity="relu")
            nn.init.normal_(module.bias, std=0.01)
    return net


def weights_in(folder: str | Path | None, name: str) -> Path | None:
    """FOLDER/NAME.pt when it exists (distilled weights), else None (the random ones)."""
    path = Path(folder) / f"{name}.pt" if folder else None
    return path if path is not None and path.is_file() else None


def export(name: str, path: Path, height: int | None = None, width: int | None = None,
           weights: Path | None = None) -> Path:
    """The network at (height, width) (default: its paper size) as an ONNX file (opset 17); `weights`, a
    state dict (tools/distill.py writes them), replaces the random ones."""
    net = build(name)
    if weights is not None:
        net.load_state_dict(torch.load(weights, map_location="cpu", weights_only=True))
    height, width = height or SIZES[name][0], width or SIZES[name][1]
    (input_name, channels), = net.inputs.items()
    args, names, outputs = [torch.zeros(1, channels, height, width)], [input_name], ["output"]
    if isinstance(net, E2Depth):
        for level, shape in enumerate(net.state_shapes(height, width)):
            for kind in ("h", "c"):
                args.append(torch.zeros(shape))
                names.append(f"state_{kind}{level}")
                outputs.append(f"state_{kind}{level}_out")
    path.parent.mkdir(parents=True, exist_ok=True)
    with torch.no_grad():
        torch.onnx.export(net, tuple(args), str(path), input_names=names, output_names=outputs, opset_version=17,
                          dynamo=False)
    return path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evconv.tools.zoo", description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", default=PAPER, help=f"networks: {', '.join(sorted(NETWORKS))} (default: "
                        f"{', '.join(PAPER)})")
    parser.add_argument("--out", default="evconv-zoo", help="folder for NAME.onnx (default evconv-zoo)")
    parser.add_argument("--height", type=int, help="input height (default: the network's paper size)")
    parser.add_argument("--width", type=int, help="input width")
    parser.add_argument("--weights", help="folder of distilled weights, NAME.pt (tools/distill.py); others random")
    args = parser.parse_args(argv)
    for name in args.names:
        if name not in NETWORKS:
            parser.error(f"no network '{name}'; networks: {', '.join(sorted(NETWORKS))}")
        weights = weights_in(args.weights, name)
        path = export(name, Path(args.out) / f"{name}.onnx", args.height, args.width, weights)
        print(f"{path} ({'distilled: ' + str(weights) if weights else 'random weights'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_tool(main))
