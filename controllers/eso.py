"""The paper's three extended state observers (docs/method.md §4, the paper's eq. 10-13).

Each channel is a third-order observer with a bounded tanh correction (the paper's
replacement for ADRC's fal()). With e the estimation error of the measured quantity:

    yaw    psi_hat_dot  = r_hat - l1 tanh(lam e_psi)
           r_hat_dot    = a_r - l2 tanh(lam e_psi) + (m11 - m22)/m33 u_hat v_hat - d33/m33 r_hat
                          + b0 f_r/m33
           a_r_dot      = -l3 tanh(lam e_psi)
    surge  zeta_hat_dot = u_hat - l4 tanh(lam e_zeta)
           u_hat_dot    = a_u - l5 tanh(lam e_zeta) + m22/m11 v_hat r_hat - d11/m11 u_hat + b1 f_u/m11
           a_u_dot      = -l6 tanh(lam e_zeta)
    sway   chi_hat_dot  = v_hat - l7 tanh(lam e_chi)
           v_hat_dot    = a_v - l8 tanh(lam e_chi) - m11/m22 u_hat r_hat - d22/m22 v_hat
           a_v_dot      = -l9 tanh(lam e_chi)

zeta and chi are the body-frame displacements (integrals of u and v), built here from
the measured world-frame position increments. The extended states a_u, a_v, a_r are
accelerations (m/s^2, m/s^2, rad/s^2): the paper calls them tau_d but adds them to the
velocity derivative directly. ``disturbance_force`` converts them to the forces the
NMPC model takes (force = mass x acceleration).

What to expect: the model terms use the observer's own velocity estimates, so a channel's error
dynamics carry its damping k = d/m and, linearised, a_hat / a = l3 / (s^3 + (l1 + k) s^2 + (l2 + k l1) s
+ l3) (gains times lam). With the printed yaw gains (k = 2.7 1/s) that is a lag of 0.645 rad at the
paper's 0.09 rad/s disturbance, which also leaves r_hat about 0.03 rad/s off; through the sway term
-m11/m22 u_hat r_hat that error is as large as the paper's sway disturbance at 0.2 m/s cruise. Doubling
the bandwidths (EsoGains.bandwidth(2.4, 1.6, 1.6)) cuts both by about three.

Only NumPy is used: this runs unchanged on the vehicle.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from controllers.model import ModelParams

_TWO_PI = 2.0 * math.pi


def _wrap(a: float) -> float:
    """Wrap an angle (rad) to (-pi, pi]."""
    return math.pi - (math.pi - a) % _TWO_PI


@dataclass(frozen=True)
class EsoGains:
    """Observer gains l1..l9 (yaw l1-l3, surge l4-l6, sway l7-l9), tanh slope and input gains.

    The correction terms are l_i tanh(lam e), so for small errors the effective linear gains are
    lam * l_i; l1/l4/l7 are in 1/s, l2/l5/l8 in 1/s^2 and l3/l6/l9 in 1/s^3 when lam = 1.
    """

    l: tuple[float, ...]  # noqa: E741 -- the paper's symbol; l1..l9
    lam: float = 1.0  # tanh slope lambda, 1/(unit of the error): 1/rad for yaw, 1/m for surge and sway
    b0: float = 1.0  # compensation factor on the yaw moment f_r (dimensionless)
    b1: float = 1.0  # compensation factor on the surge force f_u (dimensionless)

    def __post_init__(self) -> None:
        if len(self.l) != 9:
            raise ValueError(f"EsoGains.l needs 9 gains l1..l9, got {len(self.l)}")
        if not all(math.isfinite(g) and g > 0.0 for g in self.l):
            raise ValueError(f"EsoGains.l must be positive and finite, got {self.l}")
        if not (math.isfinite(self.lam) and self.lam > 0.0):
            raise ValueError(f"EsoGains.lam must be positive, got {self.lam}")
        # Normalise to a tuple of floats so equal gains compare and hash equal.
        object.__setattr__(self, "l", tuple(float(g) for g in self.l))

    @classmethod
    def printed(cls, lam: float = 1.0, b0: float = 1.0, b1: float = 1.0) -> EsoGains:
        """The gains as printed in the paper (l6 = 1.516 and l9 = 0.528 look like typos of 0.512)."""
        return cls((3.6, 4.32, 1.728, 2.4, 1.92, 1.516, 2.4, 1.92, 0.528), lam=lam, b0=b0, b1=b1)

    @classmethod
    def bandwidth(
        cls,
        w_yaw: float = 1.2,
        w_surge: float = 0.8,
        w_sway: float = 0.8,
        lam: float = 1.0,
        b0: float = 1.0,
        b1: float = 1.0,
    ) -> EsoGains:
        """Bandwidth gains (3w, 3w^2, w^3) per channel, w in rad/s.

        With lam = 1 this puts the three poles of a channel's correction loop at -w (linearised, and
        leaving out the model's damping term, which adds lag: see the module docstring). The defaults
        reproduce the paper's printed yaw, surge and sway gains except its l6, l9.
        """
        gains: list[float] = []
        for w in (w_yaw, w_surge, w_sway):
            gains += [3.0 * w, 3.0 * w**2, w**3]
        return cls(tuple(gains), lam=lam, b0=b0, b1=b1)


class ExtendedStateObserver:
    """Yaw, surge and sway ESOs fed with pose measurements (x, y, psi) and the applied input.

    Call ``reset`` with the first measurement (or just ``update``: the first ``update`` before
    any ``reset`` initialises the observer from its measurement), then ``update`` once per
    measurement, or ``coast`` for an interval with no measurement (lost frame).
    """

    def __init__(self, params: ModelParams, gains: EsoGains, max_step_s: float = 0.005) -> None:
        """``params``: the model (masses kg, kg m^2; damping N s/m, N m s/rad). ``max_step_s``: the
        longest explicit Euler sub-step (s); the observer poles are a few rad/s at most (under 6 rad/s
        with doubled yaw bandwidth), so 5 ms is far inside Euler's stability region."""
        if not (math.isfinite(max_step_s) and max_step_s > 0.0):
            raise ValueError(f"max_step_s must be positive, got {max_step_s}")
        self._p = params
        self._g = gains
        self._h_max = float(max_step_s)
        self._initialised = False
        self.reset(0.0, 0.0, 0.0)
        self._initialised = False

    # ------------------------------------------------------------------ state handling

    def reset(self, x: float, y: float, psi: float) -> None:
        """Start from a pose measurement (m, m, rad): velocities and disturbances 0, pose = measurement."""
        # Last measurement; the body-frame displacements are counted from it, so the
        # accumulated zeta, chi never grow without bound (only the estimate's offset is kept).
        self._x_m, self._y_m, self._psi_m = float(x), float(y), _wrap(float(psi))
        self._t_since = 0.0  # s since the last measurement (> 0 only while coasting)
        # Observer states. _zeta_rel, _chi_rel are zeta_hat - zeta and chi_hat - chi with zeta, chi
        # taken at the last measurement (m): right after an update they are the estimation errors.
        self._psi_hat = self._psi_m
        self._zeta_rel = 0.0
        self._chi_rel = 0.0
        self._u = 0.0
        self._v = 0.0
        self._r = 0.0
        self._a_u = 0.0
        self._a_v = 0.0
        self._a_r = 0.0
        self._initialised = True

    def update(self, x: float, y: float, psi: float, f_u: float, f_r: float, dt: float) -> None:
        """Take a pose measurement (m, m, rad) made ``dt`` s after the previous one (or, after
        ``coast`` calls, ``dt`` s after the coasting ended), with the input f_u (N), f_r (N m) applied
        over that interval, and integrate the observers up to its time."""
        self.update_segments(x, y, psi, ((f_u, f_r, dt),))

    def update_segments(
        self, x: float, y: float, psi: float, segments: Sequence[tuple[float, float, float]]
    ) -> None:
        """``update`` for an interval over which the input changed: ``segments`` are the
        consecutive (f_u N, f_r N m, duration s) pieces from the previous measurement (or the end
        of coasting) to this one, e.g. a control cycle that fell between two camera frames."""
        if not self._initialised:
            self.reset(x, y, psi)
            return
        segments = [(float(a), float(b), float(d)) for a, b, d in segments if d > 0.0]
        dt = sum(d for _, _, d in segments)
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"update needs dt > 0, got {dt}")
        psi_new = _wrap(float(psi))
        dpsi = _wrap(psi_new - self._psi_m)  # shortest turn between the two measurements
        # Rotate the world increment into the body frame at the mean heading: the chord of a turn
        # at constant rate points along the mid-interval heading, so this is second-order accurate.
        psi_mid = self._psi_m + 0.5 * dpsi
        c, s = math.cos(psi_mid), math.sin(psi_mid)
        dx, dy = float(x) - self._x_m, float(y) - self._y_m
        dzeta = c * dx + s * dy
        dchi = -s * dx + c * dy
        # The measurements are known only at the two sample instants; between them the sub-steps see
        # them interpolated linearly (first-order hold) over the whole span since the last measurement,
        # which includes any coasting.
        span = self._t_since + dt
        rates = (dpsi / span, dzeta / span, dchi / span)
        for f_u, f_r, d in segments:
            self._integrate(f_u, f_r, d, meas=rates)
            self._t_since += d  # where the next segment starts on the interpolated measurement
        # Re-base on the new measurement: keep only the estimate's offset from it.
        self._zeta_rel -= dzeta
        self._chi_rel -= dchi
        self._x_m, self._y_m, self._psi_m = float(x), float(y), psi_new
        self._t_since = 0.0

    def coast(self, f_u: float, f_r: float, dt: float) -> None:
        """Integrate over ``dt`` s with no measurement (lost frame): model part only, no correction.

        The disturbance estimates are held; pose and velocities follow the model under f_u (N),
        f_r (N m) and the held disturbance estimates.
        """
        if not (math.isfinite(dt) and dt >= 0.0):
            raise ValueError(f"coast needs dt >= 0, got {dt}")
        if not self._initialised or dt == 0.0:
            return
        self._integrate(f_u, f_r, dt, meas=None)
        self._t_since += dt

    def _integrate(self, f_u: float, f_r: float, dt: float, meas: tuple[float, float, float] | None) -> None:
        """Explicit Euler sub-steps over dt; ``meas`` = rates (rad/s, m/s, m/s) of the linearly
        interpolated measured heading, zeta and chi since the last measurement, or None to coast."""
        p, g = self._p, self._g
        l1, l2, l3, l4, l5, l6, l7, l8, l9 = g.l
        lam = g.lam
        n = max(1, math.ceil(dt / self._h_max - 1e-9))
        h = dt / n
        # Input terms are constant over the interval (zero-order hold of the applied input).
        in_r = g.b0 * f_r / p.m33
        in_u = g.b1 * f_u / p.m11
        psi_hat, zeta, chi = self._psi_hat, self._zeta_rel, self._chi_rel
        u, v, r, a_u, a_v, a_r = self._u, self._v, self._r, self._a_u, self._a_v, self._a_r
        tau = self._t_since  # time since the last measurement at the start of the sub-step
        # The model's coefficients, evaluated once: the same products in the same order as
        # written out per sub-step (bit for bit), without the attribute look-ups.
        c_uv = (p.m11 - p.m22) / p.m33
        c_r = p.d33 / p.m33
        c_vr = p.m22 / p.m11
        c_u = p.d11 / p.m11
        c_ur = p.m11 / p.m22
        c_v = p.d22 / p.m22
        psi_m = self._psi_m
        if meas is not None:
            rate_psi, rate_zeta, rate_chi = meas
        tanh = math.tanh
        pi, two_pi = math.pi, _TWO_PI  # _wrap written out: a call per sub-step costs more than it
        for _ in range(n):
            if meas is None:
                k_psi = k_zeta = k_chi = 0.0
            else:
                # Errors against the interpolated measurement; the heading error is wrapped so a
                # measurement jumping from +pi to -pi is a small error, not a 2 pi kick.
                e_psi = pi - (pi - (psi_hat - (psi_m + rate_psi * tau))) % two_pi
                e_zeta = zeta - rate_zeta * tau
                e_chi = chi - rate_chi * tau
                k_psi = tanh(lam * e_psi)
                k_zeta = tanh(lam * e_zeta)
                k_chi = tanh(lam * e_chi)
            # Model terms use the observer's own velocity estimates (the vehicle measures pose only).
            psi_dot = r - l1 * k_psi
            r_dot = a_r - l2 * k_psi + c_uv * u * v - c_r * r + in_r
            a_r_dot = -l3 * k_psi
            zeta_dot = u - l4 * k_zeta
            u_dot = a_u - l5 * k_zeta + c_vr * v * r - c_u * u + in_u
            a_u_dot = -l6 * k_zeta
            chi_dot = v - l7 * k_chi
            v_dot = a_v - l8 * k_chi - c_ur * u * r - c_v * v
            a_v_dot = -l9 * k_chi
            psi_hat += h * psi_dot
            zeta += h * zeta_dot
            chi += h * chi_dot
            u += h * u_dot
            v += h * v_dot
            r += h * r_dot
            a_u += h * a_u_dot
            a_v += h * a_v_dot
            a_r += h * a_r_dot
            tau += h
        self._psi_hat = _wrap(psi_hat)
        self._zeta_rel, self._chi_rel = zeta, chi
        self._u, self._v, self._r = u, v, r
        self._a_u, self._a_v, self._a_r = a_u, a_v, a_r

    # ------------------------------------------------------------------ outputs

    @property
    def velocity(self) -> np.ndarray:
        """[u_hat, v_hat, r_hat] (m/s, m/s, rad/s), body frame."""
        return np.array([self._u, self._v, self._r])

    @property
    def disturbance_accel(self) -> np.ndarray:
        """[surge, sway, yaw] extended states (m/s^2, m/s^2, rad/s^2), as the paper's observers give them.

        With b0, b1 != 1 these also absorb the unmodelled part (1 - b) of the input.
        """
        return np.array([self._a_u, self._a_v, self._a_r])

    @property
    def disturbance_force(self) -> np.ndarray:
        """The extended states as the NMPC model's tau_d: [m11 a_u, m22 a_v, m33 a_r] (N, N, N m)."""
        p = self._p
        return np.array([p.m11 * self._a_u, p.m22 * self._a_v, p.m33 * self._a_r])

    @property
    def pose(self) -> np.ndarray:
        """[x_hat, y_hat, psi_hat] (m, m, rad; psi in (-pi, pi]): the observer's filtered pose.

        x_hat, y_hat = last measured position + the zeta/chi offsets rotated back to the world frame
        (after coasting the offsets also hold the predicted displacement, so this is the prediction).
        """
        # Rotate at the mean of the measured and estimated heading, mirroring how the increments
        # were rotated into the body frame (they differ only while coasting).
        psi_rot = self._psi_m + 0.5 * _wrap(self._psi_hat - self._psi_m)
        c, s = math.cos(psi_rot), math.sin(psi_rot)
        x_hat = self._x_m + c * self._zeta_rel - s * self._chi_rel
        y_hat = self._y_m + s * self._zeta_rel + c * self._chi_rel
        return np.array([x_hat, y_hat, self._psi_hat])
