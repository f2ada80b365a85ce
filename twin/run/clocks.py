"""The loop's events, each a clock with one small interface.

A clock says whether it fires at physics step k (time t), what it does then, and the earliest
step after k at which it may fire next. The loop (twin.run.loop) advances the physics to the
earliest of those, then fires every clock that is due there, in a fixed order (the order of
:func:`clocks`): arm schedule entries, fault edges, camera capture, frame delivery, metrics
sample, sonar (pings or an ideal scan), recorded frame, control tick, progress.

Two kinds of clock: one on a period counted in physics steps (camera frames, the control
period Ts, the 50 Hz metrics, the ideal sonar's scans), and one on a time in seconds that its
source keeps (deliveries, pings, schedule entries, fault edges, recorded frames, progress).
A clock in seconds names a step at most one early (the simulated time is a sum of steps, off
by rounding); its own due test at that step decides, each with its source's tolerance.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from controllers.autopilot import Command
from controllers.guidance import SplinePath
from twin.physics.sim import Twin
from twin.run.faults import ActuatorFaults
from twin.run.instruments import Detection, ObstacleSensing, PoseSensing
from twin.run.metrics import SafetyMonitor

if TYPE_CHECKING:  # rerun is imported only when a run records
    from twin.io.recording import Recorder

NEVER = sys.maxsize  # next_step of a clock that will not fire again
# A [manipulator] schedule entry or a fault edge is applied at the first physics step whose time
# reaches it within this (the simulated time is a sum of time steps, off by rounding).
SCHEDULE_EPS_S = 1e-9
# The instruments' own tolerance for "due by t" (sensors/ideal.py, sensors/camera.py, sonar.py).
SENSOR_EPS_S = 1e-9


@dataclass(frozen=True)
class Tick:
    """A control cycle of :meth:`twin.run.loop.ClosedLoop.episode`, before the controller
    decides: its time t (s), the true state [x, y, psi, u, v, r], the true path progress s (m)
    and cross-track error (m), whether the vehicle is at the goal (the run ends after this
    cycle) and whether this is the duration's last cycle."""

    t: float
    truth: np.ndarray
    s: float
    cross_track_m: float
    at_goal: bool
    last: bool


class Controller(Protocol):
    """What the loop needs of a controller (controllers/autopilot.py is the paper's): the
    instruments' callbacks, which the clocks call, and ``control``, which the loop's caller
    does (twin.run.loop.ClosedLoop.run)."""

    def on_pose(self, t_capture: float, pose: np.ndarray | None) -> None: ...

    def believed_pose(self, t: float) -> tuple[np.ndarray, np.ndarray] | None: ...

    def on_scan(self, t: float, detections: list[tuple[float, float, float]]) -> list[int]: ...

    def control(self, t: float) -> Command: ...


class Clock(Protocol):
    """One event of the loop."""

    def due(self, k: int, t: float) -> bool:
        """Whether it fires at physics step k, simulated time t (s)."""
        ...

    def fire(self, k: int, t: float, truth: np.ndarray) -> Tick | None:
        """What it does then (``truth``: the state [x, y, psi, u, v, r] at t); a control tick
        returns the :class:`Tick` the caller decides on, every other clock None."""
        ...

    def next_step(self, k: int) -> int:
        """The earliest step after k at which it may fire (NEVER: it will not)."""
        ...


def step_of(t_due: float, k: int, dt: float) -> int:
    """The step at which a clock in seconds comes due, never late: one early at most (the
    simulated time is a sum of steps), then the clock's due test at that step decides."""
    return max(k + 1, math.floor(t_due / dt + 1e-9) - 1)


