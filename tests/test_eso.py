"""The extended state observers (docs/method.md §4) against an independent integration of the paper's model.

The truth is the paper's 3-DOF model written out again here (not taken from controllers.model) and
integrated with scipy's solve_ivp under the paper's disturbance; its pose is sampled at 50 Hz and fed
to the observer with the input applied over each interval. Estimates are judged over t in [60, 120] s,
after the observers' transients (their slowest pole is about 8 s with the printed yaw gains).
"""

from __future__ import annotations

import math
from functools import cache
from typing import Any

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from controllers.eso import EsoGains, ExtendedStateObserver
from controllers.model import ModelParams, state_derivative

P = ModelParams()
MASS = np.array([P.m11, P.m22, P.m33])  # kg, kg, kg m^2; order [surge, sway, yaw] as disturbance_accel
DAMP = np.array([P.d11, P.d22, P.d33]) / MASS  # 1/s, the observers' own-velocity damping terms
DT = 0.02  # s, 50 Hz pose measurements
T_EVAL, T_END = 60.0, 120.0  # s, the evaluation window
T_LONG = 200.0  # s, the truth is integrated this far for the whole-period diagnosis
W_DIST = np.array([0.075, 0.075, 0.09])  # rad/s, the paper's disturbance frequencies
AMP_FORCE = np.array([0.5, 0.4, 0.3])  # N, N, N m, the paper's disturbance amplitudes
AMP_ACCEL = AMP_FORCE / MASS  # m/s^2, m/s^2, rad/s^2: what the extended states estimate
CHANNELS = ("surge", "sway", "yaw")
PRINTED = EsoGains.printed()
DOUBLED = EsoGains.bandwidth(2.4, 1.6, 1.6)  # twice the paper's bandwidths


def tau_d(t: float, yaw: bool = True) -> np.ndarray:
    """The paper's disturbance [tau_du, tau_dv, tau_dr] (N, N, N m); ``yaw=False`` drops tau_dr."""
    return AMP_FORCE * np.sin(W_DIST * t) * np.array([1.0, 1.0, 1.0 if yaw else 0.0])


def f_u(t: float) -> float:
    """Surge force (N): about 0.19 m/s cruise with a +-30 % swing so the surge dynamics are excited."""
    return 10.0 + 3.0 * math.sin(0.3 * t)


def f_r(t: float) -> float:
    """Yaw moment (N m): a bias so the vehicle keeps turning (its heading crosses +-pi) plus a swing."""
    return 0.15 + 0.3 * math.sin(0.2 * t)


def paper_rhs(t: float, s: np.ndarray, yaw_dist: bool = True) -> list[float]:
    """docs/method.md §2 written out independently of controllers.model: d/dt [x, y, psi, u, v, r]."""
    _, _, psi, u, v, r = s
    du, dv, dr = tau_d(t, yaw_dist)
    return [
        math.cos(psi) * u - math.sin(psi) * v,
        math.sin(psi) * u + math.cos(psi) * v,
        r,
        (f_u(t) + du - P.d11 * u + P.m22 * v * r) / P.m11,
        (dv - P.d22 * v - P.m11 * u * r) / P.m22,
        (f_r(t) + dr - P.d33 * r + (P.m11 - P.m22) * u * v) / P.m33,
    ]


@cache
def truth(yaw_dist: bool = True) -> Any:
    """Dense solution from rest at the origin (the inputs are smooth, so RK45 stays accurate throughout)."""
    sol = solve_ivp(
        paper_rhs, (0.0, T_LONG), np.zeros(6), args=(yaw_dist,), rtol=1e-10, atol=1e-12, dense_output=True
    )
    assert sol.success
    return sol.sol


def sample_times(t_end: float = T_END) -> np.ndarray:
    return np.arange(round(t_end / DT) + 1) * DT


