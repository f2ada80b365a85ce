"""The twin against an independent integration of the paper's 3-DOF model (docs/method.md §2).

The reference is scipy's solve_ivp on eq. 1-3 written out here, from the paper's
numbers, sharing no code with the twin, integrated in continuous time (the twin
holds each input over a 2 ms physics step) piecewise between the input steps.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Callable

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from twin import Twin
from twin.scenario import scenario_from_dict

M11, M22, M33, D11, D22, D33 = 57.5, 61.3, 1.15, 53.0, 58.0, 3.1


def paper_rhs(fu: float, fr: float, tau: tuple[float, float, float], s: np.ndarray) -> list[float]:
    x, y, psi, u, v, r = s
    du, dv, dr = tau
    return [
        math.cos(psi) * u - math.sin(psi) * v,
        math.sin(psi) * u + math.cos(psi) * v,
        r,
        (fu + du - D11 * u + M22 * v * r) / M11,
        (dv - D22 * v - M11 * u * r) / M22,
        (fr + dr - D33 * r + (M11 - M22) * u * v) / M33,
    ]


def paper_disturbance(t: float) -> tuple[float, float, float]:
    return 0.5 * math.sin(0.075 * t), 0.4 * math.sin(0.075 * t), 0.3 * math.sin(0.09 * t)


def no_disturbance(t: float) -> tuple[float, float, float]:
    return 0.0, 0.0, 0.0


def steps_and_sines(t: float) -> tuple[float, float]:
    """Steps and sinusoids in both inputs over 60 s (N, N m)."""
    fu = 8.0 * (t >= 1) - 14.0 * (t >= 20) + 10.0 * (t >= 40) + 4.0 * math.sin(0.5 * t)
    fr = 0.8 * (t >= 5) - 1.6 * (t >= 25) + 0.8 * (t >= 45) + 0.6 * math.sin(0.7 * t)
    return fu, fr


STEP_TIMES = (0.0, 1.0, 5.0, 20.0, 25.0, 40.0, 45.0, 60.0)


@functools.cache
def run_both(
    disturbance_on: bool, integrator: str = "euler", seconds: float = 60.0
) -> tuple[np.ndarray, np.ndarray]:
    sc = scenario_from_dict(
        {
            "scenario": {"name": "fidelity"},
            "physics": {"integrator": integrator},
            "disturbance": {"enabled": disturbance_on},
        }
    )
    tw = Twin(sc)
    tw.reset(seed=0)
    dt = sc.physics.timestep_s
    n = round(seconds / dt)
    twin_traj = [tw.truth()]
    for k in range(n):
        tw.set_body_force(*steps_and_sines(k * dt))
        tw.step()
        twin_traj.append(tw.truth())

    dist = paper_disturbance if disturbance_on else no_disturbance
    return np.array(twin_traj), reference_trajectory(np.arange(n + 1) * dt, dist)


def reference_trajectory(ts: np.ndarray, dist: Callable[[float], tuple[float, float, float]]) -> np.ndarray:
    """The paper's model under ``steps_and_sines`` and ``dist`` from rest, sampled at ts (s)."""

    def rhs(t: float, s: np.ndarray) -> list[float]:
        return paper_rhs(*steps_and_sines(t), dist(t), s)

    ref = np.zeros((len(ts), 6))
    state = np.zeros(6)
    for t0, t1 in itertools.pairwise(STEP_TIMES):
        # Integrate each smooth piece on its own; the inputs are evaluated just inside it.
        sel = (ts >= t0) & (ts <= t1)
        eps = 1e-9
        sol = solve_ivp(
            lambda t, s, a=t0 + eps, b=t1 - eps: rhs(min(max(t, a), b), s),
            (t0, t1),
            state,
            t_eval=ts[sel],
            method="DOP853",
            rtol=1e-11,
            atol=1e-12,
        )
        assert sol.success
        ref[sel] = sol.y.T
        state = sol.y[:, -1]
    return ref


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
@pytest.mark.parametrize("disturbance_on", [False, True], ids=["no-disturbance", "paper-disturbance"])
def test_twin_matches_paper_model(disturbance_on: bool, integrator: str) -> None:
    twin, ref = run_both(disturbance_on, integrator)
    # The run must actually go somewhere for the comparison to mean anything.
    assert np.hypot(ref[-1, 0], ref[-1, 1]) > 1.0 and np.ptp(ref[:, 2]) > 0.3
    pos_err = np.hypot(twin[:, 0] - ref[:, 0], twin[:, 1] - ref[:, 1])
    head_err = np.degrees(np.abs(twin[:, 2] - ref[:, 2]))
    assert pos_err.max() < 0.005, f"position error {pos_err.max() * 1000:.2f} mm"
    assert head_err.max() < 0.1, f"heading error {head_err.max():.3f} deg"
    np.testing.assert_allclose(twin[:, 3:], ref[:, 3:], atol=2e-3)


def test_disturbance_changes_the_trajectory() -> None:
    """Guards the test above: the disturbance must matter at this accuracy."""
    off, _ = run_both(False)
    on, _ = run_both(True)
    assert np.hypot(*(on[-1, :2] - off[-1, :2])) > 0.05


def _constant(amplitude: tuple[float, float, float]) -> dict:
    """A constant body-frame force from t = 0: sin(0 t + pi/2) = 1."""
    return {"amplitude": list(amplitude), "frequency_rad_s": [0.0, 0.0, 0.0], "phase_rad": [math.pi / 2] * 3}


def test_sway_step_shows_sway_inertia() -> None:
    force = 5.0
    sc = scenario_from_dict({"scenario": {"name": "sway"}, "disturbance": _constant((0.0, force, 0.0))})
    tw = Twin(sc)
    tw.reset(seed=0)
    ts, vs = [], []
    for _ in range(250):
        tw.step()
        ts.append(tw.time)
        vs.append(tw.truth()[4])
    ts, vs = np.array(ts), np.array(vs)

    def first_order(mass: float) -> np.ndarray:
        return force / D22 * (1.0 - np.exp(-D22 * ts / mass))

    err_sway = np.abs(vs - first_order(M22)).max()
    err_surge_mass = np.abs(vs - first_order(M11)).max()
    assert err_sway < 2e-4
    assert err_surge_mass > 5 * err_sway


@pytest.mark.parametrize("f_u", [5.0, 15.0, -8.0])
def test_steady_surge_speed_is_force_over_d11(f_u: float) -> None:
    sc = scenario_from_dict({"scenario": {"name": "surge"}, "disturbance": {"enabled": False}})
    tw = Twin(sc)
    tw.set_body_force(f_u, 0.0)
    tw.advance(15.0)  # 14 time constants of m11 / d11
    x, y, psi, u, v, r = tw.truth()
    assert u == pytest.approx(f_u / D11, rel=1e-4)
    assert abs(v) < 1e-9 and abs(r) < 1e-9 and abs(y) < 1e-9


def test_steady_yaw_rate_is_moment_over_d33() -> None:
    sc = scenario_from_dict({"scenario": {"name": "yaw"}, "disturbance": {"enabled": False}})
    tw = Twin(sc)
    tw.set_body_force(0.0, 1.5)
    tw.advance(5.0)
    assert tw.truth()[5] == pytest.approx(1.5 / D33, rel=1e-4)
