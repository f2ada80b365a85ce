"""Obstacle tracking (docs/method.md §5-§6, §12.13-§12.16), with the real filterpy.

Truth is simulated here by hand (exact kinematics, seeded numpy Generators), independently of the twin
and of the filter's own model.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.common import Q_discrete_white_noise

from controllers.tracking import ObstacleTrack, ObstacleTracker, TrackingConfig, largest_eigenvalue_2x2

TS = 0.2  # s, control period: predict() every cycle
SCAN = 2.0  # s, sonar scan period: update() every scan
PER_SCAN = round(SCAN / TS)
MEAS_STD = 0.05  # m
P0 = np.array([6.0, 3.0])  # m
V_UNIFORM = np.array([-0.15, 0.03])  # m/s


def _uniform_run(seed: int, n_scans: int, accel_std: float = 0.04) -> dict[str, np.ndarray]:
    """A uniformly moving obstacle scanned every SCAN s with noise MEAS_STD, predicted every TS s."""
    rng = np.random.default_rng(seed)
    track: ObstacleTrack | None = None
    vel_err, vel_sd, est_err, hold_err = [], [], [], []
    z_last = P0
    for k in range(n_scans * PER_SCAN + 1):
        t = k * TS
        truth = P0 + V_UNIFORM * t
        if track is not None:
            track.predict(t)
        if k % PER_SCAN == 0:
            z = truth + rng.normal(0.0, MEAS_STD, 2)
            if track is None:
                track = ObstacleTrack(
                    TrackingConfig(meas_std_m=MEAS_STD, accel_std=accel_std), (z[0], z[1]), t
                )
            else:
                track.update((z[0], z[1]), t)
            z_last = z
            vel_err.append(np.linalg.norm(track.velocity - V_UNIFORM))
            vel_sd.append(math.sqrt(np.trace(track.kf.P[2:, 2:])))
        elif track is not None and track.n_updates >= 2:
            # Between scans, once the track has a velocity: the filter's extrapolation against
            # holding the last measurement.
            est_err.append(np.linalg.norm(track.position - truth))
            hold_err.append(np.linalg.norm(z_last - truth))
    return {
        "vel_err": np.array(vel_err),
        "vel_sd": np.array(vel_sd),
        "est_err": np.array(est_err),
        "hold_err": np.array(hold_err),
    }


@pytest.mark.parametrize("accel_std", [0.02, 0.04])
def test_uniform_motion_velocity_converges_and_beats_holding_the_measurement(accel_std: float) -> None:
    """From the 10th scan on the velocity error stays within twice the filter's own velocity std
    (and below 0.05 m/s), over five seeds its RMS is below that std (a consistent filter), and
    the extrapolated position beats holding the last measurement. 0.04 m/s^2 is the scenarios'
    default process noise, 0.02 a calmer one (measured: RMS 0.019 / 0.012 m/s)."""
    run = _uniform_run(seed=11, n_scans=30, accel_std=accel_std)
    late = slice(9, None)
    assert np.all(run["vel_err"][late] < 2.0 * run["vel_sd"][late]), run["vel_err"][late]
    assert np.all(run["vel_err"][late] < 0.05)
    rms_est = np.sqrt(np.mean(run["est_err"] ** 2))
    rms_hold = np.sqrt(np.mean(run["hold_err"] ** 2))
    assert rms_est < 0.5 * rms_hold, (rms_est, rms_hold)
    # Not one lucky seed: the RMS velocity error after 10 scans over several seeds.
    runs = [_uniform_run(seed, 30, accel_std) for seed in range(5)]
    errs = np.concatenate([r["vel_err"][late] for r in runs])
    sds = np.concatenate([r["vel_sd"][late] for r in runs])
    assert np.sqrt(np.mean(errs**2)) < np.mean(sds)


def test_r_th_grows_between_scans_shrinks_at_a_scan_and_keeps_growing_without_one() -> None:
    rng = np.random.default_rng(5)
    cfg = TrackingConfig()
    track = ObstacleTrack(cfg, (P0[0], P0[1]), 0.0)
    for scan in range(1, 8):
        radii = [track.r_th]
        for k in range(1, PER_SCAN + 1):
            track.predict((scan - 1) * SCAN + k * TS)
            radii.append(track.r_th)
        assert np.all(np.diff(radii) > 0.0), radii
        before = track.r_th
        z = P0 + V_UNIFORM * scan * SCAN + rng.normal(0.0, MEAS_STD, 2)
        track.update((z[0], z[1]), scan * SCAN)
        assert track.r_th < before
        assert track.r_th >= cfg.r_th_m
    # A sonar that goes silent: the radius grows without bound (position variance ~ t^4).
    t0 = 7 * SCAN
    radii = []
    for k in range(1, 301):
        track.predict(t0 + k * TS)
        radii.append(track.r_th)
    assert np.all(np.diff(radii) > 0.0)
    assert radii[-1] > cfg.r_th_m + 10.0


def test_predict_uses_cv_transition_and_discrete_white_noise_q_and_delta_is_the_largest_eigenvalue() -> None:
    cfg = TrackingConfig(accel_std=0.03)
    track = ObstacleTrack(cfg, (1.0, 2.0), 0.0)
    # An anisotropic, correlated covariance, so that the largest eigenvalue differs from P[0, 0],
    # P[1, 1] and their mean.
    a = np.random.default_rng(2).normal(size=(4, 4))
    p_before = a @ a.T * 0.01 + 1e-3 * np.eye(4)
    track.kf.P = p_before.copy()
    x_before = track.kf.x.copy()
    dt = 0.7
    track.predict(dt)
    f = np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)
    q = Q_discrete_white_noise(dim=2, dt=dt, var=cfg.accel_std**2, block_size=2, order_by_dim=False)
    np.testing.assert_allclose(track.kf.P, f @ p_before @ f.T + q, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(track.kf.x, f @ x_before, rtol=0, atol=1e-15)
    lam = np.linalg.eigvalsh(track.kf.P[:2, :2])
    assert lam[-1] > lam[0] * 1.05  # the test means something only if the eigenvalues differ
    assert track.delta == pytest.approx(lam.max(), rel=1e-12)
    assert track.r_th == pytest.approx(cfg.r_th_m + cfg.growth * lam.max(), rel=1e-12)
    # Predicting to the same time or backwards changes nothing.
    x, p = track.kf.x.copy(), track.kf.P.copy()
    track.predict(dt)
    track.predict(0.1)
    np.testing.assert_array_equal(track.kf.x, x)
    np.testing.assert_array_equal(track.kf.P, p)


def test_predict_horizon_is_p_plus_k_ts_v_and_without_prior_repeats_the_position() -> None:
    track = ObstacleTrack(TrackingConfig(), (6.0, 3.0), 0.0)
    track.update((5.71, 3.05), 2.0)
    track.update((5.39, 3.13), 4.0)
    track.predict(4.6)
    p, v = track.position, track.velocity
    assert np.linalg.norm(v) > 0.1
    n, ts = 25, 0.2
    expected = np.array([[p[0] + k * ts * v[0], p[1] + k * ts * v[1]] for k in range(1, n + 1)])
    x_before = track.kf.x.copy()
    np.testing.assert_allclose(track.predict_horizon(n, ts, use_prior=True), expected, rtol=0, atol=1e-12)
    held = track.predict_horizon(n, ts, use_prior=False)
    assert held.shape == (n, 2)
    np.testing.assert_array_equal(held, np.tile(p, (n, 1)))
    np.testing.assert_array_equal(track.kf.x, x_before)  # the horizon does not advance the filter


def test_second_scan_starts_the_velocity_from_the_finite_difference() -> None:
    cfg = TrackingConfig()
    z1, z2, t1, t2 = (6.02, 2.97), (5.69, 3.04), 10.0, 12.0
    track = ObstacleTrack(cfg, z1, t1)
    assert track.n_updates == 1
    np.testing.assert_array_equal(track.velocity, [0.0, 0.0])
    for k in range(1, PER_SCAN):  # control cycles between the two scans
        track.predict(t1 + k * TS)
    track.update(z2, t2)
    assert track.n_updates == 2
    assert track.last_update_t == t2
    np.testing.assert_allclose(track.velocity, (np.array(z2) - np.array(z1)) / (t2 - t1), rtol=0, atol=1e-12)
    np.testing.assert_allclose(track.position, z2, rtol=0, atol=1e-12)
    # Covariance of (z2, (z2 - z1)/dt) from the measurement noise alone is a lower bound.
    r, dt = cfg.meas_std_m**2, t2 - t1
    p = track.kf.P
    np.testing.assert_allclose(p[:2, :2], r * np.eye(2), rtol=1e-12)
    np.testing.assert_allclose(p[0, 2], r / dt, rtol=1e-12)
    assert 2 * r / dt**2 <= p[2, 2] <= 2 * r / dt**2 + (cfg.accel_std * dt) ** 2
    # The third scan is an ordinary Kalman update: the velocity no longer equals the last difference.
    z3 = (5.42, 3.09)
    track.update(z3, 14.0)
    assert not np.allclose(track.velocity, (np.array(z3) - np.array(z2)) / 2.0)


def test_late_stamped_measurements_are_not_applied_as_if_taken_now() -> None:
    # Noise-free uniform motion; each scan is delivered 0.3 s after it was taken, once the filter has
    # already been predicted past it. Treating it as current would lag the estimate by v * 0.3 = 4.6 cm.
    lag = 0.3
    track = ObstacleTrack(TrackingConfig(), (P0[0], P0[1]), 0.0)
    for scan in range(1, 11):
        t_meas = scan * SCAN
        track.predict(t_meas + lag)
        z = P0 + V_UNIFORM * t_meas
        track.update((z[0], z[1]), t_meas)
    np.testing.assert_allclose(track.velocity, V_UNIFORM, atol=1e-3)
    np.testing.assert_allclose(track.position, P0 + V_UNIFORM * (10 * SCAN + lag), atol=5e-3)


def _random_obstacle_errors(seed: int, n_scans: int) -> tuple[np.ndarray, np.ndarray]:
    """The twin's obstacle model: velocity v0 + N(0, 0.02^2) per axis, redrawn every 1 s.

    Returns the one-scan-ahead position errors (m) of predict_horizon with and without the prior.
    """
    rng = np.random.default_rng(seed)
    v0 = np.array([-0.15, 0.0])
    redraw = round(1.0 / TS)
    p = P0.copy()
    v = v0 + rng.normal(0.0, 0.02, 2)
    track: ObstacleTrack | None = None
    pending: tuple[np.ndarray, np.ndarray] | None = None
    err_prior, err_hold = [], []
    for k in range(n_scans * PER_SCAN + 1):
        t = k * TS
        if k > 0:
            p = p + v * TS  # exact: v is constant within a redraw interval, a multiple of TS
            if k % redraw == 0:
                v = v0 + rng.normal(0.0, 0.02, 2)
        if track is not None:
            track.predict(t)
        if k % PER_SCAN == 0:
            if pending is not None:
                err_prior.append(np.linalg.norm(pending[0] - p))
                err_hold.append(np.linalg.norm(pending[1] - p))
            z = p + rng.normal(0.0, MEAS_STD, 2)
            if track is None:
                track = ObstacleTrack(TrackingConfig(meas_std_m=MEAS_STD), (z[0], z[1]), t)
            else:
                track.update((z[0], z[1]), t)
            pending = None
            if track.n_updates >= 2:
                # Predicted position one scan ahead = the horizon's row at k Ts = SCAN.
                pending = (
                    track.predict_horizon(PER_SCAN, TS, use_prior=True)[-1],
                    track.predict_horizon(PER_SCAN, TS, use_prior=False)[-1],
                )
    return np.array(err_prior), np.array(err_hold)


def test_a_priori_prediction_beats_holding_the_position_for_the_twins_obstacle_model() -> None:
    results = [_random_obstacle_errors(seed, 200) for seed in range(3)]
    prior = np.concatenate([r[0] for r in results])
    hold = np.concatenate([r[1] for r in results])
    assert prior.size > 500
    # Holding is off by about |v0| * SCAN = 0.3 m; the prior by the velocity noise and sonar noise.
    assert prior.mean() < 0.5 * hold.mean(), (prior.mean(), hold.mean())
    assert hold.mean() == pytest.approx(0.3, abs=0.03)
    for r in results:  # every seed on its own, too
        assert r[0].mean() < r[1].mean()


def test_tracker_creates_and_updates_tracks_and_horizon_shapes() -> None:
    tracker = ObstacleTracker(TrackingConfig())
    pred, cur, r_th = tracker.horizon(10, TS, use_prior=True)
    assert pred.shape == (0, 10, 2) and cur.shape == (0, 2) and r_th.shape == (0,)

    tracker.update({3: (5.0, 6.0), 1: (6.0, 3.0)}, 0.0)
    assert sorted(tracker.tracks) == [1, 3]
    tracker.predict(1.0)
    tracker.update({1: (5.7, 3.0)}, 2.0)
    tracker.predict(3.0)
    tracker.update({7: (4.0, 1.0), 3: (4.7, 6.1)}, 4.0)
    tracks = tracker.tracks
    assert sorted(tracks) == [1, 3, 7]
    assert tracks[1].n_updates == 2 and tracks[3].n_updates == 2 and tracks[7].n_updates == 1
    np.testing.assert_allclose(tracks[3].velocity, [(4.7 - 5.0) / 4.0, (6.1 - 6.0) / 4.0], atol=1e-12)
    radii_before = {oid: tr.r_th for oid, tr in tracks.items()}
    tracker.predict(4.2)
    for oid, tr in tracks.items():  # every track was predicted (its radius grew)
        assert tr.r_th > radii_before[oid]

    n = 15
    for use_prior in (True, False):
        pred, cur, r_th = tracker.horizon(n, TS, use_prior)
        assert pred.shape == (3, n, 2) and cur.shape == (3, 2) and r_th.shape == (3,)
        for i, oid in enumerate([1, 3, 7]):  # rows in ascending id order
            np.testing.assert_array_equal(cur[i], tracks[oid].position)
            np.testing.assert_array_equal(pred[i], tracks[oid].predict_horizon(n, TS, use_prior))
            assert r_th[i] == tracks[oid].r_th
    # Track 1 was last measured at 2 s, track 3 at 4 s: track 1 is the more uncertain.
    assert r_th[0] > r_th[1]


def test_sigma_radius_grows_with_the_position_std_and_the_paper_rule_with_its_variance() -> None:
    """r_th_rule: "paper" is r_th + growth * delta (delta the largest eigenvalue of P_pos, m^2);
    "sigma" is r_th + n * sqrt(delta). For a new track (velocity std s_v, no measurement since),
    P_pos = R + s_v^2 t^2 in closed form: the paper's radius grows with t^2, sigma's with t."""
    s_v, r = 0.2, MEAS_STD**2
    paper = ObstacleTrack(
        TrackingConfig(meas_std_m=MEAS_STD, accel_std=1e-9, init_velocity_std=s_v), (1.0, 2.0), 0.0
    )
    sigma = ObstacleTrack(
        TrackingConfig(
            meas_std_m=MEAS_STD, accel_std=1e-9, init_velocity_std=s_v, radius_rule="sigma", radius_sigma=2.0
        ),
        (1.0, 2.0),
        0.0,
    )
    for t in (1.0, 2.76, 5.0, 8.0):
        paper.predict(t)
        sigma.predict(t)
        var = r + s_v**2 * t**2
        assert paper.r_th == pytest.approx(1.0 + 10.0 * var, rel=1e-6)
        assert sigma.r_th == pytest.approx(1.0 + 2.0 * math.sqrt(var), rel=1e-6)
    # at 8 s without a second look: 26.6 m against 4.2 m
    assert paper.r_th > 25.0 and sigma.r_th < 4.3
    capped = ObstacleTrack(TrackingConfig(radius_rule="sigma", r_th_max_m=1.5), (0.0, 0.0), 0.0)
    capped.predict(30.0)
    assert capped.r_th == 1.5


def test_gate_grows_with_the_track_uncertainty() -> None:
    """gate_sigma: a detection 1.5 m from a track unseen for 8 s (position std ~1.6 m) is that
    track's with gate 1 m + 3 sigma, and a new track with the fixed 1 m gate; a fresh track
    (std ~5 cm) keeps a gate of about 1 m."""
    for gate_sigma, same in ((0.0, False), (3.0, True)):
        tracker = ObstacleTracker(TrackingConfig(init_velocity_std=0.2))
        assert tracker.associate([(2.0, 2.0, 0.0)], 1.0, gate_sigma) == [0]
        tracker.predict(8.0)
        ids = tracker.associate([(3.5, 2.0, 8.0)], 1.0, gate_sigma)
        assert (ids == [0]) is same, (gate_sigma, ids)
    fresh = ObstacleTracker(TrackingConfig())
    fresh.associate([(0.0, 0.0, 0.0)], 1.0, 3.0)
    assert fresh.associate([(1.3, 0.0, 0.0)], 1.0, 3.0) == [1]  # 1.3 m > 1 + 3 x 0.05 m


def test_reach_speed_grows_r_th_with_the_time_unseen_even_for_a_confident_static_track() -> None:
    """A track seen static for many scans is confident in its velocity: its sigma radius barely
    grows between looks. With reach_speed_mps = v, r_th = 1 + max(2 sigma, v (t - t_last)): the
    distance an obstacle that starts moving right after the last look can have come, reset by
    the next measurement."""
    cfg = dict(meas_std_m=MEAS_STD, accel_std=0.01, radius_rule="sigma", radius_sigma=2.0)
    plain = ObstacleTrack(TrackingConfig(**cfg), (3.0, 1.0), 0.0)
    reach = ObstacleTrack(TrackingConfig(**cfg, reach_speed_mps=0.2), (3.0, 1.0), 0.0)
    for tr in (plain, reach):
        for k in range(1, 6):  # five looks 2 s apart at a static obstacle
            tr.predict(2.0 * k)
            tr.update((3.0, 1.0), 2.0 * k)
    assert reach.r_th == pytest.approx(plain.r_th)  # just seen: the Gaussian radius
    for tr in (plain, reach):
        tr.predict(18.0)  # 8 s unseen
    assert plain.r_th < 2.0  # the filter alone: 1.76 m
    assert reach.r_th == pytest.approx(1.0 + 0.2 * 8.0, rel=1e-9)
    reach.update((3.0, 1.0), 18.0)
    assert reach.r_th < 1.5  # seen again: back to the Gaussian radius


def test_the_two_scan_start_velocity_variance_over_the_gap_follows_its_rule() -> None:
    """Cov(v) of the two-scan start is 2 R / dt^2 plus the velocity change over half the gap:
    (a dt / 2)^2 with the acceleration held ("held", the default), a^2 Ts dt / 2 with the
    filter's own white acceleration predicted every Ts. At an 8 s gap: std 0.2 against 0.045 m/s."""
    a, r, dt = 0.05, MEAS_STD**2, 8.0
    for ts, extra in ((None, (a * dt / 2) ** 2), (TS, a**2 * TS * dt / 2)):
        cfg = TrackingConfig(accel_std=a, meas_std_m=MEAS_STD, start_gap_period_s=ts)
        track = ObstacleTrack(cfg, (6.0, 3.0), 0.0)
        track.update((5.0, 3.0), dt)  # no prediction in between: the start's own covariance
        np.testing.assert_allclose(track.kf.P[2, 2], 2 * r / dt**2 + extra, rtol=1e-12)
        np.testing.assert_allclose(track.velocity, [-1.0 / dt, 0.0], atol=1e-12)
    assert math.sqrt((a * dt / 2) ** 2) == pytest.approx(0.2) and math.sqrt(a**2 * TS * dt / 2) < 0.045


def test_largest_eigenvalue_closed_form_is_lapacks() -> None:
    """The safety radius's delta in closed form agrees with LAPACK's eigvalsh (which reads the
    lower triangle) to a few ulp, on random covariances from round to nearly singular."""
    rng = np.random.default_rng(3)
    for _ in range(2000):
        a = rng.normal(size=(2, 2)) * 10.0 ** rng.uniform(-4, 1)
        p = a @ a.T + np.diag(rng.uniform(0, 1e-3, 2))
        p[0, 1] += rng.normal() * 1e-18  # filterpy's products are symmetric only to rounding
        want = float(np.linalg.eigvalsh(p)[-1])
        assert largest_eigenvalue_2x2(p) == pytest.approx(want, rel=1e-13)
