"""Kinematic obstacle motion (docs/method.md §5, §12.11-§12.12).

An obstacle rests at its start until the vehicle's centre comes within its
activation distance. From then on it moves with a piecewise-constant velocity

    v_k = v0 + w_k,   w_k ~ N(0, sigma^2 I),   redrawn every noise_interval_s,

so within each interval p(t) = p(t_k) + (v0 + w_k)(t - t_k), the paper's
p(t) = p(t0) + (v(t0) + w0)(t - t0). The twin writes the position into the
obstacle's mocap body every physics step, so MuJoCo sees it move and reports
its contacts.
"""

from __future__ import annotations

import math

import numpy as np

from twin.scenario import ObstacleConfig


class MovingObstacle:
    """One obstacle's motion, with its own random generator."""

    def __init__(self, cfg: ObstacleConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self._rng = rng
        self.reset()

    def reset(self) -> None:
        """Back to rest at the start position, inactive (unless activation is infinite)."""
        self.active = False
        self.activated_at: float | None = None
        self._seg_t0 = 0.0
        self._seg_p0 = (float(self.cfg.position_m[0]), float(self.cfg.position_m[1]))
        self._vel = (0.0, 0.0)
        self.position = self._seg_p0
        if math.isinf(self.cfg.activation_distance_m):
            self._activate(0.0)

    def _draw_velocity(self) -> tuple[float, float]:
        w = (
            self._rng.normal(0.0, self.cfg.noise_std_mps, size=2)
            if self.cfg.noise_std_mps > 0
            else (0.0, 0.0)
        )
        return (self.cfg.velocity_mps[0] + float(w[0]), self.cfg.velocity_mps[1] + float(w[1]))

    def _activate(self, t: float) -> None:
        self.active = True
        self.activated_at = t
        self._seg_t0 = t
        self._seg_p0 = self.position
        self._vel = self._draw_velocity()

    @property
    def velocity(self) -> tuple[float, float]:
        """Current velocity (m/s, world); zero until active."""
        return self._vel

    def update(self, t: float, vehicle_x: float, vehicle_y: float) -> tuple[float, float]:
        """Advance to time t (s) given the vehicle's position (m); returns the position (m)."""
        if not self.active:
            px, py = self.position
            if math.hypot(vehicle_x - px, vehicle_y - py) <= self.cfg.activation_distance_m:
                self._activate(t)
            else:
                return self.position
        interval = self.cfg.noise_interval_s
        while t >= self._seg_t0 + interval:
            self._seg_p0 = (
                self._seg_p0[0] + self._vel[0] * interval,
                self._seg_p0[1] + self._vel[1] * interval,
            )
            self._seg_t0 += interval
            self._vel = self._draw_velocity()
        dt = t - self._seg_t0
        self.position = (self._seg_p0[0] + self._vel[0] * dt, self._seg_p0[1] + self._vel[1] * dt)
        return self.position
