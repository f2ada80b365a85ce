"""The closed loop, read like the block diagram:

    twin physics -> sensors -> ESO / KF / guidance -> NMPC -> allocation -> fin commands

Every stage runs on its own clock, counted in physics steps: physics (2 ms),
camera frames (and their delivery latency), sonar pings and scans, and the
control period Ts. The controller sees only measurements, never the truth;
the truth goes to the metrics. twin/sensing.py holds the sensor hand-offs.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from controllers.allocation import FinMap
from controllers.eso import EsoGains, ExtendedStateObserver
from controllers.guidance import SplinePath, horizon_reference, progress_target
from controllers.model import ModelParams
from controllers.nmpc import Nmpc, NmpcConfig
from controllers.tracking import ObstacleTracker, TrackingConfig
from twin.metrics import SafetyMonitor, stats
from twin.scenario import Scenario
from twin.sensing import ObstacleSensing, PoseSensing
from twin.sim import PhysicsDiverged, Twin
from twin.world import ARM_ACTUATORS

if TYPE_CHECKING:  # rerun is imported only when a run records
    from twin.recording import Recorder

# The reference runs this far past the path's end, so the vehicle is not pulled to a stop
# on the goal (PAPER.md section 7).
PATH_EXTENSION_M = 5.0
# Safety and clearance are sampled at 50 Hz, whatever the sensors' rates.
METRICS_PERIOD_S = 0.02
# A [manipulator] schedule entry is applied at the first physics step whose time reaches its t_s
# within this (the simulated time is a sum of time steps, off by rounding).
SCHEDULE_EPS_S = 1e-9
# A real sonar may report objects that are not obstacles; the NMPC gets this many spare slots.
SPARE_OBSTACLE_SLOTS = 1


@dataclass
class RunResult:
    """What a run produced: the summary and the control-rate time series."""

    summary: dict
    columns: list[str]
    rows: np.ndarray


def controller_model(sc: Scenario) -> ModelParams:
    """The NMPC/ESO model: the controller section's values, the plant's where unset."""
    c, v = sc.controller, sc.vehicle
    return ModelParams(
        *(
            getattr(c, k) if getattr(c, k) is not None else getattr(v, k)
            for k in ("m11", "m22", "m33", "d11", "d22", "d33")
        )
    )


def timeseries_columns(n_obstacles: int) -> list[str]:
    """Column names of the time series (documented in the README)."""
    cols = [
        "t",
        "x", "y", "psi", "u", "v", "r",
        "x_meas", "y_meas", "psi_meas",
        "u_hat", "v_hat", "r_hat",
        "tau_du", "tau_dv", "tau_dr",
        "tau_du_hat", "tau_dv_hat", "tau_dr_hat",
        "x_ref", "y_ref", "psi_ref", "s", "cross_track",
        "f_u", "f_r", "fin_left_hz", "fin_right_hz",
        "nmpc_ms", "nmpc_ok",
    ]  # fmt: skip
    for i in range(n_obstacles):
        cols += [
            f"obs{i}_{k}"
            for k in ("x", "y", "vx", "vy", "x_est", "y_est", "vx_est", "vy_est", "r_th", "clearance")
        ]
    cols += [f"arm_{j}" for j in ARM_ACTUATORS]  # last, so that no earlier column moves
    return cols


class ClosedLoop:
    """One scenario run with the paper's stack on the scenario's sensors (one ``run`` each)."""

    def __init__(self, scenario: Scenario, seed: int | None = None) -> None:
        sc = scenario
        self.sc = sc
        self.tw = Twin(sc)
        self.tw.reset(seed)
        self.seed = self.tw.seed
        c = sc.controller
        self.params = controller_model(sc)
        plant_fins = self.tw.world.fins
        self.fins = FinMap(
            c.fin_gain_n_per_hz or plant_fins.gain_n_per_hz,
            c.fin_lever_arm_m or plant_fins.lever_arm_m,
            plant_fins.max_hz,
        )
        self.path = SplinePath(sc.path.waypoints, extension_m=PATH_EXTENSION_M)
        gains = (
            EsoGains.printed(lam=c.eso_lambda)
            if c.eso_gains == "printed"
            else EsoGains.bandwidth(*c.eso_bandwidth_rad_s, lam=c.eso_lambda)
        )
        self.eso = ExtendedStateObserver(self.params, gains)
        self.tracker = ObstacleTracker(
            TrackingConfig(
                accel_std=c.kf_accel_std,
                meas_std_m=c.kf_meas_std_m,
                r_th_m=c.r_th_m,
                growth=c.r_th_growth,
                r_th_max_m=c.r_th_max_m,
                maneuver_nis=c.kf_maneuver_nis,
            )
        )
        n_obs = len(sc.obstacles)
        self.slots = max(1, n_obs if sc.sensors.sonar.mode == "ideal" else n_obs + SPARE_OBSTACLE_SLOTS)
        self.nmpc = Nmpc(
            NmpcConfig(
                ts_s=round(c.ts_s / sc.physics.timestep_s) * sc.physics.timestep_s,  # the loop's Ts
                horizon=c.np,
                moves=c.nc,
                qx=c.qx,
                qu=c.qu,
                q_c=c.q_c,
                q_cp=c.q_cp,
                k=c.k,
                solver=c.solver,
                max_obstacles=self.slots,
            ),
            self.params,
            self.fins,
        )
        self._ran = False
        self.pose = PoseSensing(sc, self.tw, self.eso, self.seed)
        self.obstacles = ObstacleSensing(sc, self.tw, self.tracker, self.seed)

    def run(
        self, progress: Callable[[float, float], None] | None = None, recorder: Recorder | None = None
    ) -> RunResult:
        """Run to the goal or the scenario's duration; ``progress(t, duration)`` is called each
        simulated second; a ``recorder`` (twin/recording.py) gets the scene, frames and plots.
        A physics divergence (twin.sim.PhysicsDiverged) ends the run early with a normal result:
        summary status "diverged" (never a success), the time series up to it."""
        if self._ran:
            raise RuntimeError("a ClosedLoop runs once: make a new one for another run")
        self._ran = True
        try:
            return self._run(progress, recorder)
        finally:
            self.pose.close()

    def _nmpc_obstacles(self, xy: np.ndarray, ts: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The tracks the NMPC sees (the nearest ``slots`` to the vehicle's estimate): horizon
        positions (m, Np, 2), current positions (m, 2) and r_th (m,)."""
        c = self.sc.controller
        ids = sorted(self.tracker.tracks)
        if not ids:
            return np.zeros((0, c.np, 2)), np.zeros((0, 2)), np.zeros(0)
        pred, now, r_th = self.tracker.horizon(c.np, ts, c.use_prior)
        if not c.use_prior:
            now = np.array([self.obstacles.held[i] for i in ids])
            pred = np.repeat(now[:, None, :], c.np, axis=1)
        if len(ids) > self.slots:
            keep = np.argsort(np.hypot(now[:, 0] - xy[0], now[:, 1] - xy[1]))[: self.slots]
            pred, now, r_th = pred[keep], now[keep], r_th[keep]
        return pred, now, r_th

    def _track_of(self, obstacle_xy: np.ndarray) -> int | None:
        """The track nearest a true obstacle (within the gate), for the time series only."""
        best, best_d = None, self.sc.sensors.sonar.gate_m
        for oid, tr in self.tracker.tracks.items():
            d = float(np.hypot(*(tr.position - obstacle_xy)))
            if d <= best_d:
                best, best_d = oid, d
        return best

    def _run(self, progress: Callable[[float, float], None] | None, recorder: Recorder | None) -> RunResult:
        sc, tw, c = self.sc, self.tw, self.sc.controller
        dt = sc.physics.timestep_s
        n_ctrl = max(1, round(c.ts_s / dt))
        n_cam = max(1, round(1.0 / (sc.sensors.camera.frame_rate_hz * dt)))
        n_metric = max(1, round(METRICS_PERIOD_S / dt))
        n_total = round(sc.scenario.duration_s / dt)
        ts = n_ctrl * dt
        n_obs = len(sc.obstacles)
        monitor = SafetyMonitor(sc.vehicle.radius_m, tuple(o.safety_radius_m for o in sc.obstacles))
        u_ref = sc.path.desired_speed_mps
        pose = self.pose

        self.nmpc.reset()
        tau = np.zeros(2)  # the commanded [f_u, f_r], held between control cycles
        freqs = (0.0, 0.0)
        last_ctrl_pose: tuple[np.ndarray, float] | None = None  # the last new pose seen, its time
        diff_vel = np.zeros(3)  # the differentiated-pose velocity (no ESO)
        s_est = s_true = s_ref = 0.0
        rows: list[list[float]] = []
        solve_ms: list[float] = []
        failures = 0
        waiting = 0  # control cycles without a pose yet (the fins stay off)
        cross: list[float] = []
        travelled = 0.0
        prev_xy = tuple(tw.truth()[:2])
        reached = False
        diverged: PhysicsDiverged | None = None
        last_clear = np.full(n_obs, np.nan)
        columns = timeseries_columns(n_obs)
        schedule = [(e.t_s, e.joints()) for e in sc.manipulator.schedule]
        next_entry = 0  # the first schedule entry not applied yet
        radii = tuple(o.radius_m for o in sc.obstacles)
        if recorder is not None:
            s_dense = np.linspace(0.0, self.path.length, max(2, int(self.path.length / 0.05)))
            recorder.start(
                tw.model, np.array([self.path.point(q)[:2] for q in s_dense]), tw.world.vehicle_depth_m
            )
            self.obstacles.on_ping = lambda ping, p: recorder.ping(
                ping.angle_rad, ping.ranges_m, p, self.obstacles.sonar_offset_m
            )
        wall0 = time.perf_counter()
        next_progress = 1.0

        for k in range(n_total + 1):
            truth = tw.truth()
            t = tw.time
            while next_entry < len(schedule) and t >= schedule[next_entry][0] - SCHEDULE_EPS_S:
                tw.set_arm_targets(**schedule[next_entry][1])  # held by the servos until changed
                next_entry += 1
            if k % n_cam == 0:
                pose.capture(t, truth)
            pose.deliver(t)
            if n_obs and k % n_metric == 0 and k > 0:
                last_clear = monitor.sample(truth[0], truth[1], tw.obstacle_states()[:, :2])
            self.obstacles.step(k, t, pose)
            if recorder is not None and recorder.frame_due(t):
                recorder.frame(t, tw.data)
            if k % n_ctrl == 0:
                # --- the controller's view: measurements and estimates only
                if not pose.initialised:
                    waiting += 1
                    res = None
                    vel = d_hat = np.full(3, np.nan)
                    meas = np.full(3, np.nan)
                    pred = np.zeros((0, c.np, 2))
                else:
                    meas = pose.last_pose
                    if c.use_eso:
                        est, vel = pose.state_now(t)
                        x_m, y_m, psi_m = est
                        d_hat = self.eso.disturbance_force
                    else:
                        # Velocities from differentiating the pose: between the two latest frames
                        # this cycle has seen, over their capture times (held if no new frame came).
                        x_m, y_m, psi_m = meas
                        if last_ctrl_pose is not None and pose.t_measured > last_ctrl_pose[1]:
                            dp = meas - last_ctrl_pose[0]
                            dp[2] = (dp[2] + math.pi) % (2.0 * math.pi) - math.pi  # across +-pi
                            dp /= pose.t_measured - last_ctrl_pose[1]
                            cps, sps = math.cos(psi_m), math.sin(psi_m)
                            diff_vel = np.array(
                                [cps * dp[0] + sps * dp[1], -sps * dp[0] + cps * dp[1], dp[2]]
                            )
                        vel = diff_vel
                        d_hat = np.zeros(3)
                    if last_ctrl_pose is None or pose.t_measured > last_ctrl_pose[1]:
                        last_ctrl_pose = (meas.copy(), pose.t_measured)
                    x0 = np.array([x_m, y_m, psi_m, *vel])
                    s_est, _ = self.path.closest(x_m, y_m, s_hint=s_est)
                    s_ref = progress_target(s_est, s_ref, u_ref * ts, c.reference_lead_m)
                    ref3 = self.path.reference(s_ref, c.np + 1, u_ref * ts, psi_near=psi_m)
                    xref = horizon_reference(ref3, u_ref, ts, self.params, d_hat[1])
                    self.tracker.predict(t)
                    pred, now, r_th = self._nmpc_obstacles(np.array([x_m, y_m]), ts)
                    res = self.nmpc.solve(x0, d_hat, tau, xref, now, pred, r_th, c.use_prior)
                    solve_ms.append(res.solve_time_s * 1000.0)
                    failures += not res.success
                    freqs = self.fins.to_frequencies(*res.u)
                    tw.set_fin_frequencies(*freqs)
                    tau = np.array(self.fins.to_wrench(*freqs))
                    pose.note_input(t, tau)

                # --- the truth, for the metrics
                s_true, e_true = self.path.closest(truth[0], truth[1], s_hint=s_true)
                cross.append(abs(e_true))
                travelled += math.hypot(truth[0] - prev_xy[0], truth[1] - prev_xy[1])
                prev_xy = (truth[0], truth[1])
                xr, yr, pr = self.path.point(s_true)
                obs_true = tw.obstacle_states()
                ms = res.solve_time_s * 1000.0 if res is not None else math.nan
                ok = float(res.success) if res is not None else math.nan
                row = [
                    t, *truth, *meas, *vel, *tw.disturbance_now(), *d_hat,
                    xr, yr, pr, s_true, e_true, *tau, *freqs, ms, ok,
                ]  # fmt: skip
                for i in range(n_obs):
                    oid = self._track_of(obs_true[i, :2])
                    tr = self.tracker.tracks.get(oid) if oid is not None else None
                    est = [*tr.position, *tr.velocity, tr.r_th] if tr is not None else [math.nan] * 5
                    row += [*obs_true[i], *est, last_clear[i]]
                row += [*tw.arm_positions()]
                rows.append(row)
                if recorder is not None:
                    x_pred = res.x_pred if res is not None else None
                    recorder.control(dict(zip(columns, row, strict=True)), tw.data, x_pred, pred, radii)
                if self.path.reached_end(truth[0], truth[1], s_true, sc.path.goal_tolerance_m):
                    reached = True
                    break
            if progress is not None and t >= next_progress:
                progress(t, sc.scenario.duration_s)
                next_progress += 1.0
            if k < n_total:
                try:
                    tw.step()
                except PhysicsDiverged as exc:  # the run ends here, with what it has so far
                    diverged = exc
                    break

        wall = time.perf_counter() - wall0
        # MuJoCo may have reset the data (time back to 0): the run lasted until the divergence.
        sim = tw.time if diverged is None else diverged.time_s
        reached = reached and diverged is None
        summary = {
            "success": bool(reached and monitor.collisions == 0),
            "reached_goal": bool(reached),
            "status": "completed" if diverged is None else "diverged",
            "diverged_at_s": None if diverged is None else float(diverged.time_s),
            "divergence": None if diverged is None else diverged.reason,
            "collisions": int(monitor.collisions),
            "contacts": int(tw.contact_counts["obstacles"] + tw.contact_counts["walls"]),
            "clearance_m": float(monitor.min_clearance_m) if n_obs else None,
            "travelled_m": float(travelled),
            "path_length_m": float(self.path.length),
            "cross_track_m": stats(cross, ("mean", "rms", "max")),
            "nmpc_ms": stats(solve_ms, ("median", "p95", "max")),
            "nmpc_failures": int(failures),
            "sim_s": float(sim),
            "wall_s": float(wall),
            "realtime_factor": float(sim / wall) if wall > 0 else None,
            "seed": int(self.seed),
            "scenario": sc.scenario.name,
            "sensors": {
                "camera": self.pose.figures(),
                "sonar": self.obstacles.figures(),
                "control_cycles_without_pose": int(waiting),
            },
        }
        return RunResult(summary, columns, np.array(rows, dtype=float))
