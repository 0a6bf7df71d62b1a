"""Per-step outputs as pictures: grey images for 1-channel maps, a colour wheel for 2-channel flow."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..validation import channels_last


def image_like(shape: tuple) -> bool:
    """One image of 1 to 3 channels and a real picture size: N x C x H x W, or channels last (N x H x W x C)."""
    if len(shape) != 4 or shape[0] != 1:
        return False
    return min(shape[1:3]) >= 8 if channels_last(shape) else shape[1] in (1, 2, 3) and min(shape[2:]) >= 8


def flow_to_rgb(flow: np.ndarray, max_magnitude: float) -> np.ndarray:
    """(2, H, W) flow -> (H, W, 3): hue is the direction, brightness the magnitude (a colour wheel)."""
    from matplotlib.colors import hsv_to_rgb

    u, v = flow
    hue = (np.arctan2(v, u) / (2 * np.pi)) % 1.0
    value = np.clip(np.hypot(u, v) / max(max_magnitude, 1e-12), 0, 1)
    return hsv_to_rgb(np.stack([hue, np.ones_like(hue), value], axis=-1))


def to_rgb(frame: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(C, H, W) -> (H, W, 3) in [0, 1]; lo/hi span the value range over the whole run (no flicker)."""
    if frame.shape[0] == 2:
        return flow_to_rgb(frame, hi)
    scaled = np.clip((frame - lo) / max(hi - lo, 1e-12), 0, 1)
    return np.repeat(scaled, 3, axis=0).transpose(1, 2, 0) if frame.shape[0] == 1 else scaled.transpose(1, 2, 0)


def write_frames(name: str, frames: np.ndarray, directory: Path) -> list[str]:
    """frames: (steps, 1, C, H, W) of one output, or (steps, 1, H, W, C) -> DIRECTORY/NAME_00000.png per step."""
    import matplotlib.pyplot as plt

    frames = np.moveaxis(frames[:, 0], -1, 1) if channels_last(frames.shape[1:]) else frames[:, 0]
    if frames.shape[1] == 2:
        lo, hi = 0.0, float(np.percentile(np.hypot(frames[:, 0], frames[:, 1]), 99))
    else:
        lo, hi = (float(v) for v in np.percentile(frames, [1, 99]))
    directory.mkdir(parents=True, exist_ok=True)
    safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in name)
    paths = []
    for step, frame in enumerate(frames):
        path = directory / f"{safe}_{step:05d}.png"
        plt.imsave(path, to_rgb(frame, lo, hi))
        paths.append(str(path))
    return paths