def run_eso(
    gains: EsoGains,
    times: np.ndarray | None = None,
    noise_seed: int | None = None,
    coast: tuple[float, float] | None = None,
    yaw_dist: bool = True,
    heading_offset: float = 0.0,
    max_step_s: float = 0.005,
) -> dict[str, np.ndarray]:
    """Feed the observer the sampled true pose; return truth and estimates at the sample times.

    noise_seed: add 2 mm / 0.2 deg Gaussian pose noise. coast: (t0, t1), no measurements in between.
    heading_offset: rotate the whole world by this angle (rad); body-frame estimates must not change.
    """
    t = sample_times() if times is None else times
    s = truth(yaw_dist)(t).T  # (n, 6)
    c, sn = math.cos(heading_offset), math.sin(heading_offset)
    meas = np.column_stack([c * s[:, 0] - sn * s[:, 1], sn * s[:, 0] + c * s[:, 1], s[:, 2] + heading_offset])
    if noise_seed is not None:
        rng = np.random.default_rng(noise_seed)
        meas[:, :2] += rng.normal(0.0, 0.002, (len(t), 2))
        meas[:, 2] += rng.normal(0.0, math.radians(0.2), len(t))
    meas[:, 2] = np.angle(np.exp(1j * meas[:, 2]))  # a heading sensor reports a wrapped angle
    eso = ExtendedStateObserver(P, gains, max_step_s=max_step_s)
    eso.reset(*meas[0])
    out = {key: np.zeros((len(t), 3)) for key in ("vel", "acc", "force", "pose")}

    def record(k: int) -> None:
        out["vel"][k], out["acc"][k] = eso.velocity, eso.disturbance_accel
        out["force"][k], out["pose"][k] = eso.disturbance_force, eso.pose

    record(0)
    for k in range(1, len(t)):
        h = t[k] - t[k - 1]
        t_mid = t[k - 1] + h / 2  # the midpoint value is the interval's mean input to O(h^2)
        if coast is not None and coast[0] <= t[k - 1] + 1e-9 < coast[1]:
            eso.coast(f_u(t_mid), f_r(t_mid), h)
        else:
            eso.update(*meas[k], f_u(t_mid), f_r(t_mid), h)
        record(k)
    out["d"] = np.array([tau_d(tk, yaw_dist) for tk in t]) / MASS
    return {"t": t, "s": s, "meas": meas, **out}


@cache
def cached_run(gains: EsoGains, noise_seed: int | None = None) -> dict[str, np.ndarray]:
    return run_eso(gains, noise_seed=noise_seed)


def window(r: dict[str, np.ndarray], t0: float = T_EVAL, t1: float = T_END) -> np.ndarray:
    return (r["t"] >= t0 - 1e-9) & (r["t"] <= t1 + 1e-9)


def correlation(r: dict[str, np.ndarray], w: np.ndarray | None = None) -> np.ndarray:
    """Pearson correlation of each disturbance estimate with the truth over the window."""
    w = window(r) if w is None else w
    return np.array([np.corrcoef(r["acc"][w, i], r["d"][w, i])[0, 1] for i in range(3)])


def rms_ratio(r: dict[str, np.ndarray], w: np.ndarray | None = None) -> np.ndarray:
    """RMS error of each disturbance estimate over the window, as a fraction of its amplitude."""
    w = window(r) if w is None else w
    return np.sqrt(np.mean((r["acc"][w] - r["d"][w]) ** 2, axis=0)) / AMP_ACCEL


def velocity_rms(r: dict[str, np.ndarray]) -> np.ndarray:
    """RMS error of [u_hat, v_hat, r_hat] over the window (m/s, m/s, rad/s)."""
    w = window(r)
    return np.sqrt(np.mean((r["vel"][w] - r["s"][w, 3:]) ** 2, axis=0))


def linear_response(gains: EsoGains, channel: int) -> complex:
    """The linearised observer's a_hat / a at the channel's disturbance frequency.

    The model terms use the observer's own velocity estimate, so its error dynamics carry the damping
    k = d/m: a_hat / a = l3 / (s^3 + (l1 + k) s^2 + (l2 + k l1) s + l3), gains scaled by lam.
    """
    first = {0: 3, 1: 6, 2: 0}[channel]  # l4-l6 surge, l7-l9 sway, l1-l3 yaw
    l1, l2, l3 = (gains.lam * g for g in gains.l[first : first + 3])
    k, s = DAMP[channel], 1j * W_DIST[channel]
    return l3 / (s**3 + (l1 + k) * s**2 + (l2 + k * l1) * s + l3)


