"""A small deterministic DVS simulator: moving shapes -> log-intensity threshold crossings.

The project's own default stream: no fixture needed. Each pixel keeps the
log intensity at its last event; whenever the scene's log intensity moves
by the contrast threshold C, the pixel emits one event per crossing (ON if
brighter), with timestamps spread inside the rendering interval.
"""
from __future__ import annotations

import numpy as np

from .stream import Events


def _render(t_s: float, yy, xx, width, height):
    """Log intensity of the scene at time t (seconds): a bright disc and a dark bar crossing a textured background."""
    background = 0.5 + 0.1 * np.sin(xx / 7.0) * np.cos(yy / 5.0)
    cx, cy = width * (0.2 + 0.6 * (0.5 + 0.5 * np.sin(2 * np.pi * 1.5 * t_s))), height * 0.45
    disc = ((xx - cx) ** 2 + (yy - cy) ** 2) < (0.12 * height) ** 2
    bar_x = (t_s * 0.8 * width) % width
    bar = np.abs(xx - bar_x) < 0.04 * width
    image = np.where(disc, 1.0, np.where(bar, 0.1, background))
    return np.log(image + 0.05)


def synthetic_events(width: int = 128, height: int = 96, duration_us: int = 300_000, threshold: float = 0.2,
                     render_step_us: int = 250, noise_rate_hz: float = 0.5, seed: int = 0) -> Events:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
    reference = _render(0.0, yy, xx, width, height)
    chunks = []
    for t in range(render_step_us, duration_us + 1, render_step_us):
        delta = _render(t / 1e6, yy, xx, width, height) - reference
        crossings = np.floor(np.abs(delta) / threshold).astype(np.int64)
        ys, xs = np.nonzero(crossings)
        if len(ys):
            n = crossings[ys, xs]
            ys, xs = np.repeat(ys, n), np.repeat(xs, n)
            on = delta[ys, xs] > 0
            reference[ys, xs] += np.where(on, 1, -1) * threshold
            ts = t - render_step_us + rng.integers(0, render_step_us, len(ys))
            chunks.append((ts, xs, ys, on))
        noisy = rng.random((height, width)) < noise_rate_hz * render_step_us / 1e6
        ny, nx = np.nonzero(noisy)
        chunks.append((t - rng.integers(0, render_step_us, len(ny)), nx, ny, rng.random(len(ny)) < 0.5))
    t = np.concatenate([c[0] for c in chunks])
    order = np.argsort(t, kind="stable")
    pick = lambda i: np.concatenate([c[i] for c in chunks])[order]  # noqa: E731
    return Events(t[order].astype(np.int64), pick(1).astype(np.uint16), pick(2).astype(np.uint16),
                  pick(3).astype(np.uint8), width, height)
