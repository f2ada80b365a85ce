"""Ideal sensors: truth plus Gaussian noise on the instruments' clocks.

They stand in for the rendered camera and the scanning sonar behind the same
interfaces: the camera reports a pose, the sonar reports obstacle positions
once per scan.
"""

from __future__ import annotations

import math

import numpy as np


class IdealPoseCamera:
    """Overhead camera: pose = truth + N(0, std^2) per axis, one measurement per frame."""

    def __init__(self, noise_std: tuple[float, float, float], rng: np.random.Generator) -> None:
        self.noise_std = np.asarray(noise_std, dtype=float)
        self._rng = rng
        self.frames = 0

    def measure(self, x: float, y: float, psi: float) -> np.ndarray:
        """[x m, y m, psi rad] measured from the true pose."""
        self.frames += 1
        return np.array([x, y, psi]) + self._rng.normal(0.0, 1.0, 3) * self.noise_std


class IdealSonar:
    """Obstacle sonar: every obstacle within range, position + N(0, std^2) per axis, per scan."""

    def __init__(self, noise_std_m: float, range_m: float, rng: np.random.Generator) -> None:
        self.noise_std_m = noise_std_m
        self.range_m = range_m
        self._rng = rng
        self.scans = 0
        self.detections = 0

    def scan(
        self, vehicle_xy: tuple[float, float], obstacles_xy: np.ndarray
    ) -> dict[int, tuple[float, float]]:
        """{obstacle index: measured (x, y) m} for the obstacles within range."""
        self.scans += 1
        out = {}
        for i, (ox, oy) in enumerate(obstacles_xy):
            noise = self._rng.normal(0.0, self.noise_std_m, 2)  # drawn for every obstacle: stable streams
            if math.hypot(ox - vehicle_xy[0], oy - vehicle_xy[1]) <= self.range_m:
                out[i] = (float(ox + noise[0]), float(oy + noise[1]))
        self.detections += len(out)
        return out