# ----------------------------------------------------------------------------------------------- gains


def test_printed_gains_are_the_papers() -> None:
    assert PRINTED.l == pytest.approx((3.6, 4.32, 1.728, 2.4, 1.92, 1.516, 2.4, 1.92, 0.528))
    assert (PRINTED.lam, PRINTED.b0, PRINTED.b1) == (1.0, 1.0, 1.0)
    assert EsoGains.printed(lam=2.0, b0=0.9, b1=1.1) == EsoGains(PRINTED.l, 2.0, 0.9, 1.1)


def test_bandwidth_form() -> None:
    g = EsoGains.bandwidth()
    assert g.l[5] == pytest.approx(0.512)  # l6 = w_surge^3, w = 0.8 (printed: 1.516)
    assert g.l[8] == pytest.approx(0.512)  # l9 = w_sway^3 (printed: 0.528)
    assert g.l[2] == pytest.approx(1.728)  # l3 = w_yaw^3, w = 1.2
    keep = [0, 1, 2, 3, 4, 6, 7]  # apart from l6 and l9 it reproduces the printed gains
    assert [g.l[i] for i in keep] == pytest.approx([PRINTED.l[i] for i in keep])
    assert DOUBLED.l == pytest.approx((7.2, 17.28, 13.824, 4.8, 7.68, 4.096, 4.8, 7.68, 4.096))
    g2 = EsoGains.bandwidth(lam=1.5, b0=0.8, b1=1.2)
    assert (g2.lam, g2.b0, g2.b1) == (1.5, 0.8, 1.2)


def test_gains_are_validated() -> None:
    with pytest.raises(ValueError):
        EsoGains((1.0,) * 8)
    with pytest.raises(ValueError):
        EsoGains((1.0,) * 8 + (-1.0,))
    with pytest.raises(ValueError):
        EsoGains((1.0,) * 9, lam=0.0)


# ------------------------------------------------------------------------------------------- the truth


def test_truth_ode_is_the_model() -> None:
    """The independent ODE here and controllers.model are the same model (guards both against typos)."""
    for t, s in [(3.0, [0.1, -0.2, 2.0, 0.2, -0.03, 0.1]), (77.0, [1.0, 2.0, -1.0, 0.15, 0.02, -0.2])]:
        ref = state_derivative(np.array(s), (f_u(t), f_r(t)), tau_d(t), P)
        assert np.allclose(paper_rhs(t, np.array(s)), ref, rtol=1e-12, atol=1e-12)


def test_the_truth_moves_and_turns() -> None:
    """The test trajectory exercises every observer term: it cruises, turns, and its heading wraps."""
    r = cached_run(PRINTED)
    s, w = r["s"], window(r)
    assert 0.12 < s[w, 3].mean() < 0.25  # m/s, cruise near the paper's 0.2 m/s
    assert np.ptp(s[w, 5]) > 0.2  # rad/s, the yaw rate swings
    assert np.abs(s[w, 4]).max() > 0.01  # m/s, the u r coupling makes sway
    assert np.abs(np.diff(r["meas"][:, 2])).max() > 6.0  # the measured heading jumps across +-pi


# ----------------------------------------------------------------------------------------- disturbance

# Measured over [60, 120] s with the printed gains: the yaw and sway estimates fall short of 0.75.
# test_yaw_lag_is_the_linear_observers and test_sway_shortfall_is_the_u_r_coupling show why.
_SHORT = "printed gains over [60, 120] s: {} correlates at {}, see the diagnosis tests"


@pytest.mark.parametrize(
    "channel",
    [
        0,
        pytest.param(1, marks=pytest.mark.xfail(strict=True, reason=_SHORT.format("sway", 0.696))),
        pytest.param(2, marks=pytest.mark.xfail(strict=True, reason=_SHORT.format("yaw", 0.734))),
    ],
    ids=CHANNELS,
)
def test_printed_gains_disturbance_correlation(channel: int) -> None:
    assert correlation(cached_run(PRINTED))[channel] >= 0.75


