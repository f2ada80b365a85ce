"""The paper's 3-DOF model (docs/method.md §2), written once for NumPy and CasADi.

    eta_dot = J(psi) nu
    M nu_dot + C(nu) nu + D nu = tau + tau_d

State [x, y, psi, u, v, r]; input tau = [f_u, f_r] (N, N m; the fins give no
sway force); disturbance tau_d = [tau_du, tau_dv, tau_dr] (N, N, N m), body
frame.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class ModelParams:
    """Inertias incl. added mass and linear damping (SI), the paper's eq. 2 by default.

    These defaults are the one source of the vehicle's planar parameters: the scenario's
    ``[vehicle]`` defaults are taken from them, and a test checks the MJCF's fluid-plugin
    configuration (models/ubvms/scene.xml) against them.
    """

    m11: float = 57.5  # kg, 55 vehicle + 2.5 manipulator
    m22: float = 61.3  # kg
    m33: float = 1.15  # kg m^2
    d11: float = 53.0  # N s/m
    d22: float = 58.0  # N s/m
    d33: float = 3.1  # N m s/rad


def _rhs(
    s: Sequence[Any], tau: Sequence[Any], d: Sequence[Any], p: ModelParams, cos: Callable, sin: Callable
) -> list[Any]:
    x, y, psi, u, v, r = (s[i] for i in range(6))
    f_u, f_r = tau[0], tau[1]
    return [
        cos(psi) * u - sin(psi) * v,
        sin(psi) * u + cos(psi) * v,
        r,
        (f_u + d[0] - p.d11 * u + p.m22 * v * r) / p.m11,
        (d[1] - p.d22 * v - p.m11 * u * r) / p.m22,
        (f_r + d[2] - p.d33 * r + (p.m11 - p.m22) * u * v) / p.m33,
    ]


def state_derivative(
    s: np.ndarray, tau: Sequence[float], d: Sequence[float] = (0.0, 0.0, 0.0), p: ModelParams = ModelParams()
) -> np.ndarray:
    """d/dt [x, y, psi, u, v, r] (NumPy)."""
    return np.array(_rhs(s, tau, d, p, math.cos, math.sin))


def state_derivative_floats(
    s: Sequence[float], tau: Sequence[float], d: Sequence[float], p: ModelParams
) -> list[float]:
    """d/dt [x, y, psi, u, v, r] in plain Python floats (for many small evaluations)."""
    return _rhs(s, tau, d, p, math.cos, math.sin)


def state_derivative_casadi(s: Any, tau: Any, d: Any, p: ModelParams) -> Any:
    """d/dt [x, y, psi, u, v, r] as a CasADi expression (SX or MX)."""
    import casadi as ca  # here, not at import: the parameters above need no CasADi (twin.scenario)

    return ca.vertcat(*_rhs(s, tau, d, p, ca.cos, ca.sin))


def rk4_step(f: Callable[[Any], Any], s: Any, h: float) -> Any:
    """One classical Runge-Kutta step of s_dot = f(s) (works for NumPy and CasADi)."""
    k1 = f(s)
    k2 = f(s + h / 2 * k1)
    k3 = f(s + h / 2 * k2)
    k4 = f(s + h * k3)
    return s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def discrete_step(
    s: np.ndarray, tau: Sequence[float], d: Sequence[float], p: ModelParams, h: float, substeps: int = 1
) -> np.ndarray:
    """The NMPC's prediction model in NumPy: RK4 over h seconds in ``substeps`` steps."""
    for _ in range(substeps):
        s = rk4_step(lambda z: state_derivative(z, tau, d, p), s, h / substeps)
    return s
