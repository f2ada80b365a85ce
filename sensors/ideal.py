"""Ideal sensors: truth plus Gaussian noise on the instruments' clocks.

They stand in for the rendered camera and the scanning sonar behind the same
interfaces: the camera reports a pose, the sonar reports obstacle positions
once per scan.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable

import numpy as np

from sensors.measurements import PoseMeasurement

NOISE_BLOCK = 256  # frames of pose noise drawn at once


class IdealPoseCamera:
    """Overhead camera: pose = truth + N(0, std^2) per axis, one measurement per frame.

    The same clock interface as the rendered camera (sensors/camera.py): ``capture(t)`` takes a
    frame of the true pose given by ``pose_fn``; ``deliver(t)`` hands out the frames whose
    latency has passed.
    """

    def __init__(
        self,
        noise_std: tuple[float, float, float],
        rng: np.random.Generator,
        pose_fn: Callable[[], np.ndarray] | None = None,
        latency_s: float = 0.0,
    ) -> None:
        self.noise_std = np.asarray(noise_std, dtype=float)
        self._rng = rng
        # Standard normals drawn a block at a time: the generator's stream is the same numbers
        # in the same order as three per frame (tests/test_ideal_sensors.py), at a fraction of the
        # per-call cost of 50 small draws a simulated second.
        self._block = np.empty((0, 3))
        self._next = 0
        self._pose_fn = pose_fn
        self.latency_s = latency_s
        self._pending: deque[PoseMeasurement] = deque()
        self.frames = 0
        self.detections = 0
        self.misses = 0  # an ideal camera never misses

    def measure(self, x: float, y: float, psi: float) -> np.ndarray:
        """[x m, y m, psi rad] measured from the true pose."""
        self.frames += 1
        self.detections += 1
        if self._next == len(self._block):
            self._block, self._next = self._rng.standard_normal((NOISE_BLOCK, 3)), 0
        z = self._block[self._next]
        self._next += 1
        return np.array([x, y, psi]) + z * self.noise_std

    def measure_now(self) -> np.ndarray:
        """A measurement of the current true pose (needs pose_fn)."""
        if self._pose_fn is None:
            raise ValueError("IdealPoseCamera.measure_now needs the pose_fn given at construction")
        return self.measure(*self._pose_fn()[:3])

    def capture(self, t: float, truth: np.ndarray | None = None) -> None:
        """Take a frame at time t (s) of the true pose ``truth`` ([x, y, psi, ...]; default
        ``pose_fn()``, the pose now); delivered latency_s later."""
        pose = self.measure_now() if truth is None else self.measure(truth[0], truth[1], truth[2])
        self._pending.append(PoseMeasurement(t, t + self.latency_s, pose))

    @property
    def next_delivery_s(self) -> float:
        """When the oldest frame not yet delivered is due (s); inf when none is pending."""
        return self._pending[0].t_deliver if self._pending else math.inf

    def deliver(self, t: float) -> list[PoseMeasurement]:
        """The frames whose delivery time has come by t (s), oldest first."""
        out = []
        while self._pending and self._pending[0].t_deliver <= t + 1e-9:
            out.append(self._pending.popleft())
        return out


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