def test_printed_gains_measured_performance() -> None:
    """Pin what the printed gains do achieve over [60, 120] s (measured values, with a margin)."""
    corr, rms = correlation(cached_run(PRINTED)), rms_ratio(cached_run(PRINTED))
    assert corr[0] >= 0.95 and rms[0] <= 0.25  # surge: the printed l6 = 1.516 is stiffer than w^3
    assert corr[1] >= 0.65 and rms[1] <= 1.0  # sway: dominated by the u_hat r_hat coupling error
    assert corr[2] >= 0.70 and rms[2] <= 0.5  # yaw: the observer's phase lag


def test_yaw_lag_is_the_linear_observers() -> None:
    """The printed-gain yaw estimate is the linearised observer's lagged copy of the truth, no worse.

    Gain 0.82 and lag 0.645 rad at 0.09 rad/s give correlation cos(lag) = 0.80 over whole periods, as
    docs/method.md §4.5 expects; the 60 s window [60, 120] s is 0.86 of a period, over which the same estimate
    correlates at 0.73. The shortfall is the window, not the observer.
    """
    h = linear_response(PRINTED, 2)
    r = run_eso(PRINTED, times=sample_times(T_LONG))
    w = window(r, T_EVAL, T_LONG)
    t = r["t"][w]
    basis = np.column_stack([np.sin(W_DIST[2] * t), np.cos(W_DIST[2] * t), np.ones_like(t)])
    a, b, _ = np.linalg.lstsq(basis, r["acc"][w, 2], rcond=None)[0]
    assert math.hypot(a, b) / AMP_ACCEL[2] == pytest.approx(abs(h), abs=0.02)  # measured 0.820, theory 0.823
    assert math.atan2(b, a) == pytest.approx(np.angle(h), abs=0.02)  # measured -0.636 rad, theory -0.645
    two_periods = window(r, T_EVAL, T_EVAL + 2 * 2 * math.pi / W_DIST[2])
    assert correlation(r, two_periods)[2] == pytest.approx(math.cos(np.angle(h)), abs=0.02)  # 0.805 vs 0.799
    assert correlation(r, two_periods)[2] >= 0.75


def test_sway_shortfall_is_the_u_r_coupling() -> None:
    """Without the yaw disturbance the sway estimate is as good as its linear observer predicts.

    The sway model term -m11/m22 u_hat r_hat uses the estimated yaw rate; the yaw observer's lag under
    tau_dr leaves r_hat about 0.03 rad/s RMS off, which at u = 0.19 m/s is an acceleration error as large
    as the sway disturbance itself (0.0065 m/s^2). Removing tau_dr (r_hat then converges) restores it.
    """
    r = run_eso(PRINTED, yaw_dist=False)
    h = linear_response(PRINTED, 1)
    w = window(r)
    assert velocity_rms(r)[2] < 0.001  # rad/s: r_hat is accurate without the yaw disturbance
    assert np.corrcoef(r["acc"][w, 1], r["d"][w, 1])[0, 1] >= 0.85
    assert rms_ratio(r)[1] <= abs(1 - h) / math.sqrt(2) + 0.05


@pytest.mark.parametrize("channel", [0, 1, 2], ids=CHANNELS)
def test_doubled_bandwidth_rms_error(channel: int) -> None:
    r = cached_run(DOUBLED)
    assert rms_ratio(r)[channel] <= 0.35
    assert correlation(r)[channel] >= 0.93


def test_disturbance_force_is_mass_times_acceleration() -> None:
    r = cached_run(DOUBLED)
    assert np.allclose(r["force"], r["acc"] * MASS, rtol=1e-12, atol=0.0)
    w = window(r)  # in force units the doubled-bandwidth estimate is within 35 % of the paper's amplitudes
    assert np.all(np.sqrt(np.mean((r["force"][w] - r["d"][w] * MASS) ** 2, axis=0)) <= 0.35 * AMP_FORCE)


# -------------------------------------------------------------------------------------- velocity, pose


def test_velocity_estimates_converge() -> None:
    """RMS errors of u_hat, v_hat, r_hat over [60, 120] s (measured values with about 1.5x margin).

    r_hat carries the yaw observer's lag: 0.03 rad/s with the printed gains, 0.009 with doubled ones.
    """
    assert np.all(velocity_rms(cached_run(PRINTED)) <= [0.0015, 0.0045, 0.045])
    assert np.all(velocity_rms(cached_run(DOUBLED)) <= [0.001, 0.001, 0.014])