class Periodic:
    """A clock every ``period`` physics steps, from step ``first`` on (0 or the first period),
    calling ``action(t, truth)`` (a subclass may override ``fire`` instead)."""

    def __init__(
        self, period: int, action: Callable[[float, np.ndarray], None] | None = None, first: int = 0
    ) -> None:
        self.period, self.action, self.first = period, action, first

    def due(self, k: int, t: float) -> bool:
        return k % self.period == 0 and k >= self.first

    def fire(self, k: int, t: float, truth: np.ndarray) -> Tick | None:
        assert self.action is not None, "a Periodic without an action overrides fire"
        self.action(t, truth)

    def next_step(self, k: int) -> int:
        return (k // self.period + 1) * self.period


class Timed:
    """A clock whose source keeps the time it is next due (s); ``due`` is the source's own
    test, so a clock fires exactly when its source has something for it."""

    def __init__(
        self,
        dt: float,
        next_s: Callable[[], float],
        due: Callable[[float], bool],
        action: Callable[[float], None],
    ) -> None:
        self.dt, self._next_s, self._due, self.action = dt, next_s, due, action

    def due(self, k: int, t: float) -> bool:
        return self._due(t)

    def fire(self, k: int, t: float, truth: np.ndarray) -> None:
        self.action(t)

    def next_step(self, k: int) -> int:
        t_next = self._next_s()
        return step_of(t_next, k, self.dt) if math.isfinite(t_next) else NEVER


class Actuation:
    """The fins as commanded: the last command, through the actuator faults, held until the
    next (the control clock sets it, a fault edge re-applies it)."""

    def __init__(self, tw: Twin, faults: ActuatorFaults | None) -> None:
        self.tw, self.faults = tw, faults
        self.fin_hz = (0.0, 0.0)

    def apply(self, t: float) -> None:
        """The commanded frequencies to the fins at t (s), through the faults in effect then."""
        if self.faults is None:
            self.tw.set_fin_frequencies(*self.fin_hz)
        else:
            self.tw.set_fin_frequencies(*self.faults.fin_command(t, *self.fin_hz, self.tw.world.fins.max_hz))


class Schedule:
    """Times in seconds, each with its action, fired in order once their time has come (the
    [manipulator] schedule's entries, the actuator faults' edges)."""

    def __init__(self, dt: float, entries: list[tuple[float, Callable[[float], None]]]) -> None:
        self.dt, self.entries, self.next = dt, entries, 0

    def due(self, k: int, t: float) -> bool:
        return self.next < len(self.entries) and t >= self.entries[self.next][0] - SCHEDULE_EPS_S

    def fire(self, k: int, t: float, truth: np.ndarray) -> None:
        while self.due(k, t):
            self.entries[self.next][1](t)
            self.next += 1

    def next_step(self, k: int) -> int:
        return step_of(self.entries[self.next][0], k, self.dt) if self.next < len(self.entries) else NEVER


def fault_edges(dt: float, faults: ActuatorFaults, actuation: Actuation) -> Schedule:
    """The actuator faults' edges: the fins re-commanded (a fin sticks, thrust is lost), and the
    water current's offset changed (a step or a gust), each when its window opens or closes."""

    def edge(t: float) -> None:
        actuation.apply(t)  # a fin fault starts now
        offset = faults.current(t)
        if offset is not None:
            actuation.tw.set_current_offset(*offset)

    return Schedule(dt, [(t_s, edge) for t_s in faults.edges()])


class Metrics(Periodic):
    """The 50 Hz sample of safety and clearance from the truth (not at t = 0)."""

    def __init__(self, tw: Twin, monitor: SafetyMonitor, period: int) -> None:
        # fire() is overridden: a bound method as the action would tie the clock to itself
        # (a reference cycle that keeps the run's world alive until a full collection).
        super().__init__(period, first=1)
        self.tw, self.monitor = tw, monitor
        self.last_clearance = np.full(len(monitor.safety_radii_m), np.nan)

    def fire(self, k: int, t: float, truth: np.ndarray) -> None:
        self.last_clearance = self.monitor.sample(truth[0], truth[1], self.tw.obstacle_states()[:, :2])


def sonar_clock(
    dt: float,
    sonar: ObstacleSensing,
    controller: Controller,
    recorder: Recorder | None,
) -> Clock:
    """The sonar: the ideal one's scans every scan period (not at t = 0); the scanning one's
    pings as they come due, each placed with the pose the vehicle believes at its time, and
    every finished scan handed to the controller (``on_scan``)."""

    def scan_done(t: float, detections: list[Detection] | None) -> None:
        if detections is None:  # a fault kept the scan from arriving
            return
        ids = controller.on_scan(t, detections)
        sonar.note_tracks(detections, list(ids))

    if sonar.scan_steps:
        return Periodic(sonar.scan_steps, lambda t, truth: scan_done(t, sonar.ideal_scan(t)), first=1)

    def pings(t: float) -> None:
        placed, scans = sonar.pings_due(t, controller.believed_pose)
        if recorder is not None:
            for ping, believed in placed:
                recorder.ping(ping.angle_rad, ping.ranges_m, believed, sonar.sonar_offset_m)
        for detections in scans:
            scan_done(t, detections)

    return Timed(dt, sonar.next_ping_s, lambda t: t >= sonar.next_ping_s() - SENSOR_EPS_S, pings)


def pose_clocks(dt: float, period: int, pose: PoseSensing, controller: Controller) -> tuple[Clock, Clock]:
    """The camera: a frame captured every ``period`` steps (from t = 0), and every frame handed to
    the controller (``on_pose``) when it is delivered, after its latency."""

    def deliver(t: float) -> None:
        for m in pose.deliver(t):
            controller.on_pose(m.t_capture, m.pose)

    capture = Periodic(period, pose.capture)
    delivery = Timed(
        dt, lambda: pose.next_delivery_s, lambda t: pose.next_delivery_s <= t + SENSOR_EPS_S, deliver
    )
    return capture, delivery


class Control(Periodic):
    """The control period Ts (from t = 0): the truth's path progress and goal test, the
    :class:`Tick` the caller decides on, and the command it answers with (:meth:`answer`),
    which ``take`` applies and logs, returning whether the run ends there (at the goal)."""

    def __init__(
        self,
        period: int,
        n_total: int,
        path: SplinePath,
        goal_tolerance_m: float,
        take: Callable[[Tick, Command], bool],
    ) -> None:
        super().__init__(period)
        self.n_total, self.path, self.tolerance, self.take = n_total, path, goal_tolerance_m, take
        self.s = 0.0  # the truth's path progress (m), the hint of the next closest-point search
        self.tick: Tick | None = None  # the last tick, until it is answered

    def fire(self, k: int, t: float, truth: np.ndarray) -> Tick:
        self.s, e = self.path.closest(truth[0], truth[1], s_hint=self.s)
        at_goal = self.path.reached_end(truth[0], truth[1], self.s, self.tolerance)
        self.tick = Tick(t, truth, self.s, e, at_goal, k >= self.n_total)
        return self.tick

    def answer(self, cmd: Command) -> bool:
        """The caller's command for the last tick: True when the run ends with it (the goal)."""
        assert self.tick is not None
        return self.take(self.tick, cmd)


def progress_clock(dt: float, duration_s: float, progress: Callable[[float, float], None]) -> Clock:
    """``progress(t, duration)`` once every simulated second."""
    state = {"next": 1.0}

    def report(t: float) -> None:
        progress(t, duration_s)
        state["next"] += 1.0

    return Timed(dt, lambda: state["next"], lambda t: t >= state["next"], report)
