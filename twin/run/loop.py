"""The twin's scheduler: physics to the next event, the instruments, the vehicle's software, the
metrics and the observers, read like the block diagram:

    twin physics -> sensors -> controller (the autopilot: ESO / KF / guidance / NMPC / allocation)
         ^                                                           |
         +------------------------- fin frequencies <----------------+

Every event is a clock (twin.run.clocks): camera frames and their delivery (after the
latency), sonar pings (scanning) or scans (ideal), the control period Ts, the metrics sample
(50 Hz), the [manipulator] schedule, the actuator faults' edges, recorded frames and the
progress callback. Between two events the physics advances without stopping; at an event the
due clocks fire in a fixed order: arm targets, fault edges, camera capture, frame delivery
(-> ``controller.on_pose``), metrics, sonar (-> ``controller.on_scan``), recorded frame,
control tick (``controller.control``), progress.

The controller sees only measurements, never the truth; the truth goes to the metrics. Any
object with the autopilot's four methods (``on_pose``, ``believed_pose``, ``on_scan``,
``control``, see controllers/autopilot.py) can be the controller.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Generator
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from controllers.autopilot import PATH_EXTENSION_M, Autopilot, Command, NmpcFactory
from controllers.guidance import SplinePath
from twin.physics.sim import PhysicsDiverged, Twin
from twin.physics.world import ARM_ACTUATORS
from twin.run import clocks
from twin.run.clocks import Controller, Tick
from twin.run.config import autopilot_config, control_steps
from twin.run.faults import ActuatorFaults, SolverFaultInjector, faulty_nmpc
from twin.run.instruments import ObstacleSensing, PoseSensing
from twin.run.metrics import RunLog, SafetyMonitor, timeseries_columns
from twin.scenario import Scenario

if TYPE_CHECKING:  # rerun is imported only when a run records
    from twin.io.recording import Recorder

__all__ = ["ClosedLoop", "Controller", "RunResult", "Tick", "timeseries_columns"]

# Safety and clearance are sampled at 50 Hz, whatever the sensors' rates.
METRICS_PERIOD_S = 0.02


@dataclass
class RunResult:
    """What a run produced: the summary and the control-rate time series."""

    summary: dict
    columns: list[str]
    rows: np.ndarray


def _arm_targets(tw: Twin, joints: dict[str, float]) -> Callable[[float], None]:
    """A [manipulator] schedule entry's action: its targets to the arm's servos (held by them)."""
    return lambda t: tw.set_arm_targets(**joints)


class ClosedLoop:
    """One scenario run: the twin, its instruments and a controller (one ``run`` each).

    Args:
        scenario: the scenario.
        seed: default the scenario's.
        controller: any object with the autopilot's four methods (see ``Controller``); default
            the paper's autopilot configured by the scenario's ``[controller]`` section.
        make_nmpc: what builds the paper's autopilot's NMPC (default a new one;
            controllers.autopilot.NmpcPool keeps them between runs, as study workers do).
    """

    def __init__(
        self,
        scenario: Scenario,
        seed: int | None = None,
        controller: Controller | None = None,
        *,
        make_nmpc: NmpcFactory | None = None,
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
        tw = self.tw
        self.controller: Controller = (
            controller
            if controller is not None
            else Autopilot(
                autopilot_config(sc),
                sc.path.waypoints,
                sc.path.desired_speed_mps,
                make_nmpc=faulty_nmpc(self.solver_faults, lambda: tw.time, make_nmpc),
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
        simulated second; a ``recorder`` (twin.io.recording) observes the run: the scene, the
        pings, frames and every control cycle.
        A physics divergence (twin.physics.sim.PhysicsDiverged) ends the run early with a normal
        result: summary status "diverged" (never a success), the time series up to it."""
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

    def _clocks(
        self,
        log: RunLog,
        progress: Callable[[float, float], None] | None,
        recorder: Recorder | None,
    ) -> tuple[list[clocks.Clock], clocks.Control]:
        """The run's events in firing order, and its control clock among them."""
        sc, tw, ctl = self.sc, self.tw, self.controller
        dt = sc.physics.timestep_s
        faults = self.actuator_faults if self.actuator_faults.any else None
        actuation = clocks.Actuation(tw, faults)
        metrics = clocks.Metrics(tw, self.monitor, max(1, round(METRICS_PERIOD_S / dt)))

        def take(tick: Tick, cmd: Command) -> bool:
            """The caller's command for the tick: applied, logged, observed; True at the goal."""
            actuation.fin_hz = cmd.fin_hz
            actuation.apply(tick.t)  # held until the next cycle
            if faults is not None:
                faults.account(tick.t)
            row = log.cycle(tick, cmd, metrics.last_clearance)
            if recorder is not None:
                recorder.control(
                    dict(zip(log.columns, row, strict=True)),
                    tw.data,
                    cmd.plan.x_pred,
                    cmd.plan.obstacles_pred,
                    tuple(o.radius_m for o in sc.obstacles),
                )
            return tick.at_goal

        control = clocks.Control(
            control_steps(sc), round(sc.scenario.duration_s / dt), self.path, sc.path.goal_tolerance_m, take
        )
        arm = clocks.Schedule(dt, [(e.t_s, _arm_targets(tw, e.joints())) for e in sc.manipulator.schedule])
        capture, delivery = clocks.pose_clocks(
            dt, max(1, round(1.0 / (sc.sensors.camera.frame_rate_hz * dt))), self.pose, ctl
        )
        order: list[clocks.Clock | None] = [
            arm,
            clocks.fault_edges(dt, faults, actuation) if faults is not None else None,
            capture,
            delivery,
            metrics if sc.obstacles else None,
            clocks.sonar_clock(dt, self.obstacles, ctl, recorder),
            clocks.Timed(
                dt, lambda: recorder.next_frame_s, recorder.frame_due, lambda t: recorder.frame(t, tw.data)
            )
            if recorder is not None
            else None,
            control,
            clocks.progress_clock(dt, sc.scenario.duration_s, progress) if progress is not None else None,
        ]
        return [c for c in order if c is not None], control

    def _run(
        self, progress: Callable[[float, float], None] | None, recorder: Recorder | None
    ) -> Generator[Tick, Command | None, RunResult]:
        sc, tw = self.sc, self.tw
        log = RunLog(
            tw, self.path, sc.sensors.sonar.gate_m, ARM_ACTUATORS, control_steps(sc) * sc.physics.timestep_s
        )
        events, control = self._clocks(log, progress, recorder)
        n_total = control.n_total
        if recorder is not None:
            s_dense = np.linspace(0.0, self.path.length, max(2, int(self.path.length / 0.05)))
            recorder.start(
                tw.model, np.array([self.path.point(q)[:2] for q in s_dense]), tw.world.vehicle_depth_m
            )
        wall0 = time.perf_counter()
        self.physics_s = 0.0  # wall time in MuJoCo's steps (s)
        status, reached, diverged = "completed", False, None
        k = 0
        while True:
            t, truth = tw.time, tw.truth()
            for clock in events:
                tick = clock.fire(k, t, truth) if clock.due(k, t) else None
                if tick is None:  # not due, or an event with nothing to ask
                    continue
                cmd = yield tick  # a control tick: the caller decides
                if cmd is None:  # the caller ends the run here (twin.env: an episode cut short)
                    status = "stopped"
                    break
                if control.answer(cmd):
                    reached = True
                    break
            if status == "stopped" or reached or k >= n_total:
                break
            k_next = min(n_total, *(c.next_step(k) for c in events))
            p0 = time.perf_counter()
            try:
                tw.advance_steps(k_next - k)  # one MuJoCo call in plugin mode
            except PhysicsDiverged as exc:  # the run ends here, with what it has so far
                status, diverged = "diverged", exc
                break
            finally:
                self.physics_s += time.perf_counter() - p0
            k = k_next
        return self._result(log, status, reached, diverged, time.perf_counter() - wall0)

    def _result(
        self, log: RunLog, status: str, reached: bool, diverged: PhysicsDiverged | None, wall: float
    ) -> RunResult:
        """The run's summary and time series, once it has ended."""
        tw = self.tw
        # MuJoCo may have reset the data (time back to 0): the run lasted until the divergence.
        sim = tw.time if diverged is None else diverged.time_s
        if self.actuator_faults.any:
            self.actuator_faults.account(sim)
        injected = {
            "camera": self.pose.fault_figures(),
            "sonar": self.obstacles.fault_figures(),
            **self.actuator_faults.figures(),  # fins, water
            "solver": self.solver_faults.figures(),
        }
        summary = log.summary(
            status=status,
            reached=reached and diverged is None,
            divergence=diverged,
            sim_s=sim,
            wall_s=wall,
            monitor=self.monitor,
            seed=self.seed,
            sensors={"camera": self.pose.figures(), "sonar": self.obstacles.figures()},
            timing=self._timing(wall),
            injected={k: v for k, v in injected.items() if v},
            health=getattr(self.controller, "health", None),  # what the autopilot did about faults
        )
        return RunResult(summary, log.columns, np.array(log.rows, dtype=float))

    def _timing(self, wall: float) -> dict[str, float]:
        """Where the run's wall time went (s, this machine's figures): MuJoCo's steps, the NMPC's
        solves, the camera's frames, the sonar, and the rest (the vehicle's software around the
        solver, the metrics, the loop, a recording)."""
        parts = {
            "physics_s": self.physics_s,
            # The autopilot's measured solves (an injected slow solve's reported time aside);
            # another controller's solver, if it has one, is in other_s.
            "solver_s": float(getattr(self.controller, "solver_wall_s", 0.0)),
            "camera_s": self.pose.wall_s,
            "sonar_s": self.obstacles.wall_s,
        }
        return {**parts, "other_s": wall - sum(parts.values())}