def _pose_rms(r: dict[str, np.ndarray]) -> tuple[float, float, float]:
    """RMS over the window: filtered position error (m), heading error (rad), measured position error (m)."""
    w = window(r)
    pos = np.sqrt(np.mean(np.sum((r["pose"][w, :2] - r["s"][w, :2]) ** 2, axis=1)))
    psi = np.sqrt(np.mean(np.angle(np.exp(1j * (r["pose"][w, 2] - r["s"][w, 2]))) ** 2))
    meas = np.sqrt(np.mean(np.sum((r["meas"][w, :2] - r["s"][w, :2]) ** 2, axis=1)))
    return float(pos), float(psi), float(meas)


@pytest.mark.parametrize(
    ("gains", "psi_bound_deg"), [(PRINTED, 0.6), (DOUBLED, 0.15)], ids=["printed", "doubled"]
)
def test_pose_filters_the_measurement(gains: EsoGains, psi_bound_deg: float) -> None:
    """The filtered position beats 2 mm noisy measurements; the filtered heading carries the yaw lag.

    Measured: position 1.26 / 0.70 mm RMS (printed / doubled) against 2.83 mm measured. The heading
    estimate lags by about 0.47 deg RMS with the printed gains - worse than the 0.2 deg measurement
    noise, the psi_hat error that goes with the yaw disturbance lag - and 0.09 deg with doubled gains.
    """
    r = cached_run(gains, 7)
    pos, psi, meas = _pose_rms(r)
    assert pos < 0.5 * meas
    assert psi < math.radians(psi_bound_deg)
    assert np.all((r["pose"][:, 2] > -math.pi) & (r["pose"][:, 2] <= math.pi))


@pytest.mark.parametrize(
    "channel",
    [
        0,
        pytest.param(1, marks=pytest.mark.xfail(strict=True, reason="sway: 0.696 even without noise")),
        2,
    ],
    ids=CHANNELS,
)
def test_pose_noise_printed_gains(channel: int) -> None:
    """The absolute bar under noise (sway misses it with or without noise: see the xfail)."""
    assert correlation(cached_run(PRINTED, 7))[channel] >= 0.7


@pytest.mark.parametrize("channel", [0, 1, 2], ids=CHANNELS)
def test_pose_noise_does_not_degrade_printed_gains(channel: int) -> None:
    """Robustness, every channel (sway included): the camera's pose noise moves the printed-gain
    estimate's correlation by at most 0.02 and its RMS error by at most 0.03 of the amplitude."""
    noisy, clean = cached_run(PRINTED, 7), cached_run(PRINTED)
    assert abs(correlation(noisy)[channel] - correlation(clean)[channel]) <= 0.02
    assert rms_ratio(noisy)[channel] <= rms_ratio(clean)[channel] + 0.03


def test_pose_noise_doubled_bandwidth() -> None:
    r = cached_run(DOUBLED, 7)
    assert np.all(rms_ratio(r) <= 0.35)
    assert np.all(correlation(r) >= 0.93)
    assert np.all(velocity_rms(r) <= [0.0015, 0.0015, 0.014])


# ----------------------------------------------------------------------------------------- lost frames


@pytest.mark.parametrize(
    ("gains", "psi_bound_deg"), [(PRINTED, 2.5), (DOUBLED, 1.0)], ids=["printed", "doubled"]
)
def test_coast_then_resume(gains: EsoGains, psi_bound_deg: float) -> None:
    """0.5 s without measurements: the prediction holds, and the estimates rejoin the uninterrupted run."""
    t0, t1 = 70.0, 70.5
    ref, r = cached_run(gains), run_eso(gains, coast=(t0, t1))
    k0, k1 = round(t0 / DT), round(t1 / DT)
    # Coasting integrates the model only: the disturbance estimates are held.
    assert np.array_equal(r["acc"][k0 : k1 + 1], np.repeat(r["acc"][k0 : k0 + 1], k1 - k0 + 1, axis=0))
    # The model-only prediction over 0.5 s (about 0.1 m travelled) stays within a few millimetres; the
    # heading drifts with r_hat's lag error (measured 1.7 deg printed, 0.6 deg doubled).
    assert np.hypot(*(r["pose"][k1, :2] - r["s"][k1, :2])) < 0.005
    assert abs(np.angle(np.exp(1j * (r["pose"][k1, 2] - r["s"][k1, 2])))) < math.radians(psi_bound_deg)
    # Recovered: 5 s after resuming, within 1 % of the amplitude of the uninterrupted estimates.
    w = window(r, t1 + 5.0)
    assert np.all(np.abs(r["acc"][w] - ref["acc"][w]).max(axis=0) <= 0.01 * AMP_ACCEL)
    assert np.abs(r["vel"][w] - ref["vel"][w]).max() <= 5e-4


