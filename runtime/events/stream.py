"""One event array: t in microseconds (int64), x, y, p (1 = ON), and the sensor size."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Events:
    t: np.ndarray  # int64 microseconds, sorted
    x: np.ndarray  # uint16 column
    y: np.ndarray  # uint16 row
    p: np.ndarray  # uint8, 1 = ON (brighter), 0 = OFF
    width: int
    height: int

    def __len__(self) -> int:
        return len(self.t)

    def window(self, t_start: int, t_end: int) -> "Events":
        """The events with t_start <= t < t_end (t is sorted)."""
        lo, hi = np.searchsorted(self.t, [t_start, t_end])
        return self.take(slice(lo, hi))

    def take(self, index) -> "Events":
        """The events picked by a slice or a boolean mask."""
        return Events(self.t[index], self.x[index], self.y[index], self.p[index], self.width, self.height)
