"""The closed loop, read like the block diagram:

    twin physics -> sensors -> ESO / KF / guidance -> NMPC -> allocation -> fin commands

Every stage runs on its own clock, counted in physics steps: physics (2 ms),
camera frames, sonar scans and the control period Ts. The controller sees
only measurements, never the truth; the truth goes to the metrics.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from controllers.allocation import FinMap
from controllers.eso import EsoGains, ExtendedStateObserver
from controllers.guidance import SplinePath, horizon_reference, progress_target
from controllers.model import ModelParams
from controllers.nmpc import Nmpc, NmpcConfig
from controllers.tracking import ObstacleTracker, TrackingConfig
from sensors.ideal import IdealPoseCamera, IdealSonar
from twin.metrics import SafetyMonitor, stats
from twin.rng import component_rng
from twin.scenario import Scenario
from twin.sim import Twin

# The reference runs this far past the path's end, so the vehicle is not pulled to a stop
# on the goal (PAPER.md section 7).
PATH_EXTENSION_M = 5.0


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
    return cols


class ClosedLoop:
    """One scenario run with the paper's stack on ideal sensors."""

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
                accel_std=c.kf_accel_std, meas_std_m=c.kf_meas_std_m, r_th_m=c.r_th_m, growth=c.r_th_growth
            )
        )
        self.nmpc = Nmpc(
            NmpcConfig(
                ts_s=c.ts_s,
                horizon=c.np,
                moves=c.nc,
                qx=c.qx,
                qu=c.qu,
                q_c=c.q_c,
                q_cp=c.q_cp,
                k=c.k,
                solver=c.solver,
                max_obstacles=max(1, len(sc.obstacles)),
            ),
            self.params,
            self.fins,
        )
        cam, son = sc.sensors.camera, sc.sensors.sonar
        self.camera = IdealPoseCamera(cam.noise_std, component_rng(self.seed, "sensors/camera"))
        self.sonar = IdealSonar(son.noise_std_m, son.range_m, component_rng(self.seed, "sensors/sonar"))

    def run(self, progress: Callable[[float, float], None] | None = None) -> RunResult:
        """Run to the goal or the scenario's duration; ``progress(t, duration)`` is called each
        simulated second."""
        sc, tw, c = self.sc, self.tw, self.sc.controller
        dt = sc.physics.timestep_s
        n_ctrl = max(1, round(c.ts_s / dt))
        n_cam = max(1, round(1.0 / (sc.sensors.camera.rate_hz * dt)))
        n_sonar = max(1, round(sc.sensors.sonar.scan_period_s / dt))
        n_total = round(sc.scenario.duration_s / dt)
        ts = n_ctrl * dt
        n_obs = len(sc.obstacles)
        monitor = SafetyMonitor(sc.vehicle.radius_m, tuple(o.safety_radius_m for o in sc.obstacles))
        u_ref = sc.path.desired_speed_mps

        meas = self.camera.measure(*tw.truth()[:3])
        self.eso.reset(*meas)
        self.nmpc.reset()
        tau = np.zeros(2)  # the commanded [f_u, f_r], held between control cycles
        freqs = (0.0, 0.0)
        last_ctrl_pose = meas.copy()
        s_est = s_true = s_ref = 0.0
        held: dict[int, np.ndarray] = {}  # last sonar-updated estimate (the "without priori" obstacle)
        rows: list[list[float]] = []
        solve_ms: list[float] = []
        failures = 0
        cross: list[float] = []
        travelled = 0.0
        prev_xy = tuple(tw.truth()[:2])
        reached = False
        last_clear = np.full(n_obs, np.nan)
        wall0 = time.perf_counter()
        next_progress = 1.0

        for k in range(n_total + 1):
            truth = tw.truth()
            if k % n_cam == 0 and k > 0:
                meas = self.camera.measure(*truth[:3])
                self.eso.update(*meas, tau[0], tau[1], n_cam * dt)
                last_clear = (
                    monitor.sample(truth[0], truth[1], tw.obstacle_states()[:, :2]) if n_obs else last_clear
                )
            t = tw.time
            if n_obs and k % n_sonar == 0 and k > 0:
                detections = self.sonar.scan((truth[0], truth[1]), tw.obstacle_states()[:, :2])
                if detections:
                    self.tracker.update(detections, t)
                    for i in detections:
                        held[i] = self.tracker.tracks[i].position.copy()
            if k % n_ctrl == 0:
                # --- the controller's view: measurements and estimates only
                x_m, y_m, psi_m = meas
                if c.use_eso:
                    vel = self.eso.velocity
                    d_hat = self.eso.disturbance_force
                else:
                    dp = (meas - last_ctrl_pose) / ts if k > 0 else np.zeros(3)
                    cps, sps = math.cos(psi_m), math.sin(psi_m)
                    vel = np.array([cps * dp[0] + sps * dp[1], -sps * dp[0] + cps * dp[1], dp[2]])
                    d_hat = np.zeros(3)
                last_ctrl_pose = meas.copy()
                x0 = np.array([x_m, y_m, psi_m, *vel])
                s_est, _ = self.path.closest(x_m, y_m, s_hint=s_est)
                s_ref = progress_target(s_est, s_ref, u_ref * ts, c.reference_lead_m)
                ref3 = self.path.reference(s_ref, c.np + 1, u_ref * ts, psi_near=psi_m)
                xref = horizon_reference(ref3, u_ref, ts, self.params, d_hat[1])
                self.tracker.predict(t)
                ids = sorted(self.tracker.tracks)
                if ids:
                    pred, now, r_th = self.tracker.horizon(c.np, ts, c.use_prior)
                    if not c.use_prior:
                        now = np.array([held[i] for i in ids])
                        pred = np.repeat(now[:, None, :], c.np, axis=1)
                else:
                    pred, now, r_th = np.zeros((0, c.np, 2)), np.zeros((0, 2)), np.zeros(0)
                res = self.nmpc.solve(x0, d_hat, tau, xref, now, pred, r_th, c.use_prior)
                solve_ms.append(res.solve_time_s * 1000.0)
                failures += not res.success
                freqs = self.fins.to_frequencies(*res.u)
                tw.set_fin_frequencies(*freqs)
                tau = np.array(self.fins.to_wrench(*freqs))

                # --- the truth, for the metrics
                s_true, e_true = self.path.closest(truth[0], truth[1], s_hint=s_true)
                cross.append(abs(e_true))
                travelled += math.hypot(truth[0] - prev_xy[0], truth[1] - prev_xy[1])
                prev_xy = (truth[0], truth[1])
                xr, yr, pr = self.path.point(s_true)
                obs_true = tw.obstacle_states()
                row = [
                    t, *truth, *meas, *vel, *tw.disturbance_now(), *d_hat,
                    xr, yr, pr, s_true, e_true, *tau, *freqs, res.solve_time_s * 1000.0, float(res.success),
                ]  # fmt: skip
                for i in range(n_obs):
                    tr = self.tracker.tracks.get(i)
                    est = [*tr.position, *tr.velocity, tr.r_th] if tr is not None else [math.nan] * 5
                    row += [*obs_true[i], *est, last_clear[i]]
                rows.append(row)
                if self.path.reached_end(truth[0], truth[1], s_true, sc.path.goal_tolerance_m):
                    reached = True
                    break
            if progress is not None and t >= next_progress:
                progress(t, sc.scenario.duration_s)
                next_progress += 1.0
            if k < n_total:
                tw.step()

        wall = time.perf_counter() - wall0
        sim = tw.time
        summary = {
            "success": bool(reached and monitor.collisions == 0),
            "reached_goal": bool(reached),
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
        }
        return RunResult(summary, timeseries_columns(n_obs), np.array(rows, dtype=float))


def terminal_progress(t: float, duration: float) -> None:
    """A one-line progress bar on stderr."""
    width = 30
    frac = min(1.0, t / duration)
    bar = "#" * int(frac * width)
    sys.stderr.write(f"\r[{bar:<{width}}] {t:6.1f} / {duration:.0f} s")
    sys.stderr.flush()
