"""The vehicle's software behind one object: what would run on the real UBVMS.

    camera frames ──on_pose──▶ ESO ──┐
    sonar scans ──on_scan──▶ Kalman tracks (association, start, drop) ──┤
                                      control(t) ──▶ guidance ──▶ NMPC ──▶ allocation ──▶ Command

The autopilot sees measurements only, each with its time stamp: a camera frame's pose (or None
for a frame that gave none), and a finished sonar scan's world-frame detections. It keeps its
own history of the inputs it applied, so the ESO is integrated over each frame interval with
what was applied then (frames arrive late). ``believed_pose(t)`` is the pose it believes at t,
which a scanning sonar uses to place its echoes in the world, as a real one does.

It imports NumPy, SciPy, CasADi and filterpy only (through the other controllers/ modules):
nothing of the twin, the sensors, MuJoCo, OpenCV or Rerun (tests/test_boundaries.py).

Any object with ``on_pose``, ``believed_pose``, ``on_scan`` and ``control`` can stand in for
it in the twin's loop (``twin.run.loop.ClosedLoop(scenario, controller=...)``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from controllers.allocation import FinMap
from controllers.degraded import DEGRADED_MODES, DeadReckoner, dead_reckoning_growth_m, evasive_wrench
from controllers.eso import EsoGains, ExtendedStateObserver
from controllers.guidance import SplinePath, horizon_reference, progress_target
from controllers.model import ModelParams
from controllers.nmpc import Nmpc, NmpcConfig, NmpcResult
from controllers.tracking import ObstacleTracker, TrackingConfig

# The reference runs this far past the path's end, so the vehicle is not pulled to a stop on
# the goal (docs/method.md §12.19).
PATH_EXTENSION_M = 5.0
# The evasive plan steers towards the path point this far ahead of the closest one (m).
EVASIVE_TARGET_AHEAD_M = 1.5


@dataclass(frozen=True)
class AutopilotConfig:
    """Everything the scenario's ``[controller]`` section sets, resolved (SI units).

    ``track_timeout_s``: a track not updated for this long is dropped (None: never).
    ``gate_m``, ``gate_sigma``: a detection farther than gate_m + gate_sigma * (the track's
    position std) from every track starts a new one (m; ObstacleTracker.associate).
    ``obstacle_slots``: how many tracks (the nearest) the NMPC takes.
    ``max_failed_solves``: failed or late solves in a row (each applies the previous plan's
    next input) after which the fins stop until a solve succeeds in time.
    ``pose_timeout_s``: the fins stop while the last pose is older than this (s).
    ``degraded_mode``: what the two limits above do: "stop" (the fins stop, the paper's) or
    "avoid" (dead reckoning on the ESO while the pose is old, the evasive plan after failed
    solves; controllers/degraded.py; without the ESO an old pose still stops the fins).
    ``enforce_wall_deadline``: a solve whose measured time exceeds Ts is late too (else only
    counted; only injected slow solves are late, so runs repeat).
    """

    model: ModelParams
    fins: FinMap
    eso_gains: EsoGains
    tracking: TrackingConfig
    nmpc: NmpcConfig
    use_eso: bool = True
    use_prior: bool = True
    reference_lead_m: float = 0.0
    gate_m: float = 1.0
    gate_sigma: float = 0.0
    track_timeout_s: float | None = None
    obstacle_slots: int = 1
    max_failed_solves: int = 5
    pose_timeout_s: float = 1.0
    enforce_wall_deadline: bool = False
    degraded_mode: str = "stop"

    def __post_init__(self) -> None:
        if self.degraded_mode not in DEGRADED_MODES:
            raise ValueError(f"degraded_mode = {self.degraded_mode!r}: must be one of {DEGRADED_MODES}")


class NmpcSolver(Protocol):
    """What the planner needs of its NMPC: :class:`controllers.nmpc.Nmpc` is one; the twin wraps
    one with its injected solver faults (twin.run.faults.FaultyNmpc), and any model predictive
    controller with the same two methods can stand in."""

    def reset(self) -> None: ...

    def solve(
        self,
        x0: np.ndarray,
        d_hat: np.ndarray,
        u_prev: np.ndarray,
        xref: np.ndarray,
        obstacles_now: np.ndarray,
        obstacles_pred: np.ndarray,
        r_th: np.ndarray,
        use_prior: bool,
    ) -> NmpcResult: ...


NmpcFactory = Callable[[AutopilotConfig], NmpcSolver]


def default_nmpc(config: AutopilotConfig) -> Nmpc:
    """The paper's NMPC for a configuration (the planner's default)."""
    return Nmpc(config.nmpc, config.model, config.fins)


class NmpcPool:
    """NMPCs kept for the next run with the same configuration (a factory like
    :func:`default_nmpc`): a study worker builds IPOPT's problem or loads the generated
    solver's library once per configuration instead of once per run.

    An NMPC holds no state of a run but its warm start, which the planner resets when it takes
    one, so a run with a kept NMPC is the run with a new one, bit for bit
    (tests/test_closed_loop.py). One run at a time may use a pool: two planners would share a
    solver. Study workers (twin.study.runner.run_job) keep one.
    """

    def __init__(self, max_kept: int = 8) -> None:
        self.max_kept = max_kept
        self._kept: dict[tuple, Nmpc] = {}
        self.built = 0  # NMPCs built (the rest were kept ones)

    def __call__(self, config: AutopilotConfig) -> Nmpc:
        key = (config.nmpc, config.model, config.fins)
        nmpc = self._kept.pop(key, None)
        if nmpc is None:
            nmpc = default_nmpc(config)
            self.built += 1
        self._kept[key] = nmpc  # the most recent last
        while len(self._kept) > self.max_kept:
            self._kept.pop(next(iter(self._kept)))
        return nmpc


@dataclass
class Health:
    """What the autopilot did about faults, for summary.json's ``faults.autopilot``.

    Counts of control cycles unless named in seconds: ``deadline_misses`` solves that came
    after Ts (injected slow solves, and measured overruns when the deadline is enforced);
    ``wall_overruns`` solves whose measured wall time on this machine exceeded Ts (always
    counted; a machine figure, summary.json's ``nmpc_overruns``); ``failed_solves`` solves
    the solver did not finish (iteration limit, NaN, ...);
    ``fallbacks`` cycles that applied the previous plan's next input instead; ``safe_stops``
    times the fins were stopped after more than max_failed_solves failures in a row, and
    ``safe_stop_s`` the time they stayed stopped; ``pose_timeouts`` / ``pose_lost_s`` the
    same for a pose older than pose_timeout_s (with ``degraded_mode = "avoid"`` the same
    counts are of the evasive plan and of dead reckoning: the fins do not stop);
    ``degraded_s`` the control time with either limit passed (in the stop mode
    safe_stop_s + pose_lost_s); ``coasting_s`` control time with no new pose
    since the previous cycle (the ESO runs on its model); ``stale_frames`` frames that came after
    a newer one (late) and were dropped; ``non_finite_inputs`` solutions with NaN or infinite
    inputs (taken as failed).
    """

    deadline_misses: int = 0
    wall_overruns: int = 0
    failed_solves: int = 0
    fallbacks: int = 0
    safe_stops: int = 0
    safe_stop_s: float = 0.0
    pose_timeouts: int = 0
    pose_lost_s: float = 0.0
    degraded_s: float = 0.0
    coasting_s: float = 0.0
    stale_frames: int = 0
    non_finite_inputs: int = 0

    def as_dict(self) -> dict:
        """The counts, and the durations to the microsecond (sums of Ts)."""
        return {k: round(v, 6) if isinstance(v, float) else v for k, v in self.__dict__.items()}


def _nan3() -> np.ndarray:
    return np.full(3, np.nan)


@dataclass(frozen=True)
class Plan:
    """What one control cycle decided on, for metrics and the recording.

    ``x_pred``: (Np + 1, 6) predicted states or None (no solve); ``obstacles_pred`` (m, Np, 2),
    ``obstacles_now`` (m, 2) and ``r_th`` (m,) are the tracks the NMPC took (m; m; m);
    ``solved``: the solver's success, None when nothing was solved this cycle; ``solve_time_s``
    the solve's duration (s; an injected slow solve's, else measured); ``late``: it came after
    Ts; ``fallback``: the previous plan's next input was applied instead; ``safe_stop``: why the
    fins are stopped ("solver", "pose"), "" when they are not; ``degraded``: what the "avoid"
    degraded mode does this cycle: "pose" (dead reckoning), "solver" (the evasive plan),
    "pose+solver" or "" (always "" in the stop mode).
    """

    x_pred: np.ndarray | None = None
    obstacles_pred: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 2)))
    obstacles_now: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    r_th: np.ndarray = field(default_factory=lambda: np.zeros(0))
    solved: bool | None = None
    status: str = ""
    solve_time_s: float | None = None
    late: bool = False
    fallback: bool = False
    safe_stop: str = ""
    degraded: str = ""


@dataclass(frozen=True)
class Command:
    """The output of one control cycle: the fin frequencies to command [left, right] (Hz), the
    wrench they give [f_u N, f_r N m], the plan, and the estimates it was made from (NaN where
    a controller has none, e.g. before the first pose): the last measured pose [x m, y m, psi
    rad], the velocity [u m/s, v m/s, r rad/s], the disturbance estimate [N, N, N m] and the
    obstacle tracks {id: (position m, velocity m/s, r_th m)}. Only ``fin_hz`` is required."""

    fin_hz: tuple[float, float]
    wrench: tuple[float, float] = (math.nan, math.nan)
    plan: Plan = field(default_factory=Plan)
    pose_measured: np.ndarray = field(default_factory=_nan3)
    velocity: np.ndarray = field(default_factory=_nan3)
    disturbance: np.ndarray = field(default_factory=_nan3)
    tracks: dict[int, tuple[np.ndarray, np.ndarray, float]] = field(default_factory=dict)


@dataclass(frozen=True)
class Estimate:
    """What the vehicle's estimators give at one control cycle: the planner's inputs.

    ``pose_measured``: the last measured pose [x m, y m, psi rad]; ``pose_age_s``: t minus its
    capture time (s); ``state``: the state the NMPC starts from [x, y, psi, u, v, r] (the
    measured pose carried to t with the velocity estimate, or the measured pose itself without
    the ESO); ``velocity`` [u m/s, v m/s, r rad/s] and ``disturbance`` [N, N, N m]: the ESO's
    (differentiated pose and zero without it); ``obstacles`` (m, 5): the tracks the NMPC takes,
    the nearest ``obstacle_slots`` in the order it takes them, each [x m, y m, vx m/s, vy m/s,
    r_th m] at t (with ``use_prior`` off: the position at the last scan and zero velocity);
    ``tracks``: every track {id: (position m, velocity m/s, r_th m)}.
    """

    pose_measured: np.ndarray
    pose_age_s: float
    state: np.ndarray
    velocity: np.ndarray
    disturbance: np.ndarray
    obstacles: np.ndarray
    tracks: dict[int, tuple[np.ndarray, np.ndarray, float]]


def obstacle_horizon(obstacles: np.ndarray, n: int, ts: float, use_prior: bool) -> np.ndarray:
    """Obstacle positions over the NMPC's horizon (m, n, 2) in m from Estimate.obstacles rows
    [x, y, vx, vy, r_th]: p + k ts v for k = 1..n (eq. 17), the position held without the prior
    (the same arithmetic as controllers.tracking.ObstacleTrack.predict_horizon)."""
    now, vel = obstacles[:, 0:2], obstacles[:, 2:4]
    if not use_prior:
        return np.repeat(now[:, None, :], n, axis=1)
    k = np.arange(1, n + 1, dtype=float)
    return now[:, None, :] + (k * ts)[None, :, None] * vel[:, None, :]


def carry_pose(pose: np.ndarray, velocity: np.ndarray, dt: float) -> np.ndarray:
    """A measured pose [x m, y m, psi rad] carried dt (s) ahead with the body-frame velocity
    [u m/s, v m/s, r rad/s]; the pose itself when dt is not positive."""
    if dt <= 0.0:
        return pose
    c, s = math.cos(pose[2]), math.sin(pose[2])
    u, v, r = velocity[0], velocity[1], velocity[2]
    return pose + dt * np.array([c * u - s * v, s * u + c * v, r])


class Planner:
    """The deciding half of the paper's autopilot: guidance along the path, the NMPC, the
    fallback to the previous plan and the safe stops, and the fin allocation. It works from an
    :class:`Estimate` only, so it can run on an environment's observation as well
    (twin.env.AutopilotPolicy); :class:`Autopilot` pairs it with the estimators.

    Args:
        config, waypoints, desired_speed_mps, make_nmpc: as :class:`Autopilot`'s.
        health: where the fault counts go (default a new one).
    """

    def __init__(
        self,
        config: AutopilotConfig,
        waypoints: Sequence[Sequence[float]],
        desired_speed_mps: float,
        health: Health | None = None,
        make_nmpc: NmpcFactory | None = None,
    ) -> None:
        self.config = config
        self.path = SplinePath(waypoints, extension_m=PATH_EXTENSION_M)
        self.desired_speed_mps = float(desired_speed_mps)
        self.ts_s = config.nmpc.ts_s
        self.health = health if health is not None else Health()
        self._make_nmpc = make_nmpc or default_nmpc
        self._nmpc: NmpcSolver | None = None
        self.reset()

    @property
    def nmpc(self) -> NmpcSolver:
        """The NMPC, built on first use (a solver build takes about 0.6 s: an environment whose
        policy is not the NMPC never builds one)."""
        if self._nmpc is None:
            self._nmpc = self._make_nmpc(self.config)
            self._nmpc.reset()
        return self._nmpc

    def reset(self) -> None:
        """A new run: progress, plans, failure counts and the solver's warm start start over
        (the solver itself is kept)."""
        if self._nmpc is not None:
            self._nmpc.reset()
        self._s_est = 0.0
        self._s_ref = 0.0
        self._plan_moves = np.zeros((self.config.nmpc.moves, 2))  # the last plan solved in time
        self._plan_age = 0  # cycles since it was made
        self._failures = 0  # failed or late solves in a row
        self._stopped = ""  # why the fins are stopped now ("" = they are not)
        self.solver_wall_s = 0.0  # wall time in the NMPC's solve() calls this run (s, measured)

    def _solve(
        self,
        x0: np.ndarray,
        d_hat: np.ndarray,
        tau: np.ndarray,
        xref: np.ndarray,
        now: np.ndarray,
        pred: np.ndarray,
        r_th: np.ndarray,
    ) -> tuple[NmpcResult, float, bool]:
        """One solve: the result, its duration on the vehicle's computer (s) and whether it came
        after Ts. Every solve is timed: a measured time past Ts is an overrun (counted; late
        only with ``enforce_wall_deadline``); a computer time the solver reports itself
        (``NmpcResult.computer_time_s``, an injected slow solve's) past Ts is late."""
        cfg = self.config
        res = self.nmpc.solve(x0, d_hat, tau, xref, now, pred, r_th, cfg.use_prior)
        h = self.health
        self.solver_wall_s += res.solve_time_s
        overrun = res.solve_time_s > self.ts_s
        h.wall_overruns += overrun
        reported = res.computer_time_s
        late = (reported is not None and reported > self.ts_s) or (cfg.enforce_wall_deadline and overrun)
        return res, reported if reported is not None else res.solve_time_s, late

    def _decide(self, pose_age_s: float, res: NmpcResult, late: bool) -> tuple[np.ndarray, bool, str]:
        """The input to apply [f_u N, f_r N m], whether it is the previous plan's (a fallback),
        and why the fins stop ("" = they run)."""
        cfg, h = self.config, self.health
        finite = bool(np.all(np.isfinite(res.u)))
        h.non_finite_inputs += not finite
        ok = bool(res.success) and finite
        h.failed_solves += not ok
        h.deadline_misses += late
        if ok and not late:
            self._plan_moves = res.moves.copy()
            self._plan_age = 0
            self._failures = 0
            u, fallback = res.u, False
        else:
            # The previous plan's next input (held at its last move): what a real autopilot has
            # at the deadline when no new plan has come.
            self._failures += 1
            self._plan_age += 1
            u = self._plan_moves[min(self._plan_age, len(self._plan_moves) - 1)]
            fallback = True
            h.fallbacks += 1
        stop = ""
        if self._failures > cfg.max_failed_solves:
            stop = "solver"
        elif pose_age_s > cfg.pose_timeout_s:
            stop = "pose"
        if stop:  # counted alike in both modes: in "avoid" the fins keep going (plan())
            if self._stopped != stop:
                if stop == "solver":
                    h.safe_stops += 1
                else:
                    h.pose_timeouts += 1
            if stop == "solver":
                h.safe_stop_s += self.ts_s
            else:
                h.pose_lost_s += self.ts_s
            h.degraded_s += self.ts_s
        self._stopped = stop
        return u, fallback, stop

    def plan(self, t: float, est: Estimate, tau: np.ndarray) -> tuple[tuple[float, float], Plan]:
        """One decision at t (s) from the estimate and the wrench applied since the last cycle
        ``tau`` [f_u N, f_r N m]: the fin frequencies [left, right] (Hz) and the plan."""
        cfg = self.config
        n, ts = cfg.nmpc.horizon, self.ts_s
        x0, d_hat = est.state, est.disturbance
        x_m, y_m, psi_m = x0[0], x0[1], x0[2]
        u_ref = self.desired_speed_mps
        self._s_est, _ = self.path.closest(x_m, y_m, s_hint=self._s_est)
        self._s_ref = progress_target(self._s_est, self._s_ref, u_ref * ts, cfg.reference_lead_m)
        ref3 = self.path.reference(self._s_ref, n + 1, u_ref * ts, psi_near=psi_m)
        xref = horizon_reference(ref3, u_ref, ts, cfg.model, d_hat[1])
        obs = est.obstacles
        pred = obstacle_horizon(obs, n, ts, cfg.use_prior)
        now, r_th = obs[:, 0:2], obs[:, 4]
        res, solve_s, late = self._solve(x0, d_hat, tau, xref, now, pred, r_th)
        u, fallback, stop = self._decide(est.pose_age_s, res, late)
        degraded = ""
        pose_old = est.pose_age_s > cfg.pose_timeout_s
        # Without the ESO there is nothing to dead-reckon with: an old pose still stops the fins.
        if cfg.degraded_mode == "avoid" and (cfg.use_eso or not pose_old):
            solver_bad = stop == "solver"  # _decide puts the failed solves first
            degraded = "+".join(w for w, on in (("pose", pose_old), ("solver", solver_bad)) if on)
            if solver_bad:  # the evasive plan, not the fins off
                fins = cfg.fins
                target = self.path.point(self._s_est + EVASIVE_TARGET_AHEAD_M)
                u = evasive_wrench(
                    x0,
                    obs,
                    (target[0], target[1]),
                    cfg.model,
                    self.desired_speed_mps,
                    2.0 * fins.max_thrust_n,
                    2.0 * fins.lever_arm_m * fins.max_thrust_n,
                    d_hat,
                )
            stop = ""
        freqs = (0.0, 0.0) if stop else cfg.fins.to_frequencies(*u)
        plan = Plan(
            res.x_pred,
            pred,
            now,
            r_th,
            bool(res.success),
            res.status,
            solve_s,
            late,
            fallback,
            stop,
            degraded,
        )
        return freqs, plan


class Autopilot:
    """The paper's stack: tanh ESOs, per-obstacle Kalman filters, spline guidance, the CasADi
    NMPC with the logistic collision cost, and the fin allocation.

    The estimators are here (``on_pose``, ``on_scan``, :meth:`estimate`); the decision is the
    :class:`Planner`'s. ``control`` is one whole cycle; a learning environment (twin.env) uses
    :meth:`estimate` and :meth:`apply` with a policy of its own in between.

    Args:
        config: the resolved ``[controller]`` settings.
        waypoints: the planner's [x, y] points (m, world frame).
        desired_speed_mps: the surge speed along the path (m/s).
        make_nmpc: builds the NMPC from the configuration, on first use (default
            :func:`default_nmpc`; the twin passes one that injects its solver faults).
    """

    def __init__(
        self,
        config: AutopilotConfig,
        waypoints: Sequence[Sequence[float]],
        desired_speed_mps: float,
        make_nmpc: NmpcFactory | None = None,
    ) -> None:
        self.config = config
        self.health = Health()
        self.planner = Planner(config, waypoints, desired_speed_mps, self.health, make_nmpc)
        self.path = self.planner.path
        self.desired_speed_mps = self.planner.desired_speed_mps
        self.eso = ExtendedStateObserver(config.model, config.eso_gains)
        self.tracker = ObstacleTracker(config.tracking)
        self.ts_s = config.nmpc.ts_s
        self.initialised = False  # a first pose has come
        self.t_eso = 0.0  # the time the ESO state refers to: the last frame's capture time
        self.last_pose = np.full(3, np.nan)  # the last measured pose
        self.t_measured = 0.0  # its capture time
        self._inputs: list[tuple[float, tuple[float, float]]] = [(0.0, (0.0, 0.0))]  # (since, input)
        self.held: dict[int, np.ndarray] = {}  # each track's last measured position (no prior)
        self._tau = np.zeros(2)  # the wrench applied since the last cycle
        self._freqs = (0.0, 0.0)
        self._last_ctrl_pose: tuple[np.ndarray, float] | None = None  # last new pose a cycle saw
        self._diff_vel = np.zeros(3)  # the differentiated-pose velocity (no ESO)
        self._pose_seen = -math.inf  # the capture time of the newest pose the last cycle had
        self._eso_version = 0  # counts the ESO's changes (the dead reckoner copies it anew)
        self._dead = DeadReckoner(self.eso, lambda a, b: self._segments(a, b, forget=False))

    @property
    def nmpc(self) -> NmpcSolver:
        """The planner's NMPC."""
        return self.planner.nmpc

    @property
    def solver_wall_s(self) -> float:
        """Wall time in the NMPC's solve() calls since the planner's last reset (s, measured)."""
        return self.planner.solver_wall_s

    @property
    def fin_hz(self) -> tuple[float, float]:
        """The fin frequencies [left, right] (Hz) commanded last."""
        return self._freqs

    @property
    def wrench(self) -> tuple[float, float]:
        """The wrench they give [f_u N, f_r N m] (the autopilot's fin map)."""
        return (float(self._tau[0]), float(self._tau[1]))

    # ------------------------------------------------------------------------------ camera
    def _segments(self, a: float, b: float, forget: bool = True) -> list[tuple[float, float, float]]:
        """(f_u, f_r, duration) pieces of the applied input over [a, b] (s); forgets the inputs
        older than a unless told not to (the dead reckoner, which runs ahead of the ESO)."""
        ins = self._inputs
        while forget and len(ins) > 1 and ins[1][0] <= a:
            ins.pop(0)
        out = []
        for i, (t0, (f_u, f_r)) in enumerate(ins):
            t1 = ins[i + 1][0] if i + 1 < len(ins) else math.inf
            lo, hi = max(a, t0), min(b, t1)
            if hi > lo:
                out.append((f_u, f_r, hi - lo))
        return out

    def on_pose(self, t_capture: float, pose: np.ndarray | None) -> None:
        """A camera frame captured at ``t_capture`` (s) was delivered: its pose [x m, y m, psi
        rad], or None when the frame gave none (the ESO then coasts over the interval)."""
        if pose is None:
            if self.initialised and t_capture > self.t_eso:
                for f_u, f_r, d in self._segments(self.t_eso, t_capture):
                    self.eso.coast(f_u, f_r, d)
                self.t_eso = t_capture
                self._eso_version += 1
            return
        if self.initialised and t_capture <= self.t_measured:
            self.health.stale_frames += 1  # a late frame after a newer one: the ESO is past it
            return
        self.last_pose = np.array(pose, dtype=float)
        self.t_measured = t_capture
        if not self.initialised:
            self.eso.reset(*self.last_pose)
            self.initialised = True
        elif t_capture > self.t_eso:
            self.eso.update_segments(*self.last_pose, self._segments(self.t_eso, t_capture))
        self.t_eso = t_capture
        self._eso_version += 1

    def _dead_reckoning(self, t: float) -> bool:
        """Whether the vehicle dead-reckons at t (s): the "avoid" degraded mode, with the ESO,
        and the last pose older than pose_timeout_s."""
        cfg = self.config
        return cfg.degraded_mode == "avoid" and cfg.use_eso and t - self.t_measured > cfg.pose_timeout_s

    def believed_pose(self, t: float) -> tuple[np.ndarray, np.ndarray] | None:
        """The pose [x m, y m, psi rad] believed at t (s), the last measured one carried to t with
        the ESO's velocity estimate, and that velocity [u, v, r]; None before the first pose.
        Dead reckoning (:meth:`_dead_reckoning`): the ESO coasted to t, its pose and velocity."""
        if not self.initialised:
            return None
        if self._dead_reckoning(t):
            eso = self._dead.at(t, self.t_eso, self._eso_version)
            return eso.pose, eso.velocity
        vel = self.eso.velocity
        return carry_pose(self.last_pose, vel, t - self.t_measured), vel

    # ------------------------------------------------------------------------------- sonar
    def on_scan(self, t: float, detections: Sequence[tuple[float, float, float]]) -> list[int]:
        """A sonar scan finished at t (s) with these world-frame detections (x m, y m, stamp s):
        association to the tracks (gated, one detection a track), Kalman updates, new tracks,
        then the tracks not updated for ``track_timeout_s`` are dropped.

        Returns:
            The track id each detection went to, in order (a new id: a new track).
        """
        ids = (
            self.tracker.associate(list(detections), self.config.gate_m, self.config.gate_sigma)
            if detections
            else []
        )
        for oid in ids:
            self.held[oid] = self.tracker.tracks[oid].position.copy()
        if self.config.track_timeout_s is not None:
            for oid in self.tracker.drop_stale(t, self.config.track_timeout_s):
                self.held.pop(oid, None)
        return ids

    # ----------------------------------------------------------------------------- control
    def _nmpc_obstacles(self, xy: np.ndarray) -> np.ndarray:
        """The tracks the NMPC sees, the nearest ``obstacle_slots``: rows [x, y, vx, vy, r_th]
        (m, m/s, m), in ascending id order unless some were left out (then nearest first)."""
        ids = sorted(self.tracker.tracks)
        if not ids:
            return np.zeros((0, 5))
        tracks = [self.tracker.tracks[i] for i in ids]
        if self.config.use_prior:
            now = np.array([tr.position for tr in tracks])
            vel = np.array([tr.velocity for tr in tracks])
        else:
            now = np.array([self.held[i] for i in ids])
            vel = np.zeros_like(now)
        rows = np.column_stack([now, vel, [tr.r_th for tr in tracks]])
        if len(ids) > self.config.obstacle_slots:
            keep = np.argsort(np.hypot(now[:, 0] - xy[0], now[:, 1] - xy[1]))[: self.config.obstacle_slots]
            rows = rows[keep]
        return rows

    def estimate(self, t: float) -> Estimate | None:
        """The estimation half of one control cycle at t (s): the believed state, the
        disturbance and the obstacles for the planner; None before the first pose. Call it once
        a cycle (it counts coasting cycles and moves the tracks' filters to t)."""
        if not self.initialised:
            return None
        cfg = self.config
        meas = self.last_pose
        if self.t_measured <= self._pose_seen:
            self.health.coasting_s += self.ts_s  # no new pose since the last cycle: the ESO's model only
        self._pose_seen = self.t_measured
        if cfg.use_eso:
            est, vel = self.believed_pose(t)  # type: ignore[misc]
            x_m, y_m, psi_m = est
            d_hat = self.eso.disturbance_force
        else:
            # Velocities from differentiating the pose: between the two latest frames this cycle
            # has seen, over their capture times (held if no new frame came).
            x_m, y_m, psi_m = meas
            last = self._last_ctrl_pose
            if last is not None and self.t_measured > last[1]:
                dp = meas - last[0]
                dp[2] = (dp[2] + math.pi) % (2.0 * math.pi) - math.pi  # across +-pi
                dp /= self.t_measured - last[1]
                cps, sps = math.cos(psi_m), math.sin(psi_m)
                self._diff_vel = np.array([cps * dp[0] + sps * dp[1], -sps * dp[0] + cps * dp[1], dp[2]])
            vel = self._diff_vel
            d_hat = np.zeros(3)
        if self._last_ctrl_pose is None or self.t_measured > self._last_ctrl_pose[1]:
            self._last_ctrl_pose = (meas.copy(), self.t_measured)
        self.tracker.predict(t)
        tracks = {
            oid: (tr.position.copy(), tr.velocity.copy(), float(tr.r_th))
            for oid, tr in self.tracker.tracks.items()
        }
        obstacles = self._nmpc_obstacles(np.array([x_m, y_m]))
        if self._dead_reckoning(t) and len(obstacles):
            # The dead-reckoned position may be off: every safety radius grows by as much.
            obstacles = obstacles.copy()
            obstacles[:, 4] += dead_reckoning_growth_m(t - self.t_measured)
        return Estimate(
            pose_measured=meas.copy(),
            pose_age_s=t - self.t_measured,
            state=np.array([x_m, y_m, psi_m, *vel]),
            velocity=np.array(vel, dtype=float),
            disturbance=np.array(d_hat, dtype=float),
            obstacles=obstacles,
            tracks=tracks,
        )

    def apply(self, t: float, fin_hz: tuple[float, float]) -> None:
        """The fin frequencies [left, right] (Hz) commanded at t (s), whoever decided them: the
        ESO integrates the wrench they give from t on."""
        self._freqs = (float(fin_hz[0]), float(fin_hz[1]))
        self._tau = np.array(self.config.fins.to_wrench(*self._freqs))
        self._inputs.append((float(t), (float(self._tau[0]), float(self._tau[1]))))

    def control(self, t: float) -> Command:
        """One control cycle at t (s): the state estimate, the path reference, the NMPC, the fin
        frequencies. Before the first pose the fins stay off."""
        est = self.estimate(t)
        if est is None:  # no pose yet: the fins stay off
            plan = Plan(obstacles_pred=np.zeros((0, self.config.nmpc.horizon, 2)), status="no pose")
            return Command(self._freqs, self.wrench, plan)
        freqs, plan = self.planner.plan(t, est, self._tau)
        self.apply(t, freqs)
        return Command(
            self._freqs,
            self.wrench,
            plan,
            est.pose_measured,
            est.velocity,
            est.disturbance,
            est.tracks,
        )
