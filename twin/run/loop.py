"""The twin's scheduler: physics to the next event, the instruments, the vehicle's software,
the metrics and the observers, read like the block diagram:

    twin physics -> sensors -> controller (the autopilot: ESO / KF / guidance / NMPC / allocation)
         ^                                                           |
         +------------------------- fin frequencies <----------------+

Events, each on its own clock counted in physics steps: camera frames and their delivery
(after the latency), sonar pings (scanning) or scans (ideal), the control period Ts, the
metrics sample (50 Hz), the [manipulator] schedule, recorded frames and the progress callback.
Between two events the physics advances without stopping. At an event the due work runs in a
fixed order: arm targets, camera capture, frame delivery (-> ``controller.on_pose``), metrics,
sonar (-> ``controller.on_scan``), recorded frame, control tick (``controller.control``).

The controller sees only measurements, never the truth; the truth goes to the metrics. Any
object with the autopilot's four methods (``on_pose``, ``believed_pose``, ``on_scan``,
``control``, see controllers/autopilot.py) can be the controller.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Generator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from controllers.allocation import FinMap
from controllers.autopilot import PATH_EXTENSION_M, Autopilot, AutopilotConfig, Command
from controllers.eso import EsoGains
from controllers.guidance import SplinePath
from controllers.model import ModelParams
from controllers.nmpc import NmpcConfig
from controllers.tracking import TrackingConfig
from twin.faults import ActuatorFaults, SolverFaultInjector
from twin.metrics import SafetyMonitor, stats
from twin.scenario import Scenario
from twin.sensing import ObstacleSensing, PoseSensing
from twin.sim import PhysicsDiverged, Twin
from twin.world import ARM_ACTUATORS, FinParams

if TYPE_CHECKING:  # rerun is imported only when a run records
    from twin.recording import Recorder

# Safety and clearance are sampled at 50 Hz, whatever the sensors' rates.
METRICS_PERIOD_S = 0.02
# A [manipulator] schedule entry is applied at the first physics step whose time reaches its t_s
# within this (the simulated time is a sum of time steps, off by rounding).
SCHEDULE_EPS_S = 1e-9
# A real sonar may report objects that are not obstacles; the NMPC gets this many spare slots.
SPARE_OBSTACLE_SLOTS = 1


class Controller(Protocol):
    """What the loop needs of a controller (controllers/autopilot.py is the paper's)."""

    def on_pose(self, t_capture: float, pose: np.ndarray | None) -> None: ...

    def believed_pose(self, t: float) -> tuple[np.ndarray, np.ndarray] | None: ...

    def on_scan(self, t: float, detections: list[tuple[float, float, float]]) -> list[int]: ...

    def control(self, t: float) -> Command: ...


@dataclass(frozen=True)
class Tick:
    """A control cycle of :meth:`ClosedLoop.episode`, before the controller decides: its time t
    (s), the true state [x, y, psi, u, v, r], the true path progress s (m) and cross-track
    error (m), whether the vehicle is at the goal (the run ends after this cycle) and whether
    this is the duration's last cycle."""

    t: float
    truth: np.ndarray
    s: float
    cross_track_m: float
    at_goal: bool
    last: bool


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


def autopilot_config(sc: Scenario, plant_fins: FinParams) -> AutopilotConfig:
    """The scenario's ``[controller]`` section (and the sonar's association settings) resolved
    for the autopilot: model and fin values left unset are the plant's."""
    c, dt = sc.controller, sc.physics.timestep_s
    fins = FinMap(
        c.fin_gain_n_per_hz or plant_fins.gain_n_per_hz,
        c.fin_lever_arm_m or plant_fins.lever_arm_m,
        plant_fins.max_hz,
    )
    gains = (
        EsoGains.printed(lam=c.eso_lambda)
        if c.eso_gains == "printed"
        else EsoGains.bandwidth(*c.eso_bandwidth_rad_s, lam=c.eso_lambda)
    )
    son = sc.sensors.sonar
    scanning = son.mode == "scanning"
    slots = max(1, len(sc.obstacles) + SPARE_OBSTACLE_SLOTS if scanning else len(sc.obstacles))
    ts = round(c.ts_s / dt) * dt  # the loop's Ts, a whole number of physics steps
    return AutopilotConfig(
        model=controller_model(sc),
        fins=fins,
        eso_gains=gains,
        tracking=TrackingConfig(
            accel_std=c.kf_accel_std,
            meas_std_m=c.kf_meas_std_m,
            r_th_m=c.r_th_m,
            growth=c.r_th_growth,
            r_th_max_m=c.r_th_max_m,
            maneuver_nis=c.kf_maneuver_nis,
            radius_rule=c.r_th_rule,
            radius_sigma=c.r_th_sigma,
            init_velocity_std=c.kf_start_velocity_std,
            reach_speed_mps=c.r_th_reach_speed_mps,
            start_gap_period_s=ts if c.kf_start_gap_noise == "filter" else None,
        ),
        nmpc=NmpcConfig(
            ts_s=ts,
            horizon=c.np,
            moves=c.nc,
            qx=c.qx,
            qu=c.qu,
            q_c=c.q_c,
            q_cp=c.q_cp,
            k=c.k,
            solver=c.solver,
            max_obstacles=slots,
            q_wall=c.q_wall,
            wall_distance_m=c.wall_distance_m,
            wall_k=c.wall_k,
            walls=pool_walls(sc),
        ),
        use_eso=c.use_eso,
        use_prior=c.use_prior,
        reference_lead_m=c.reference_lead_m,
        gate_m=son.gate_m,
        gate_sigma=son.gate_sigma,
        # A scanning sonar's tracks not seen for track_timeout_scans scans are dropped; the ideal
        # sonar's are kept (an obstacle out of range keeps its growing r_th).
        track_timeout_s=son.track_timeout_scans * son.device().scan_period_s if scanning else None,
        obstacle_slots=slots,
        max_failed_solves=c.max_failed_solves,
        pose_timeout_s=c.pose_timeout_s,
        enforce_wall_deadline=c.enforce_wall_deadline,
    )


def control_steps(sc: Scenario) -> int:
    """Physics steps in one control period Ts (at least one)."""
    return max(1, round(sc.controller.ts_s / sc.physics.timestep_s))


def pool_walls(sc: Scenario) -> tuple[float, float, float, float]:
    """The pool's inner faces [x_min, x_max, y_min, y_max] (m, world): known to the vehicle, as
    the scanning sonar's wall mask knows them."""
    (lx, ly), (cx, cy) = sc.pool.size_m, sc.pool.center_m
    return (cx - lx / 2, cx + lx / 2, cy - ly / 2, cy + ly / 2)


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
    """One scenario run: the twin, its instruments and a controller (one ``run`` each).

    Args:
        scenario: the scenario.
        seed: default the scenario's.
        controller: any object with the autopilot's four methods (see ``Controller``); default
            the paper's autopilot configured by the scenario's ``[controller]`` section.
    """

    def __init__(
        self, scenario: Scenario, seed: int | None = None, controller: Controller | None = None
    ) -> None:
        sc = scenario
        self.sc = sc
        self.tw = Twin(sc, seed)
        self.seed = self.tw.seed
        # The truth's path, for the metrics (the controller keeps its own).
        self.path = SplinePath(sc.path.waypoints, extension_m=PATH_EXTENSION_M)
        # Solver faults reach the paper's autopilot only: another controller has its own solver.
        self.solver_faults = SolverFaultInjector(sc.faults, self.seed)
        self.actuator_faults = ActuatorFaults(sc.faults)
        self.controller: Controller = (
            controller
            if controller is not None
            else Autopilot(
                autopilot_config(sc, self.tw.world.fins),
                sc.path.waypoints,
                sc.path.desired_speed_mps,
                solve_faults=self.solver_faults if self.solver_faults.any else None,
            )
        )
        self._ran = False
        self.monitor = SafetyMonitor(sc.vehicle.radius_m, tuple(o.safety_radius_m for o in sc.obstacles))
        self.pose = PoseSensing(sc, self.tw, self.seed)
        self.obstacles = ObstacleSensing(sc, self.tw, self.seed)

    def run(
        self, progress: Callable[[float, float], None] | None = None, recorder: Recorder | None = None
    ) -> RunResult:
        """Run to the goal or the scenario's duration; ``progress(t, duration)`` is called each
        simulated second; a ``recorder`` (twin/recording.py) observes the run: the scene, the
        pings, frames and every control cycle.
        A physics divergence (twin.sim.PhysicsDiverged) ends the run early with a normal result:
        summary status "diverged" (never a success), the time series up to it."""
        ctl = self.controller
        steps = self.episode(progress, recorder)
        try:
            tick = next(steps)
            while True:
                tick = steps.send(ctl.control(tick.t))
        except StopIteration as end:
            return end.value
        finally:
            steps.close()

    def episode(
        self, progress: Callable[[float, float], None] | None = None, recorder: Recorder | None = None
    ) -> Generator[Tick, Command | None, RunResult]:
        """The run of :meth:`run`, one control cycle at a time: it yields a :class:`Tick` at each
        cycle, after the cycle's sensor events (so the controller has what it will decide on),
        and takes the cycle's :class:`Command` by ``send``; the fins hold it until the next
        cycle. It returns the run's result (``StopIteration.value``) after the goal's cycle,
        the duration's last or a divergence; ``send(None)`` ends the run at once (summary
        status "stopped", the cycle not logged). ``controller.control`` is never called here: the
        caller decides (twin.env puts a policy there); the controller's ``on_pose``,
        ``believed_pose`` and ``on_scan`` get the measurements as in ``run``."""
        if self._ran:
            raise RuntimeError("a ClosedLoop runs once: make a new one for another run")
        self._ran = True
        try:
            return (yield from self._run(progress, recorder))
        finally:
            self.pose.close()

    def _fault_figures(self) -> dict:
        """summary.json's ``faults.injected``: each fault that is on, by group, and how often it
        fired (groups with none on are left out)."""
        groups = {
            "camera": self.pose.fault_figures(),
            "sonar": self.obstacles.fault_figures(),
            **self.actuator_faults.figures(),  # fins, water
            "solver": self.solver_faults.figures(),
        }
        return {k: v for k, v in groups.items() if v}

    def _track_of(self, obstacle_xy: np.ndarray, tracks: dict[int, Any]) -> Any:
        """The track nearest a true obstacle (within the gate), for the time series only."""
        best, best_d = None, self.sc.sensors.sonar.gate_m
        for oid in tracks:
            d = float(np.hypot(*(tracks[oid][0] - obstacle_xy)))
            if d <= best_d:
                best, best_d = oid, d
        return tracks[best] if best is not None else None

    def _run(
        self, progress: Callable[[float, float], None] | None, recorder: Recorder | None
    ) -> Generator[Tick, Command | None, RunResult]:
        sc, tw, ctl = self.sc, self.tw, self.controller
        dt = sc.physics.timestep_s
        n_ctrl = control_steps(sc)
        n_cam = max(1, round(1.0 / (sc.sensors.camera.frame_rate_hz * dt)))
        n_metric = max(1, round(METRICS_PERIOD_S / dt))
        n_scan = self.obstacles.scan_steps  # the ideal sonar's scans; 0 for the scanning sonar
        n_total = round(sc.scenario.duration_s / dt)
        n_obs = len(sc.obstacles)
        monitor = self.monitor
        pose, sonar = self.pose, self.obstacles

        rows: list[list[float]] = []
        solve_ms: list[float] = []
        failures = 0
        waiting = 0  # control cycles without a pose yet (the fins stay off)
        cross: list[float] = []
        travelled = 0.0
        prev_xy = tuple(tw.truth()[:2])
        reached = False
        diverged: PhysicsDiverged | None = None
        stopped = False
        last_clear = np.full(n_obs, np.nan)
        columns = timeseries_columns(n_obs)
        schedule = [(e.t_s, e.joints()) for e in sc.manipulator.schedule]
        next_entry = 0  # the first schedule entry not applied yet
        radii = tuple(o.radius_m for o in sc.obstacles)
        s_true = 0.0
        if recorder is not None:
            s_dense = np.linspace(0.0, self.path.length, max(2, int(self.path.length / 0.05)))
            recorder.start(
                tw.model, np.array([self.path.point(q)[:2] for q in s_dense]), tw.world.vehicle_depth_m
            )
        wall0 = time.perf_counter()
        next_progress = 1.0

        act = self.actuator_faults if self.actuator_faults.any else None
        edges = act.edges() if act is not None else []
        fin_hz = (0.0, 0.0)  # the last commanded fin frequencies
        max_hz = tw.world.fins.max_hz

        def set_fins(t: float) -> None:
            if act is None:
                tw.set_fin_frequencies(*fin_hz)
            else:
                tw.set_fin_frequencies(*act.fin_command(t, *fin_hz, max_hz))

        def scan_done(t: float, detections: list[tuple[float, float, float]] | None) -> None:
            if detections is None:  # a fault kept the scan from arriving
                return
            ids = ctl.on_scan(t, detections)
            sonar.note_tracks(detections, list(ids))

        def step_of(t_due: float, k: int) -> int:
            # The step at which a clock in seconds comes due, never late: one early at most
            # (the simulated time is a sum of steps), then the due check at that step decides.
            return max(k + 1, math.floor(t_due / dt + 1e-9) - 1)

        k = 0
        while True:
            truth = tw.truth()
            t = tw.time
            while next_entry < len(schedule) and t >= schedule[next_entry][0] - SCHEDULE_EPS_S:
                tw.set_arm_targets(**schedule[next_entry][1])  # held by the servos until changed
                next_entry += 1
            if act is not None:
                while edges and t >= edges[0] - SCHEDULE_EPS_S:
                    edges.pop(0)
                    set_fins(t)  # a fin fault starts now
                offset = act.current(t)
                if offset is not None:
                    tw.set_current_offset(*offset)
            if k % n_cam == 0:
                pose.capture(t, truth)
            for m in pose.deliver(t):
                ctl.on_pose(m.t_capture, m.pose)
            if n_obs and k % n_metric == 0 and k > 0:
                last_clear = monitor.sample(truth[0], truth[1], tw.obstacle_states()[:, :2])
            if n_scan:
                if k % n_scan == 0 and k > 0:
                    scan_done(t, sonar.ideal_scan(t))
            else:
                placed, scans = sonar.pings_due(t, ctl.believed_pose)
                if recorder is not None:
                    for ping, believed in placed:
                        recorder.ping(ping.angle_rad, ping.ranges_m, believed, sonar.sonar_offset_m)
                for detections in scans:
                    scan_done(t, detections)
            if recorder is not None and recorder.frame_due(t):
                recorder.frame(t, tw.data)
            if k % n_ctrl == 0:
                # --- the truth, for the metrics
                s_true, e_true = self.path.closest(truth[0], truth[1], s_hint=s_true)
                at_goal = self.path.reached_end(truth[0], truth[1], s_true, sc.path.goal_tolerance_m)
                cmd = yield Tick(t, truth, s_true, e_true, at_goal, k >= n_total)
                if cmd is None:  # the caller ends the run here (twin.env: an episode cut short)
                    stopped = True
                    break
                plan = cmd.plan
                fin_hz = cmd.fin_hz
                set_fins(t)  # held until the next cycle
                if act is not None:
                    act.account(t)
                waiting += not np.all(np.isfinite(cmd.pose_measured))
                if plan.solved is not None:
                    solve_ms.append((plan.solve_time_s or 0.0) * 1000.0)
                    failures += not plan.solved

                cross.append(abs(e_true))
                travelled += math.hypot(truth[0] - prev_xy[0], truth[1] - prev_xy[1])
                prev_xy = (truth[0], truth[1])
                xr, yr, pr = self.path.point(s_true)
                obs_true = tw.obstacle_states()
                solved = plan.solved is not None
                ms = (plan.solve_time_s or 0.0) * 1000.0 if solved else math.nan
                ok = float(plan.solved) if solved else math.nan
                row = [
                    t, *truth, *cmd.pose_measured, *cmd.velocity, *tw.disturbance_now(), *cmd.disturbance,
                    xr, yr, pr, s_true, e_true, *cmd.wrench, *cmd.fin_hz, ms, ok,
                ]  # fmt: skip
                for i in range(n_obs):
                    tr = self._track_of(obs_true[i, :2], cmd.tracks)
                    est = [*tr[0], *tr[1], tr[2]] if tr is not None else [math.nan] * 5
                    row += [*obs_true[i], *est, last_clear[i]]
                row += [*tw.arm_positions()]
                rows.append(row)
                if recorder is not None:
                    recorder.control(
                        dict(zip(columns, row, strict=True)), tw.data, plan.x_pred, plan.obstacles_pred, radii
                    )
                if at_goal:
                    reached = True
                    break
            if progress is not None and t >= next_progress:
                progress(t, sc.scenario.duration_s)
                next_progress += 1.0
            if k >= n_total:
                break
            # --- physics to the next event
            due = [
                (k // n_cam + 1) * n_cam,
                (k // n_ctrl + 1) * n_ctrl,
                (k // n_scan + 1) * n_scan if n_scan else n_total,
                (k // n_metric + 1) * n_metric if n_obs else n_total,
                step_of(pose.next_delivery_s, k) if math.isfinite(pose.next_delivery_s) else n_total,
                step_of(sonar.next_ping_s(), k) if not n_scan else n_total,
                step_of(schedule[next_entry][0], k) if next_entry < len(schedule) else n_total,
                step_of(edges[0], k) if edges else n_total,
                step_of(next_progress, k) if progress is not None else n_total,
                step_of(recorder.next_frame_s, k)
                if recorder is not None and math.isfinite(recorder.next_frame_s)
                else n_total,
            ]
            k_next = min(min(due), n_total)
            try:
                tw.advance_steps(k_next - k)  # one MuJoCo call in plugin mode
            except PhysicsDiverged as exc:  # the run ends here, with what it has so far
                diverged = exc
                break
            k = k_next

        wall = time.perf_counter() - wall0
        if act is not None:
            act.account(tw.time if diverged is None else diverged.time_s)
        # MuJoCo may have reset the data (time back to 0): the run lasted until the divergence.
        sim = tw.time if diverged is None else diverged.time_s
        reached = reached and diverged is None
        health = getattr(ctl, "health", None)  # what the autopilot did about faults
        summary = {
            "success": bool(reached and monitor.collisions == 0),
            "reached_goal": bool(reached),
            "status": "diverged" if diverged is not None else "stopped" if stopped else "completed",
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
            # Solves whose measured time on this machine exceeded Ts (a machine figure, like
            # nmpc_ms: late only with controller.enforce_wall_deadline).
            "nmpc_overruns": int(getattr(health, "wall_overruns", 0)) if health is not None else None,
            "sim_s": float(sim),
            "wall_s": float(wall),
            "realtime_factor": float(sim / wall) if wall > 0 else None,
            "seed": int(self.seed),
            "scenario": sc.scenario.name,
            "sensors": {
                "camera": pose.figures(),
                "sonar": sonar.figures(),
                "control_cycles_without_pose": int(waiting),
            },
            "faults": {
                "injected": self._fault_figures(),
                "autopilot": (
                    {k: v for k, v in health.as_dict().items() if k != "wall_overruns"}
                    if health is not None
                    else None
                ),
            },
        }
        return RunResult(summary, columns, np.array(rows, dtype=float))
