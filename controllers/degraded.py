"""What the autopilot does when it cannot do what the paper's does: its degraded mode.

The paper's autopilot has two safe stops: more than ``max_failed_solves`` failed solves in a
row, or a pose older than ``pose_timeout_s``, and the fins stop. Among moving obstacles a stopped
vehicle is a target. ``controller.degraded_mode = "avoid"`` keeps it moving instead:

- with no recent pose it dead-reckons: the ESO coasts on its model from the last frame, through
  the inputs the autopilot applied (:class:`DeadReckoner`); the NMPC solves from that state, and
  every track's safety radius grows by what the dead-reckoned position may be off
  (:data:`DEAD_RECKONING_SPEED_ERROR_MPS` times the pose's age);
- after failed solves it applies a short plan of its own (:func:`evasive_wrench`): of a few
  inputs held for 3 s on the paper's model, the one that keeps outside every track's predicted
  safety circle and gets nearest a point ahead on the path.

Nothing here runs in the default mode ("stop"), so a run is the paper's autopilot's, bit for bit.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence

import numpy as np

from controllers.eso import ExtendedStateObserver
from controllers.model import ModelParams, state_derivative_floats

DEGRADED_MODES = ("stop", "avoid")

# How fast the dead-reckoned position may drift from the truth (m/s): the ESO's velocity error
# held over the blackout. Measured on the tuning seeds 3500-3509 (paper_curve_2obs, camera
# blacked out for 10 s at 25-35 s): the largest dead-reckoned position error over the blackout
# divided by its age was 0.024 m/s; 0.03 keeps a margin (docs/results.md, "A degraded mode that
# still avoids").
DEAD_RECKONING_SPEED_ERROR_MPS = 0.03

# The evasive plan (after failed solves), a dynamic-window search (Fox, Burgard and Thrun 1997)
# over inputs held constant: how long each candidate is predicted (s), in steps of (s), the
# surge forces tried (times the force that holds the path's speed) and the yaw moments tried
# (times the largest), and the margin kept from every safety circle (m).
EVASIVE_HORIZON_S = 3.0
EVASIVE_STEP_S = 0.25
EVASIVE_SURGE = (-1.0, -0.5, 0.0, 0.5, 1.0)
EVASIVE_YAW = (-1.0, -0.5, -0.2, 0.0, 0.2, 0.5, 1.0)
EVASIVE_MARGIN_M = 0.3


class DeadReckoner:
    """The ESO carried past its last frame: a copy of the observer coasted on its model to the
    time asked, through the inputs applied meanwhile. The copy is advanced from where it was
    while the observer does not change, so a run of sonar pings in a blackout costs one coast
    each, not one from the last frame; the observer itself is never touched.

    Args:
        eso: the autopilot's observer.
        segments: ``segments(a, b)`` gives the applied inputs over [a, b] (s) as (f_u N,
            f_r N m, duration s) pieces, without forgetting any.
    """

    def __init__(
        self,
        eso: ExtendedStateObserver,
        segments: Callable[[float, float], Sequence[tuple[float, float, float]]],
    ) -> None:
        self._eso, self._segments = eso, segments
        self._copy: ExtendedStateObserver | None = None
        self._version: int | None = None
        self._t = -math.inf

    def at(self, t: float, t_eso: float, version: int) -> ExtendedStateObserver:
        """The observer coasted to t (s), from its state at t_eso (s); ``version`` counts the
        observer's changes (a new frame: a new copy)."""
        if self._copy is None or self._version != version or t < self._t:
            self._copy, self._version, self._t = copy.copy(self._eso), version, t_eso
        if t > self._t:
            for f_u, f_r, d in self._segments(self._t, t):
                self._copy.coast(f_u, f_r, d)
            self._t = t
        return self._copy


def dead_reckoning_growth_m(pose_age_s: float) -> float:
    """How far the dead-reckoned position may be off after ``pose_age_s`` s without a pose (m),
    added to every track's safety radius."""
    return DEAD_RECKONING_SPEED_ERROR_MPS * max(pose_age_s, 0.0)


def evasive_wrench(
    state: np.ndarray,
    obstacles: np.ndarray,
    target_xy: tuple[float, float],
    model: ModelParams,
    speed_mps: float,
    max_force_n: float,
    max_moment_nm: float,
    disturbance: Sequence[float] = (0.0, 0.0, 0.0),
) -> tuple[float, float]:
    """The evasive plan's input [f_u N, f_r N m] from the believed state [x, y, psi, u, v, r],
    the tracks the NMPC would take (rows [x m, y m, vx m/s, vy m/s, r_th m]) and the disturbance
    estimate [N, N, N m].

    Every pair of a surge force (:data:`EVASIVE_SURGE` times the force that holds ``speed_mps``
    against the model's damping) and a yaw moment (:data:`EVASIVE_YAW` times
    ``max_moment_nm``) is held for :data:`EVASIVE_HORIZON_S` on the paper's model (RK4), each
    track moving on at its velocity. A candidate is safe when it stays
    :data:`EVASIVE_MARGIN_M` outside every safety circle r_th; of the safe ones the one that
    comes nearest ``target_xy`` (m, a point ahead on the path) wins; with none safe, the one
    that keeps farthest out. Ties go to the smaller input (the order of the lists).
    """
    x0 = [float(c) for c in state]
    tracks = np.asarray(obstacles, dtype=float).reshape(-1, 5)
    d = tuple(float(c) for c in disturbance)
    cruise = model.d11 * speed_mps
    n = max(1, round(EVASIVE_HORIZON_S / EVASIVE_STEP_S))
    h = EVASIVE_STEP_S
    best_key, best = None, (0.0, 0.0)
    for a in sorted(EVASIVE_SURGE, key=abs):
        for b in sorted(EVASIVE_YAW, key=abs):
            tau = (min(max(a * cruise, -max_force_n), max_force_n), b * max_moment_nm)
            s, least = x0, math.inf
            for k in range(1, n + 1):
                # One RK4 step in plain floats: 24 us against 53 us for controllers.model.rk4_step
                # on arrays (420 steps a cycle, measured with timeit).
                k1 = state_derivative_floats(s, tau, d, model)
                k2 = state_derivative_floats(
                    [a_ + h / 2 * b_ for a_, b_ in zip(s, k1, strict=True)], tau, d, model
                )
                k3 = state_derivative_floats(
                    [a_ + h / 2 * b_ for a_, b_ in zip(s, k2, strict=True)], tau, d, model
                )
                k4 = state_derivative_floats(
                    [a_ + h * b_ for a_, b_ in zip(s, k3, strict=True)], tau, d, model
                )
                s = [
                    a_ + h / 6 * (p1 + 2 * p2 + 2 * p3 + p4)
                    for a_, p1, p2, p3, p4 in zip(s, k1, k2, k3, k4, strict=True)
                ]
                for ox, oy, vx, vy, r_th in tracks:
                    t = k * EVASIVE_STEP_S
                    gap = math.hypot(s[0] - ox - t * vx, s[1] - oy - t * vy) - r_th
                    least = min(least, gap)
            to_go = math.hypot(target_xy[0] - s[0], target_xy[1] - s[1])
            safe = least >= EVASIVE_MARGIN_M
            key = (safe, -to_go if safe else least)
            if best_key is None or key > best_key:
                best_key, best = key, tau
    return best
