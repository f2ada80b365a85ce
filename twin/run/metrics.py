"""Run metrics: the numbers a run is judged by (``summary.json``)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from twin.scenario import ARM_RANGES

# A vehicle going astern faster than this (m/s, true surge) is reversing (summary.json's
# reversing_s: the paper's closest-point reference makes backing up an optimum near obstacles).
REVERSING_MPS = -0.02

if TYPE_CHECKING:
    from controllers.autopilot import Command, Health
    from controllers.guidance import SplinePath
    from twin.physics.sim import PhysicsDiverged, Twin


@dataclass
class SafetyMonitor:
    """Safety violations and clearance against every obstacle, sampled on the loop's clock.

    A violation is centre distance < vehicle radius + obstacle expanded radius; an
    episode is a run of consecutive violating samples. Clearance is centre distance
    minus both radii (the paper's clearance), its minimum over the run.
    """

    vehicle_radius_m: float
    safety_radii_m: tuple[float, ...]
    collisions: int = 0
    min_clearance_m: float = math.inf
    violation_samples: int = 0  # samples inside at least one obstacle's safety circle
    _inside: list[bool] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._inside = [False] * len(self.safety_radii_m)

    def sample(self, x: float, y: float, obstacles_xy: np.ndarray) -> np.ndarray:
        """Record one sample; returns the clearance to each obstacle (m)."""
        # Python floats, not NumPy: a few obstacles 50 times a simulated second.
        x, y = float(x), float(y)
        clear = []
        any_inside = False
        for i, (ox, oy) in enumerate(obstacles_xy.tolist()):
            c = math.hypot(x - ox, y - oy) - self.vehicle_radius_m - self.safety_radii_m[i]
            clear.append(c)
            inside = c < 0.0
            if inside and not self._inside[i]:
                self.collisions += 1
            self._inside[i] = inside
            any_inside |= inside
            if c < self.min_clearance_m:
                self.min_clearance_m = c
        self.violation_samples += any_inside
        return np.array(clear)


def stats(values: list[float] | np.ndarray, keys: tuple[str, ...]) -> dict[str, float]:
    """Summary statistics by name (mean, rms, max, median, p95) of a sample; NaN when empty."""
    a = np.asarray(values, dtype=float)
    out = {}
    for k in keys:
        if a.size == 0:
            out[k] = float("nan")
        elif k == "mean":
            out[k] = float(np.mean(a))
        elif k == "rms":
            out[k] = float(np.sqrt(np.mean(a**2)))
        elif k == "max":
            out[k] = float(np.max(a))
        elif k == "median":
            out[k] = float(np.median(a))
        elif k == "p95":
            out[k] = float(np.percentile(a, 95))
        else:
            raise KeyError(k)
    return out


def timeseries_columns(n_obstacles: int, arm_joints: tuple[str, ...] = tuple(ARM_RANGES)) -> list[str]:
    """Column names of the time series (docs/cli.md); the arm's joints last."""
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
    cols += [f"arm_{j}" for j in arm_joints]  # last, so that no earlier column moves
    return cols


class RunLog:
    """What a run records: one time-series row per control cycle (:meth:`cycle`), and the
    figures summary.json sums them up in (:meth:`summary`).

    Args:
        tw: the twin (the truth: disturbance, obstacles, arm, contacts).
        path: the truth's path (the controller keeps its own).
        gate_m: how near a track must be to a true obstacle to be its estimate in the time series.
        arm_joints: the manipulator's joints, the last columns.
        ts_s: the control period (s): a cycle that starts with the vehicle reversing counts it
            for summary.json's ``reversing_s``.
    """

    def __init__(
        self, tw: Twin, path: SplinePath, gate_m: float, arm_joints: tuple[str, ...], ts_s: float
    ) -> None:
        self.tw, self.path, self.gate_m, self.ts_s = tw, path, gate_m, ts_s
        self.reversing_cycles = 0  # cycles that start with u < REVERSING_MPS
        self.n_obstacles = len(tw.scenario.obstacles)
        self.columns = timeseries_columns(self.n_obstacles, arm_joints)
        self.rows: list[list[float]] = []
        self.solve_ms: list[float] = []
        self.failures = 0
        self.waiting = 0  # control cycles without a pose yet (the fins stay off)
        self.cross: list[float] = []
        self.travelled = 0.0
        self._prev_xy = tuple(tw.truth()[:2])

    def _track_of(self, obstacle_xy: np.ndarray, tracks: dict[int, Any]) -> Any:
        """The track nearest a true obstacle (within the gate), for the time series only."""
        best, best_d = None, self.gate_m
        for oid in tracks:
            d = float(np.hypot(*(tracks[oid][0] - obstacle_xy)))
            if d <= best_d:
                best, best_d = oid, d
        return tracks[best] if best is not None else None

    def cycle(self, tick: Any, cmd: Command, clearance: np.ndarray) -> list[float]:
        """One control cycle: the truth at the tick (a twin.run.clocks.Tick, which imports this
        module), the command answering it (and the estimates behind it), the last sampled
        clearance to each obstacle (m); returns the row."""
        plan, truth, t = cmd.plan, tick.truth, tick.t
        self.waiting += not np.all(np.isfinite(cmd.pose_measured))
        solved = plan.solved is not None
        if solved:
            self.solve_ms.append((plan.solve_time_s or 0.0) * 1000.0)
            self.failures += not plan.solved
        self.cross.append(abs(tick.cross_track_m))
        self.reversing_cycles += truth[3] < REVERSING_MPS
        self.travelled += math.hypot(truth[0] - self._prev_xy[0], truth[1] - self._prev_xy[1])
        self._prev_xy = (truth[0], truth[1])
        tw = self.tw
        xr, yr, pr = self.path.point(tick.s)
        obs_true = tw.obstacle_states()
        ms = (plan.solve_time_s or 0.0) * 1000.0 if solved else math.nan
        ok = float(plan.solved) if solved else math.nan
        row = [
            t, *truth, *cmd.pose_measured, *cmd.velocity, *tw.disturbance_now(), *cmd.disturbance,
            xr, yr, pr, tick.s, tick.cross_track_m, *cmd.wrench, *cmd.fin_hz, ms, ok,
        ]  # fmt: skip
        for i in range(self.n_obstacles):
            tr = self._track_of(obs_true[i, :2], cmd.tracks)
            est = [*tr[0], *tr[1], tr[2]] if tr is not None else [math.nan] * 5
            row += [*obs_true[i], *est, clearance[i]]
        row += [*tw.arm_positions()]
        self.rows.append(row)
        return row

    def summary(
        self,
        *,
        status: str,
        reached: bool,
        divergence: PhysicsDiverged | None,
        sim_s: float,
        wall_s: float,
        monitor: SafetyMonitor,
        seed: int,
        sensors: dict,
        injected: dict,
        health: Health | None,
        timing: dict[str, float],
    ) -> dict:
        """summary.json (docs/cli.md): ``status`` "completed", "diverged" or "stopped";
        ``divergence`` the PhysicsDiverged that ended the run, or None; ``health`` what the
        autopilot did about faults (None for a controller without one); ``timing`` where the
        wall time went (s: physics_s, solver_s, camera_s, sonar_s, other_s)."""
        tw = self.tw
        has_obstacles = self.n_obstacles > 0
        return {
            "success": bool(reached and monitor.collisions == 0),
            "reached_goal": bool(reached),
            "status": status,
            "diverged_at_s": None if divergence is None else float(divergence.time_s),
            "divergence": None if divergence is None else divergence.reason,
            "collisions": int(monitor.collisions),
            "contacts": int(tw.contact_counts["obstacles"] + tw.contact_counts["walls"]),
            "clearance_m": float(monitor.min_clearance_m) if has_obstacles else None,
            "travelled_m": float(self.travelled),
            "reversing_s": round(self.reversing_cycles * self.ts_s, 6),
            "path_length_m": float(self.path.length),
            "cross_track_m": stats(self.cross, ("mean", "rms", "max")),
            "nmpc_ms": stats(self.solve_ms, ("median", "p95", "max")),
            "nmpc_failures": int(self.failures),
            # Solves whose measured time on this machine exceeded Ts (a machine figure, like
            # nmpc_ms: late only with controller.enforce_wall_deadline).
            "nmpc_overruns": int(getattr(health, "wall_overruns", 0)) if health is not None else None,
            "sim_s": float(sim_s),
            "wall_s": float(wall_s),
            "realtime_factor": float(sim_s / wall_s) if wall_s > 0 else None,
            "timing": {k: float(v) for k, v in timing.items()},
            "seed": int(seed),
            "scenario": tw.scenario.scenario.name,
            "sensors": {**sensors, "control_cycles_without_pose": int(self.waiting)},
            "faults": {
                "injected": injected,
                "autopilot": (
                    {k: v for k, v in health.as_dict().items() if k != "wall_overruns"}
                    if health is not None
                    else None
                ),
            },
        }
