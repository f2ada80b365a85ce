"""Obstacle tracking: one constant-velocity Kalman filter per obstacle (docs/method.md §5-§6, the
paper's eq. 14-17).

Each filter is *predicted* every control cycle and *updated* only when a sonar scan completes, so
between scans its position covariance grows and with it the robust safety radius

    r_th,i(t) = r_th + growth * delta_i(t),   delta_i = largest eigenvalue of P_i[:2, :2]   (m^2)

(the paper's growth of 10 therefore has units 1/m). Over the NMPC horizon an obstacle is extrapolated
with the filter's velocity, p + k Ts v (eq. 17), or, "without priori", held at its current position.

Units: positions m, velocities m/s, times s. State [x, y, vx, vy] in the world frame.
As docs/method.md §12.15 says, a track starts from two scans: its velocity is the finite difference of the
first two measured positions rather than an arbitrary zero that would be extrapolated with confidence.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.optimize import linear_sum_assignment

# Sonar measures position only.
_H = np.hstack([np.eye(2), np.zeros((2, 2))])


@dataclass(frozen=True)
class TrackingConfig:
    """Tuning of the obstacle filters and of the robust radius (SI units)."""

    accel_std: float = 0.04  # white-acceleration process noise (m/s^2) of the constant-velocity model
    meas_std_m: float = 0.05  # position measurement noise std (m)
    r_th_m: float = 1.0  # base safety radius r_th (m)
    growth: float = 10.0  # r_th,i = r_th + growth * delta_i (paper: 10), 1/m since delta is in m^2
    # Upper bound of r_th,i (m); inf = the paper's unbounded growth. A radius that grows past the
    # vehicle leaves it where the logistic cost is flat, with no gradient to leave by.
    r_th_max_m: float = math.inf
    # How r_th,i grows with the position uncertainty: "paper", r_th + growth * delta_i (delta in
    # m^2); "sigma", r_th + sigma * sqrt(delta_i), the radius grown by that many standard
    # deviations of the position (m): linear in the time since the last look for a track whose
    # velocity is uncertain, where the paper's variance grows with its square.
    radius_rule: str = "paper"
    radius_sigma: float = 2.0
    init_velocity_std: float = 0.2  # velocity std of a track's first estimate (m/s)
    # Reachability (not the paper's): r_th,i grows at least by this speed times the time since the
    # track's last measurement (m/s; 0 = off). A track that looks static is confident in its
    # velocity, so its variance barely grows, yet the obstacle may start moving at any time: at a
    # look every 8 s one starting at 0.15 m/s comes 1.2 m closer unseen.
    reach_speed_mps: float = 0.0
    # The two-scan velocity start needs this much time between the two measurements (s): a
    # sector-scanning sonar sees an obstacle near the sector's edge at the end of one sweep and
    # again at the start of the next, a fraction of a second later, and a finite difference over
    # that gap is mostly noise (2 R / dt^2 in the velocity variance).
    min_start_baseline_s: float = 1.0
    # The two-scan start's velocity variance for the velocity change over the gap dt (not the
    # paper's: it starts no velocity): None, (accel_std dt / 2)^2, an acceleration held over the
    # half gap; a period Ts (s), accel_std^2 Ts dt / 2, the filter's own white-acceleration
    # model predicted every Ts (_process_noise) over the half gap. At an 8 s look and Ts = 0.2 s
    # that is a std of 0.045 m/s instead of 0.2 m/s.
    start_gap_period_s: float | None = None
    # Manoeuvre detection: a measurement whose normalised innovation squared exceeds this
    # restarts the track from its last two measurements (the two-scan start again). None = off.
    # 13.8 is the chi-square 99.9 % point for 2 degrees of freedom.
    maneuver_nis: float | None = None


@functools.lru_cache(maxsize=64)
def _transition(dt: float) -> np.ndarray:
    """Constant-velocity transition over dt (s) for the state [x, y, vx, vy] (read-only: a
    control cycle predicts over the same Ts every time, so the matrix is built once)."""
    f = np.eye(4)
    f[0, 2] = f[1, 3] = dt
    f.flags.writeable = False
    return f


@functools.lru_cache(maxsize=64)
def _process_noise(dt: float, accel_std: float) -> np.ndarray:
    """Discrete white-noise acceleration Q over dt (s): an acceleration of std accel_std (m/s^2),
    constant over the step and independent per axis (equal to filterpy's
    Q_discrete_white_noise(2, dt, accel_std**2, block_size=2, order_by_dim=False)).

    Note that this model's noise intensity depends on the step: predicting in m steps of dt/m adds a
    velocity variance of accel_std^2 dt^2 / m, not accel_std^2 dt^2. accel_std is thus tuned for the
    control period the filter is predicted at.
    """
    q = accel_std**2 * np.array([[dt**4 / 4.0, dt**3 / 2.0], [dt**3 / 2.0, dt**2]])
    # kron keeps the [x, y, vx, vy] ordering: each 2x2 block of q couples one position with its velocity.
    out = np.kron(q, np.eye(2))
    out.flags.writeable = False  # cached (read-only): built once per step length
    return out


def largest_eigenvalue_2x2(p: np.ndarray) -> float:
    """The largest eigenvalue of the symmetric 2 x 2 block p[:2, :2] (its lower triangle, as
    LAPACK's eigvalsh reads it), in closed form: (a + c) / 2 + hypot((a - c) / 2, b). It agrees
    with ``np.linalg.eigvalsh`` to a few ulp (tests/test_tracking.py) at a tenth of its cost."""
    a, b, c = float(p[0, 0]), float(p[1, 0]), float(p[1, 1])
    return 0.5 * (a + c) + math.hypot(0.5 * (a - c), b)


class ObstacleTrack:
    """One filterpy.kalman.KalmanFilter, state [x, y, vx, vy], constant velocity.

    Attributes:
        kf: the filterpy KalmanFilter (x has shape (4, 1); P is (4, 4), m^2, m^2/s, m^2/s^2).
        n_updates: measurements absorbed, the first one (which started the track) included.
        last_update_t: time stamp (s) of the latest measurement.
    """

    def __init__(self, cfg: TrackingConfig, z: tuple[float, float], t: float) -> None:
        """Start a track from its first measured position z (m) taken at time t (s).

        The velocity is unknown: zero with std cfg.init_velocity_std until a measurement at least
        cfg.min_start_baseline_s later starts it (the two-scan start).
        """
        self.cfg = cfg
        self._r = cfg.meas_std_m**2 * np.eye(2)
        self.kf = KalmanFilter(dim_x=4, dim_z=2)
        self.kf.H = _H.copy()
        self.kf.R = self._r.copy()
        z1 = np.asarray(z, dtype=float).reshape(2)
        self.kf.x = np.concatenate([z1, np.zeros(2)]).reshape(4, 1)
        self.kf.P = np.diag([cfg.meas_std_m**2] * 2 + [cfg.init_velocity_std**2] * 2)
        self.kf.Q = np.zeros((4, 4))
        self._t = float(t)  # time (s) the filter's state refers to
        self._first_z = z1  # kept for the two-scan velocity start
        self._first_t = float(t)
        self._velocity_started = False
        self._last_z, self._last_z_t = z1, float(t)  # the latest measurement (manoeuvre restarts)
        self.restarts = 0
        self.n_updates = 1
        self.last_update_t = float(t)

    # ------------------------------------------------------------------ filter steps

    def predict(self, t: float) -> None:
        """Predict the state to time t (s); a no-op if t is not after the filter's time."""
        dt = float(t) - self._t
        if dt <= 0.0:
            return
        self.kf.predict(F=_transition(dt), Q=_process_noise(dt, self.cfg.accel_std))
        self._t = float(t)

    def update(self, z: tuple[float, float], t: float) -> None:
        """Absorb a sonar measurement z (m) of the position taken at time t (s).

        The filter is first predicted to t. The first measurement at least min_start_baseline_s
        after the track's first sets its velocity from the two positions (two-scan start); the
        others are ordinary Kalman updates. A measurement
        stamped before the filter's time (the filter was already predicted past t) is related to the
        current state through the constant-velocity model, z = p - lag v, instead of being applied
        as if it were taken now, which would bias the position by v * lag.
        """
        self.predict(t)
        z = np.asarray(z, dtype=float).reshape(2)
        t = float(t)
        lag = self._t - t  # >= 0: how far the filter's time is past the measurement's
        if not self._velocity_started and t - self._first_t >= self.cfg.min_start_baseline_s:
            self._start_velocity(z, t, lag)
        else:
            # A repeat at or before the first stamp carries no velocity information, so it is a
            # plain update and the velocity still starts from the next scan.
            if lag > 0.0:
                h = _H.copy()
                h[0, 2] = h[1, 3] = -lag
                # The process noise between the measurement and now enters as extra measurement
                # noise (its correlation with the current state is neglected: lags are short).
                r = self._r + _process_noise(lag, self.cfg.accel_std)[:2, :2]
            else:
                h, r = _H, self._r
            if self._manoeuvre(z, h, r) and t - self._last_z_t >= self.cfg.min_start_baseline_s:
                # The obstacle changed its motion (e.g. started moving): a constant-velocity filter
                # confident in the old velocity would need many scans to follow, so restart it
                # from the last two measurements.
                self._first_z, self._first_t = self._last_z, self._last_z_t
                self._start_velocity(z, t, lag)
                self.restarts += 1
            else:
                self.kf.update(z.reshape(2, 1), R=r, H=h)
        self._last_z, self._last_z_t = z, t
        self.n_updates += 1
        self.last_update_t = max(self.last_update_t, t)

    def _manoeuvre(self, z: np.ndarray, h: np.ndarray, r: np.ndarray) -> bool:
        """True if z is implausible under the filter: normalised innovation squared above the gate."""
        if self.cfg.maneuver_nis is None:
            return False
        y = z - (h @ self.kf.x)[:, 0]
        s = h @ self.kf.P @ h.T + r
        return float(y @ np.linalg.solve(s, y)) > self.cfg.maneuver_nis

    def _start_velocity(self, z2: np.ndarray, t2: float, lag: float) -> None:
        """Two-scan start: state and covariance at t2 from z1 (at t1) and z2, then predicted by lag.

        With z_i = p_i + n_i, n_i ~ N(0, R):  p = z2, v = (z2 - z1) / dt, so
        Cov(p) = R, Cov(p, v) = R / dt, Cov(v) = 2 R / dt^2 + the velocity change over the gap
        (under the white-acceleration model the finite difference is the mid-gap velocity, off from
        v(t2) by a dt / 2). The prior from the first scan is discarded: it holds no velocity information.
        """
        dt = t2 - self._first_t
        r = self.cfg.meas_std_m**2
        v = (z2 - self._first_z) / dt
        ts = self.cfg.start_gap_period_s
        gap = (self.cfg.accel_std * dt / 2.0) ** 2 if ts is None else self.cfg.accel_std**2 * ts * dt / 2.0
        p_cov = np.array([[r, r / dt], [r / dt, 2.0 * r / dt**2 + gap]])
        x = np.concatenate([z2, v]).reshape(4, 1)
        p = np.kron(p_cov, np.eye(2))
        if lag > 0.0:
            f = _transition(lag)
            x = f @ x
            p = f @ p @ f.T + _process_noise(lag, self.cfg.accel_std)
        self.kf.x = x
        self.kf.P = p
        # Keep filterpy's bookkeeping consistent with a completed update.
        self.kf.x_post = x.copy()
        self.kf.P_post = p.copy()
        self._velocity_started = True

    # ------------------------------------------------------------------ estimates

    @property
    def time(self) -> float:
        """The time (s) the filter's state refers to."""
        return self._t

    @property
    def position(self) -> np.ndarray:
        """Estimated position (m), shape (2,), at the filter's latest time."""
        return self.kf.x[:2, 0].copy()

    @property
    def velocity(self) -> np.ndarray:
        """Estimated velocity (m/s), shape (2,)."""
        return self.kf.x[2:, 0].copy()

    @property
    def delta(self) -> float:
        """Uncertainty delta_i (m^2): largest eigenvalue of the position covariance P[:2, :2].

        Called after predict(t) this is the paper's prior (predicted) covariance at t. Right after an
        update it is the posterior, i.e. the prior at the scan time for a vanishing prediction step,
        so the radius drops as soon as a scan arrives instead of one control cycle later.
        """
        return largest_eigenvalue_2x2(self.kf.P)

    @property
    def r_th(self) -> float:
        """Robust safety radius (m): min(r_th + growth * delta_i, r_th_max) (the paper's rule), or
        min(r_th + sigma * sqrt(delta_i), r_th_max) (``radius_rule = "sigma"``); with
        ``reach_speed_mps`` the growth is at least that speed times the time since the last
        measurement (at the filter's latest time)."""
        cfg = self.cfg
        if cfg.radius_rule == "sigma":
            grow = cfg.radius_sigma * math.sqrt(self.delta)
        else:
            grow = cfg.growth * self.delta
        if cfg.reach_speed_mps:
            grow = max(grow, cfg.reach_speed_mps * max(0.0, self._t - self.last_update_t))
        return min(cfg.r_th_m + grow, cfg.r_th_max_m)

    def predict_horizon(self, n: int, ts: float, use_prior: bool = True) -> np.ndarray:
        """Obstacle positions (m) over the horizon, shape (n, 2): p + k ts v for k = 1..n (eq. 17).

        ts is the NMPC step (s). With use_prior False every row is the current position (the paper's
        "without priori" comparison). The filter itself is not advanced.
        """
        p = self.position
        if not use_prior:
            return np.tile(p, (n, 1))
        k = np.arange(1, n + 1, dtype=float)
        return p[None, :] + (k * ts)[:, None] * self.velocity[None, :]


class ObstacleTracker:
    """Tracks keyed by id. A sensor that knows its obstacles' identities can ``update`` by id;
    the twin's sonars (ideal and scanning alike) deliver anonymous detections, which
    ``associate`` assigns to tracks (gated nearest neighbour, one
    detection per track, solved as an assignment problem) or starts new tracks from.

    Tracks are dropped only on request (``drop_stale``): an obstacle no longer measured keeps a
    growing r_th, and what to do with it is the caller's decision.
    """

    def __init__(self, cfg: TrackingConfig) -> None:
        self.cfg = cfg
        self._tracks: dict[int, ObstacleTrack] = {}
        self._next_id = 0

    def predict(self, t: float) -> None:
        """Predict all tracks to time t (s); call once per control cycle."""
        for track in self._tracks.values():
            track.predict(t)

    def update(self, measurements: dict[int, tuple[float, float]], t: float) -> None:
        """Absorb one scan: measured positions (m) by obstacle id, taken at time t (s).

        Unseen ids start new tracks.
        """
        for oid, z in measurements.items():
            track = self._tracks.get(oid)
            if track is None:
                self._tracks[oid] = ObstacleTrack(self.cfg, z, t)
                self._next_id = max(self._next_id, oid + 1)
            else:
                track.update(z, t)

    def associate(
        self, detections: Sequence[tuple[float, float, float]], gate_m: float, gate_sigma: float = 0.0
    ) -> list[int]:
        """Absorb anonymous detections (x m, y m, stamp s), e.g. one sonar scan's.

        Each detection is compared with every track's position extrapolated to the detection's
        stamp; the pairing that minimises the summed distance (scipy's linear_sum_assignment) is
        kept where a pair is closer than the track's gate, gate_m + gate_sigma * sqrt(delta_i)
        (m; delta_i its position variance, m^2: a track unseen for long, whose obstacle may have
        gone far, takes detections from farther). Every other detection starts a new track.

        Returns:
            The track id each detection went to, in order.
        """
        ids = sorted(self._tracks)
        out = [-1] * len(detections)
        if ids and detections:
            cost = np.empty((len(detections), len(ids)))
            for j, oid in enumerate(ids):
                tr = self._tracks[oid]
                for i, (x, y, t) in enumerate(detections):
                    p = tr.position + (float(t) - tr.time) * tr.velocity
                    cost[i, j] = math.hypot(x - p[0], y - p[1])
            gates = [
                gate_m + gate_sigma * math.sqrt(self._tracks[oid].delta) if gate_sigma else gate_m
                for oid in ids
            ]
            rows, cols = linear_sum_assignment(cost)
            for i, j in zip(rows, cols, strict=True):
                if cost[i, j] <= gates[j]:
                    x, y, t = detections[i]
                    self._tracks[ids[j]].update((x, y), t)
                    out[i] = ids[j]
        for i, (x, y, t) in enumerate(detections):
            if out[i] < 0:
                out[i] = self._next_id
                self._tracks[self._next_id] = ObstacleTrack(self.cfg, (x, y), t)
                self._next_id += 1
        return out

    def drop_stale(self, t: float, max_age_s: float) -> list[int]:
        """Drop the tracks not updated for more than max_age_s (s) at time t (s); their ids."""
        gone = [oid for oid, tr in self._tracks.items() if t - tr.last_update_t > max_age_s]
        for oid in gone:
            del self._tracks[oid]
        return gone

    @property
    def tracks(self) -> dict[int, ObstacleTrack]:
        """The tracks by obstacle id (the live dict: do not mutate)."""
        return self._tracks

    def horizon(self, n: int, ts: float, use_prior: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Horizon input of the NMPC for the m tracks in ascending id order.

        Returns positions over the horizon (m, n, 2) in m, current positions (m, 2) in m and
        robust radii r_th (m,) in m.
        """
        ids = sorted(self._tracks)
        pred = np.zeros((len(ids), n, 2))
        cur = np.zeros((len(ids), 2))
        r_th = np.zeros(len(ids))
        for i, oid in enumerate(ids):
            track = self._tracks[oid]
            pred[i] = track.predict_horizon(n, ts, use_prior)
            cur[i] = track.position
            r_th[i] = track.r_th
        return pred, cur, r_th
