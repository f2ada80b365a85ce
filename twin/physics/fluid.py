"""The fluid-force model the twin applies every physics step.

The paper's 3-DOF model (docs/method.md §2; Fossen's notation) is

    M nu_dot + C(nu) nu + D nu = tau + tau_d,   M = M_RB + M_A

MuJoCo integrates the rigid body (M_RB and its Coriolis terms) exactly. The
added mass M_A = diag(a11, a22, a66) is split in two:

* its isotropic part (a_iso = min(a11, a22) on both slides, a66 on the yaw
  hinge) is joint armature, set by :mod:`twin.physics.world`: exact and implicit;
* the anisotropic remainder (here the sway added mass m22 - m11 = 3.8 kg) is
  a force -M_A' nu_r_dot - C_A'(nu_r) nu_r computed from the previous step's
  acceleration, written to ``qfrc_applied`` with the damping -D nu_r, the
  Munk moment, the current and the disturbance.

nu_r = nu - nu_c is the velocity relative to the water (uniform current
nu_c). With no current this is exactly the paper's model: the remainder,
together with the rigid-body terms, yields C(nu) of docs/method.md §2.
A runtime offset (Current.set_offset, Twin.set_current_offset) adds to nu_c
as a step: to the current's velocity, not to its time derivative.
MuJoCo's own fluid model stays off so that nothing is counted twice.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from twin.scenario import CurrentConfig, DisturbanceConfig, VehicleConfig

# Number of sinusoids that make up the band-limited random disturbance: enough
# for a Gaussian-looking amplitude distribution, few enough to cost ~2 us a step.
_RANDOM_COMPONENTS = 24


class Disturbance:
    """tau_d(t) in the body frame (N, N, N m): the paper's sinusoids plus a band-limited random part.

    The random part is a sum of sinusoids with random frequencies uniform in
    (0, bandwidth] and random phases, scaled to the configured standard
    deviation: smooth, stationary and evaluable at any time, so an ODE
    reference can integrate exactly the same function.
    """

    def __init__(self, cfg: DisturbanceConfig, rng: np.random.Generator) -> None:
        self.enabled = cfg.enabled
        self._amp = tuple(cfg.amplitude) if cfg.enabled else (0.0, 0.0, 0.0)
        self._w = tuple(cfg.frequency_rad_s)
        self._phase = tuple(cfg.phase_rad)
        std = np.asarray(cfg.random_std, dtype=float)
        # Always draw, so that switching the random part on or off never shifts other draws.
        self._rw = rng.uniform(0.0, 2.0 * math.pi * cfg.random_bandwidth_hz, size=(3, _RANDOM_COMPONENTS))
        self._rphase = rng.uniform(0.0, 2.0 * math.pi, size=(3, _RANDOM_COMPONENTS))
        self._ramp = std[:, None] * math.sqrt(2.0 / _RANDOM_COMPONENTS) * np.ones((1, _RANDOM_COMPONENTS))
        self._random = cfg.enabled and bool(np.any(std > 0.0))

    def __call__(self, t: float) -> tuple[float, float, float]:
        """tau_d = (tau_du N, tau_dv N, tau_dr N m) at time t (s)."""
        a, w, p = self._amp, self._w, self._phase
        du = a[0] * math.sin(w[0] * t + p[0])
        dv = a[1] * math.sin(w[1] * t + p[1])
        dr = a[2] * math.sin(w[2] * t + p[2])
        if self._random:
            extra = np.sum(self._ramp * np.sin(self._rw * t + self._rphase), axis=1)
            du += float(extra[0])
            dv += float(extra[1])
            dr += float(extra[2])
        return du, dv, dr


class Current:
    """Uniform water current in the world frame: v_c(t) = v0 + A sin(2 pi t / T) + offset (m/s).

    The offset (:meth:`set_offset`, zero at construction) is a runtime step, a "current step /
    gust" fault: it adds to the velocity, not to the time derivative (no Froude-Krylov impulse).
    The native plugin holds it in its state (twin.physics.native.set_current_offset) and adds it the same
    way. ``still`` describes the configured current alone (v0 = A = 0).
    """

    def __init__(self, cfg: CurrentConfig) -> None:
        self._v0 = tuple(cfg.velocity_mps)
        self._amp = tuple(cfg.amplitude_mps)
        self.period_s = float(cfg.period_s)  # what the native plugin takes (twin.physics.native.fluid_config)
        self._w = 2.0 * math.pi / cfg.period_s
        self.still = all(v == 0.0 for v in (*self._v0, *self._amp))
        self._offset = (0.0, 0.0)
        self._offset_on = False

    @property
    def offset(self) -> tuple[float, float]:
        """The current offset (vx, vy) (m/s, world frame) added to v_c(t)."""
        return self._offset

    def set_offset(self, vx: float, vy: float) -> None:
        """Add (vx, vy) (m/s, world frame) to the current's velocity from now on, replacing any
        earlier offset; (0, 0) removes it.

        Raises:
            ValueError: vx or vy is not finite.
        """
        vx, vy = float(vx), float(vy)
        if not (math.isfinite(vx) and math.isfinite(vy)):
            raise ValueError(f"Current.set_offset: vx = {vx}, vy = {vy}: must be finite")
        self._offset = (vx, vy)
        # As fluid.cc: while both are 0 nothing is added, so the velocity is bit-identical to none.
        self._offset_on = vx != 0.0 or vy != 0.0

    def __call__(self, t: float) -> tuple[float, float, float, float]:
        """(vx, vy, ax, ay): current velocity (m/s) and its time derivative (m/s^2), world frame."""
        if self.still:
            if self._offset_on:  # 0.0 + offset, as fluid.cc (a -0.0 component becomes 0.0)
                return 0.0 + self._offset[0], 0.0 + self._offset[1], 0.0, 0.0
            return 0.0, 0.0, 0.0, 0.0
        s, c = math.sin(self._w * t), math.cos(self._w * t)
        vx = self._v0[0] + self._amp[0] * s
        vy = self._v0[1] + self._amp[1] * s
        if self._offset_on:  # a step in the velocity only: the derivative stays the current's
            vx += self._offset[0]
            vy += self._offset[1]
        return vx, vy, self._amp[0] * self._w * c, self._amp[1] * self._w * c


@dataclass(frozen=True)
class AddedMassSplit:
    """How the paper's inertias are split between MuJoCo and :class:`FluidModel`.

    rigid_mass and rigid_izz come from the compiled model's bodies (kg, kg m^2).
    """

    rigid_mass: float
    rigid_izz: float
    a11: float  # surge added mass (kg)
    a22: float  # sway added mass (kg)
    a66: float  # yaw added inertia (kg m^2), all of it joint armature
    a_iso: float  # isotropic planar added mass (kg): armature of both slides

    @classmethod
    def from_vehicle(cls, v: VehicleConfig, rigid_mass: float, rigid_izz: float) -> AddedMassSplit:
        a11, a22 = v.m11 - rigid_mass, v.m22 - rigid_mass
        return cls(rigid_mass, rigid_izz, a11, a22, v.m33 - rigid_izz, min(a11, a22))


class FluidModel:
    """Generalized fluid forces on the planar root joints (x slide, y slide, yaw hinge)."""

    def __init__(
        self,
        vehicle: VehicleConfig,
        split: AddedMassSplit,
        current: Current,
        disturbance: Disturbance,
    ) -> None:
        self.d11, self.d22, self.d33 = vehicle.d11, vehicle.d22, vehicle.d33
        self.a11r = split.a11 - split.a_iso  # remainders, applied as forces
        self.a22r = split.a22 - split.a_iso
        self.a_iso = split.a_iso
        self.munk = split.a22 - split.a11  # (m22 - m11): Munk moment coefficient (kg)
        self.current = current
        self.disturbance = disturbance

    def world_force(
        self,
        t: float,
        psi: float,
        xd: float,
        yd: float,
        r: float,
        xdd: float,
        ydd: float,
        f_u: float = 0.0,
        f_r: float = 0.0,
    ) -> tuple[float, float, float]:
        """(F_x N, F_y N, M_z N m) on the root joints, world frame.

        Args:
            t: time (s). psi: heading (rad). xd, yd: world velocity (m/s). r: yaw rate (rad/s).
            xdd, ydd: world acceleration of the previous step (m/s^2).
            f_u, f_r: body-frame surge force (N) and yaw moment (N m) applied directly.
        """
        c, s = math.cos(psi), math.sin(psi)
        vcx, vcy, acx, acy = self.current(t)
        # Velocity and acceleration relative to the water, body frame.
        dx, dy = xd - vcx, yd - vcy
        ur = c * dx + s * dy
        vr = -s * dx + c * dy
        ax, ay = xdd - acx, ydd - acy
        urd = c * ax + s * ay + r * vr
        vrd = -s * ax + c * ay - r * ur
        tdu, tdv, tdr = self.disturbance(t)
        fx = f_u + tdu - self.d11 * ur - self.a11r * urd + self.a22r * vr * r
        fy = tdv - self.d22 * vr - self.a22r * vrd - self.a11r * ur * r
        mz = f_r + tdr - self.d33 * r - self.munk * ur * vr
        # The armature accelerates the isotropic added mass with the vehicle, not with the
        # water; a time-varying current's acceleration gives it back (Froude-Krylov).
        return (
            c * fx - s * fy + self.a_iso * acx,
            s * fx + c * fy + self.a_iso * acy,
            mz,
        )