def test_coast_zero_and_negative_dt() -> None:
    eso = ExtendedStateObserver(P, PRINTED)
    eso.reset(1.0, 2.0, 0.5)
    eso.coast(10.0, 0.1, 0.0)  # nothing happens
    assert np.array_equal(eso.pose, [1.0, 2.0, 0.5]) and not eso.velocity.any()
    with pytest.raises(ValueError):
        eso.coast(10.0, 0.1, -0.01)
    with pytest.raises(ValueError):
        eso.update(1.0, 2.0, 0.5, 10.0, 0.1, 0.0)


# --------------------------------------------------------------------------------------- frames, steps


def test_estimates_do_not_depend_on_the_world_heading() -> None:
    """Rotating the whole world (so the heading wraps at different times) leaves body-frame estimates alone.

    This checks the heading-error wrap and the rotation of world increments into the body frame.
    """
    times = sample_times(40.0)
    ref = run_eso(DOUBLED, times=times)
    for offset in (3.0, -2.0, math.pi):
        r = run_eso(DOUBLED, times=times, heading_offset=offset)
        assert np.allclose(r["vel"], ref["vel"], atol=1e-9)
        assert np.allclose(r["acc"], ref["acc"], atol=1e-9)
        assert np.allclose(
            np.angle(np.exp(1j * (r["pose"][:, 2] - ref["pose"][:, 2] - offset))), 0, atol=1e-9
        )


def test_irregular_sampling() -> None:
    """Frame times jittering between 15 and 25 ms (camera timing) do not degrade the estimates."""
    rng = np.random.default_rng(11)
    times = np.concatenate([[0.0], np.cumsum(rng.uniform(0.015, 0.025, 7000))])
    r = run_eso(DOUBLED, times=times[times <= T_END])
    assert np.all(rms_ratio(r) <= 0.35)
    assert np.all(np.abs(rms_ratio(r) - rms_ratio(cached_run(DOUBLED))) <= 0.01)


def test_sub_steps_are_converged() -> None:
    """The 5 ms Euler sub-step is fine enough: 1 ms sub-steps change the estimates negligibly."""
    times = sample_times(30.0)
    coarse, fine = run_eso(DOUBLED, times=times), run_eso(DOUBLED, times=times, max_step_s=0.001)
    assert np.all(np.abs(coarse["acc"] - fine["acc"]).max(axis=0) <= 0.01 * AMP_ACCEL)
    assert np.abs(coarse["vel"] - fine["vel"]).max() < 5e-4  # m/s or rad/s, against 0.23 m/s


def test_first_update_initialises_and_reset_clears() -> None:
    eso = ExtendedStateObserver(P, DOUBLED)
    eso.update(1.0, -2.0, 4.0, 10.0, 0.0, 0.02)  # no reset yet: this measurement initialises
    assert eso.pose == pytest.approx([1.0, -2.0, 4.0 - 2 * math.pi])
    assert not eso.velocity.any() and not eso.disturbance_accel.any()
    for _ in range(50):
        eso.update(1.0, -2.0, 4.0, 10.0, 0.3, 0.02)
    assert eso.velocity.any() and eso.disturbance_accel.any()
    eso.reset(0.5, 0.5, -math.pi)
    assert eso.pose == pytest.approx([0.5, 0.5, math.pi])  # heading wrapped to (-pi, pi]
    assert not eso.velocity.any() and not eso.disturbance_accel.any() and not eso.disturbance_force.any()
