"""Run metrics: the numbers a run is judged by (``summary.json``)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass
class SafetyMonitor:
    """Safety violations and clearance against every obstacle, sampled on the loop's clock.

    A violation is centre distance < vehicle radius + obstacle expanded radius; an
    episode is a run of consecutive violating samples. Clearance is centre distance
    minus both radii (the paper's clearance), its minimum over the run.
    """

    vehicle_radius_m: float
    safety_radii_m: tuple[float, ...]
    collisions: int = 0
    min_clearance_m: float = math.inf
    violation_samples: int = 0  # samples inside at least one obstacle's safety circle
    _inside: list[bool] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._inside = [False] * len(self.safety_radii_m)

    def sample(self, x: float, y: float, obstacles_xy: np.ndarray) -> np.ndarray:
        """Record one sample; returns the clearance to each obstacle (m)."""
        clear = np.empty(len(self.safety_radii_m))
        for i, (ox, oy) in enumerate(obstacles_xy):
            c = math.hypot(x - ox, y - oy) - self.vehicle_radius_m - self.safety_radii_m[i]
            clear[i] = c
            inside = c < 0.0
            if inside and not self._inside[i]:
                self.collisions += 1
            self._inside[i] = inside
            self.min_clearance_m = min(self.min_clearance_m, c)
        self.violation_samples += bool(np.any(clear < 0.0))
        return clear


def stats(values: list[float] | np.ndarray, keys: tuple[str, ...]) -> dict[str, float]:
    """Summary statistics by name (mean, rms, max, median, p95) of a sample; NaN when empty."""
    a = np.asarray(values, dtype=float)
    out = {}
    for k in keys:
        if a.size == 0:
            out[k] = float("nan")
        elif k == "mean":
            out[k] = float(np.mean(a))
        elif k == "rms":
            out[k] = float(np.sqrt(np.mean(a**2)))
        elif k == "max":
            out[k] = float(np.max(a))
        elif k == "median":
            out[k] = float(np.median(a))
        elif k == "p95":
            out[k] = float(np.percentile(a, 95))
        else:
            raise KeyError(k)
    return out
