"""Faults at run time (the scenario's ``[faults]`` section), injected between the twin and the
vehicle's software, each from its own generator split from the seed:

- camera (``CameraFaults``): frames lost on the link, frames late (out of order), a blackout
  window, the marker partly covered (rendered camera); applied in twin/run/instruments.py PoseSensing;
- sonar (``SonarFaults``): whole scans lost, clutter echoes, a blind sector, a stuck head;
  applied in twin/run/instruments.py ObstacleSensing, on pings (scanning) or scans (ideal);
- fins (``FinFaults``): a fin stuck at a frequency, thrust lost by a factor; applied to the
  commands the twin's fin actuators get (twin/run/loop.py);
- water (``WaterFaults``): a current step or gust, through Twin.set_current_offset;
- solver (``SolverFaults``): an iteration limit, NaN in the parameters, a solve slower than Ts;
  a ``SolveFault`` per solve, applied by ``FaultyNmpc``, a wrapper around the autopilot's NMPC
  with the NMPC's own interface (the autopilot's fallback and safe stop, which a real vehicle
  needs, handle what comes out).

A fault that is off draws nothing and changes nothing: a scenario without ``[faults]`` runs bit
for bit as before. ``figures()`` gives summary.json's ``faults.injected``: for each fault that
is on, how often it fired.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from controllers.autopilot import AutopilotConfig, NmpcFactory, default_nmpc
from controllers.nmpc import Nmpc, NmpcResult
from twin.rng import component_rng
from twin.scenario import FaultsConfig, Window

# A clutter return: this many adjacent range bins of one ping, each with this many rays, so that
# it passes the detector's min_returns as a small object (a fish, a bubble cloud) does.
CLUTTER_BINS = 3
CLUTTER_MIN_RANGE_M = 0.3


# The simulated time is a sum of time steps: a window's edges hold within this (s).
TIME_EPS_S = 1e-9


def in_window(t: float, window: Window | None, default: bool = False) -> bool:
    """Whether t (s) lies in [from, until); ``default`` when the window is unset."""
    if window is None:
        return default
    return window[0] - TIME_EPS_S <= t < window[1] - TIME_EPS_S


def in_sector(angle_rad: float, sector_deg: tuple[float, float]) -> bool:
    """Whether a head angle (rad, + to port) lies in the sector swept counter-clockwise from
    sector_deg[0] to sector_deg[1] (deg)."""
    a = math.degrees(angle_rad)
    lo, hi = sector_deg
    span = (hi - lo) % 360.0
    return (a - lo) % 360.0 <= span


class CameraFaultInjector:
    """The camera's faults, decided per frame at capture."""

    def __init__(self, cfg: FaultsConfig, seed: int) -> None:
        self.cfg = cfg.camera
        c = self.cfg
        self._drop = component_rng(seed, "faults/camera/drop") if c.drop_probability > 0 else None
        self._spike = (
            component_rng(seed, "faults/camera/latency") if c.latency_spike_probability > 0 else None
        )
        self.dropped = 0
        self.late = 0
        self.blacked_out = 0
        self.occluded = 0

    def lost(self, t: float) -> bool:
        """Whether the frame captured at t (s) never arrives (blackout or dropped); counted."""
        if in_window(t, self.cfg.blackout_window_s):
            self.blacked_out += 1
            return True
        if self._drop is not None and self._drop.random() < self.cfg.drop_probability:
            self.dropped += 1
            return True
        return False

    def extra_delay_s(self) -> float:
        """The extra delay of the next frame that arrives (s): 0 or latency_spike_s; counted."""
        if self._spike is not None and self._spike.random() < self.cfg.latency_spike_probability:
            self.late += 1
            return self.cfg.latency_spike_s
        return 0.0

    def occlusion(self, t: float) -> float:
        """The fraction of the marker covered in the frame captured at t (s); counted."""
        c = self.cfg
        if c.occlusion_fraction > 0.0 and in_window(t, c.occlusion_window_s, default=True):
            self.occluded += 1
            return c.occlusion_fraction
        return 0.0

    def figures(self) -> dict:
        c, out = self.cfg, {}
        if c.drop_probability > 0:
            out["drop"] = {"probability": c.drop_probability, "frames_lost": self.dropped}
        if c.latency_spike_probability > 0:
            out["latency_spike"] = {
                "probability": c.latency_spike_probability,
                "extra_s": c.latency_spike_s,
                "frames_late": self.late,
            }
        if c.blackout_window_s is not None:
            out["blackout"] = {"window_s": list(c.blackout_window_s), "frames_lost": self.blacked_out}
        if c.occlusion_fraction > 0:
            out["occlusion"] = {"fraction": c.occlusion_fraction, "frames_occluded": self.occluded}
        return out


class SonarFaultInjector:
    """The sonar's faults: per scan (lost, clutter) and per ping or detection (blind, stuck)."""

    def __init__(self, cfg: FaultsConfig, seed: int, range_m: float) -> None:
        self.cfg = cfg.sonar
        c = self.cfg
        self.range_m = range_m
        self._miss = component_rng(seed, "faults/sonar/miss") if c.miss_probability > 0 else None
        self._clutter = component_rng(seed, "faults/sonar/clutter") if c.clutter_per_scan > 0 else None
        self.scans_lost = 0
        self.clutter_returns = 0
        self.blind = 0  # pings blanked (scanning) or detections removed (ideal)
        self.stuck = 0  # pings at the stuck angle (scanning) or scans not completed (ideal)
        self.scan_lost = False  # the scan now under way is lost
        self._clutter_at: dict[int, list[float]] = {}  # ping index in the scan -> clutter ranges

    @property
    def any(self) -> bool:
        c = self.cfg
        return bool(
            c.miss_probability > 0
            or c.clutter_per_scan > 0
            or c.blind_sector_deg is not None
            or c.stuck_window_s is not None
        )

    def stuck_at(self, t: float) -> bool:
        return in_window(t, self.cfg.stuck_window_s)

    def _lost(self) -> bool:
        """Whether the scan starting now is lost (one draw); counted."""
        lost = self._miss is not None and self._miss.random() < self.cfg.miss_probability
        self.scans_lost += lost
        return lost

    def new_scan(self, pings_per_scan: int) -> None:
        """A scan starts: is it lost, and where does its clutter go (scanning sonar)."""
        self.scan_lost = self._lost()
        self._clutter_at = {}
        if self._clutter is not None:
            rng = self._clutter
            for _ in range(int(rng.poisson(self.cfg.clutter_per_scan))):
                k = int(rng.integers(pings_per_scan))
                r = float(rng.uniform(CLUTTER_MIN_RANGE_M, self.range_m))
                self._clutter_at.setdefault(k, []).append(r)

    def ping_echoes(
        self,
        index_in_scan: int,
        angle_rad: float,
        ranges_m: np.ndarray,
        strength: np.ndarray,
        bin_m: float,
        rays: int,
    ) -> tuple[np.ndarray, np.ndarray]:
        """A scanning ping's echoes after the faults: none in a lost scan or the blind sector;
        the scan's clutter added at this ping."""
        sector = self.cfg.blind_sector_deg
        if sector is not None and in_sector(angle_rad, sector):
            self.blind += 1
            return ranges_m[:0], strength[:0]
        if self.scan_lost:
            return ranges_m[:0], strength[:0]
        extra = self._clutter_at.pop(index_in_scan, None)
        if not extra:
            return ranges_m, strength
        bins = {int(r / bin_m): int(s) for r, s in zip(ranges_m, strength, strict=True)}
        for r in extra:
            b0 = min(int(r / bin_m), int(self.range_m / bin_m) - CLUTTER_BINS)
            for b in range(b0, b0 + CLUTTER_BINS):
                bins[b] = max(bins.get(b, 0), rays)
            self.clutter_returns += 1
        keys = sorted(bins)
        return (np.array(keys, dtype=float) + 0.5) * bin_m, np.array([bins[b] for b in keys], dtype=np.intp)

    def ideal_scan(
        self,
        t: float,
        vehicle: np.ndarray,
        sonar_offset_m: tuple[float, float],
        found: list[tuple[float, float]],
    ) -> list[tuple[float, float]] | None:
        """An ideal scan's detections (world x, y m) after the faults; None when the scan does not
        complete (stuck head) or is lost."""
        if self.stuck_at(t):
            self.stuck += 1
            return None
        if self._lost():
            return None
        x, y, psi = (float(v) for v in vehicle[:3])
        c, s = math.cos(psi), math.sin(psi)
        hx = x + c * sonar_offset_m[0] - s * sonar_offset_m[1]
        hy = y + s * sonar_offset_m[0] + c * sonar_offset_m[1]
        out = []
        sector = self.cfg.blind_sector_deg
        for ox, oy in found:
            if sector is not None and in_sector(math.atan2(oy - hy, ox - hx) - psi, sector):
                self.blind += 1
                continue
            out.append((ox, oy))
        if self._clutter is not None:
            rng = self._clutter
            for _ in range(int(rng.poisson(self.cfg.clutter_per_scan))):
                b = float(rng.uniform(-math.pi, math.pi))
                r = float(rng.uniform(CLUTTER_MIN_RANGE_M, self.range_m))
                if sector is not None and in_sector(b, sector):
                    continue
                out.append((hx + r * math.cos(psi + b), hy + r * math.sin(psi + b)))
                self.clutter_returns += 1
        return out

    def figures(self) -> dict:
        c, out = self.cfg, {}
        if c.miss_probability > 0:
            out["missed_scans"] = {"probability": c.miss_probability, "scans_lost": self.scans_lost}
        if c.clutter_per_scan > 0:
            out["clutter"] = {"per_scan": c.clutter_per_scan, "false_returns": self.clutter_returns}
        if c.blind_sector_deg is not None:
            out["blind_sector"] = {"sector_deg": list(c.blind_sector_deg), "blanked": self.blind}
        if c.stuck_window_s is not None:
            out["stuck_head"] = {"window_s": list(c.stuck_window_s), "stuck": self.stuck}
        return out


class ActuatorFaults:
    """The fins' and the water's faults, applied at their window edges and to every command."""

    def __init__(self, cfg: FaultsConfig) -> None:
        self.fins, self.water = cfg.fins, cfg.water
        self.stuck_s = 0.0
        self.loss_s = 0.0
        self.current_s = 0.0
        self._t_last: float | None = None
        self._current_on = False

    @property
    def any(self) -> bool:
        return (
            self.fins.stuck_fin != "none" or self.fins.thrust_gain < 1.0 or any(self.water.current_step_mps)
        )

    def edges(self) -> list[float]:
        """The times (s) at which the actuator faults change."""
        out = []
        if self.fins.stuck_fin != "none":
            out.append(self.fins.stuck_from_s)
        if self.fins.thrust_gain < 1.0:
            out.append(self.fins.thrust_loss_from_s)
        if any(self.water.current_step_mps):
            out += [v for v in self.water.current_step_window_s if math.isfinite(v)]
        return sorted(out)

    def fin_command(self, t: float, left_hz: float, right_hz: float, max_hz: float) -> tuple[float, float]:
        """What the fins do at t (s) when commanded (left, right) Hz: clipped, the stuck fin at
        its frequency, both times the thrust gain (thrust is gain x frequency: the same)."""
        f = self.fins
        left, right = (min(max(v, -max_hz), max_hz) for v in (left_hz, right_hz))
        if f.stuck_fin != "none" and t >= f.stuck_from_s:
            if f.stuck_fin == "left":
                left = f.stuck_hz
            else:
                right = f.stuck_hz
        if f.thrust_gain < 1.0 and t >= f.thrust_loss_from_s:
            left, right = left * f.thrust_gain, right * f.thrust_gain
        return left, right

    def current(self, t: float) -> tuple[float, float] | None:
        """The current offset (vx, vy) m/s at t when it changes, else None."""
        w = self.water
        on = any(w.current_step_mps) and in_window(t, w.current_step_window_s)
        if on == self._current_on:
            return None
        self._current_on = on
        return w.current_step_mps if on else (0.0, 0.0)

    def account(self, t: float) -> None:
        """Add the time since the last call (s) to each active fault's duration (called at every
        control cycle and at the end of the run)."""
        t0, self._t_last = self._t_last, t
        if t0 is None:
            return
        f, w = self.fins, self.water

        def active(start: float, end: float = math.inf) -> float:
            return max(0.0, min(t, end) - max(t0, start))

        if f.stuck_fin != "none":
            self.stuck_s += active(f.stuck_from_s)
        if f.thrust_gain < 1.0:
            self.loss_s += active(f.thrust_loss_from_s)
        if any(w.current_step_mps):
            self.current_s += active(*w.current_step_window_s)

    def figures(self) -> dict:
        """{"fins": {...}, "water": {...}}: the faults that are on in each group."""
        f, w, fins, water = self.fins, self.water, {}, {}
        if f.stuck_fin != "none":
            fins["fin_stuck"] = {
                "fin": f.stuck_fin,
                "hz": f.stuck_hz,
                "from_s": f.stuck_from_s,
                "active_s": round(self.stuck_s, 6),
            }
        if f.thrust_gain < 1.0:
            fins["thrust_loss"] = {
                "gain": f.thrust_gain,
                "from_s": f.thrust_loss_from_s,
                "active_s": round(self.loss_s, 6),
            }
        if any(w.current_step_mps):
            water["current_step"] = {
                "mps": list(w.current_step_mps),
                "window_s": list(w.current_step_window_s),
                "active_s": round(self.current_s, 6),
            }
        return {"fins": fins, "water": water}


@dataclass(frozen=True)
class SolveFault:
    """A fault of one NMPC solve on the vehicle's computer: ``limited``: the solve is cut at the
    injected iteration limit; ``nan``: a NaN reaches the solve's parameters (the state
    estimate); ``solve_s``: the solve takes this long (s), past the deadline Ts; None: as long
    as it takes."""

    limited: bool = False
    nan: bool = False
    solve_s: float | None = None


class SolverFaultInjector:
    """The NMPC's faults, one ``SolveFault`` per solve (``FaultyNmpc`` asks before each)."""

    def __init__(self, cfg: FaultsConfig, seed: int) -> None:
        self.cfg = cfg.solver
        c = self.cfg
        self.max_iter = c.max_iter  # the autopilot builds its limited solver from this
        self._nan = component_rng(seed, "faults/solver/nan") if c.nan_probability > 0 else None
        self._slow = component_rng(seed, "faults/solver/slow") if c.slow_probability > 0 else None
        self.limited = 0
        self.nans = 0
        self.slow = 0

    @property
    def any(self) -> bool:
        c = self.cfg
        return c.max_iter is not None or c.nan_probability > 0 or c.slow_probability > 0

    def __call__(self, t: float) -> SolveFault:
        c = self.cfg
        limited = c.max_iter is not None and in_window(t, c.max_iter_window_s, default=True)
        nan = self._nan is not None and self._nan.random() < c.nan_probability
        slow = self._slow is not None and self._slow.random() < c.slow_probability
        self.limited += limited
        self.nans += nan
        self.slow += slow
        return SolveFault(limited, nan, c.slow_solve_s if slow else None)

    def figures(self) -> dict:
        c, out = self.cfg, {}
        if c.max_iter is not None:
            out["iteration_limit"] = {"max_iter": c.max_iter, "solves_limited": self.limited}
        if c.nan_probability > 0:
            out["nan_parameters"] = {"probability": c.nan_probability, "solves": self.nans}
        if c.slow_probability > 0:
            out["slow_solve"] = {
                "probability": c.slow_probability,
                "solve_s": c.slow_solve_s,
                "solves": self.slow,
            }
        return out


class FaultyNmpc:
    """An NMPC with the scenario's solver faults, behind the NMPC's own interface (``reset``,
    ``solve``, ``warm_start``): the autopilot's planner solves with it as with the NMPC itself,
    and its fallback and safe stop handle what comes out.

    Before each solve the injector draws the solve's fault at the vehicle's time ``clock()``
    (s): an iteration-limited solve runs on a copy of the NMPC built with that limit, from the
    same warm start; a NaN reaches the state estimate; a slow solve reports ``slow_solve_s`` as
    its time on the vehicle's computer (``NmpcResult.computer_time_s``).
    """

    def __init__(self, nmpc: Nmpc, injector: SolverFaultInjector, clock: Callable[[], float]) -> None:
        self.inner = nmpc
        self.injector = injector
        self.clock = clock
        limit = injector.max_iter
        # The solver a limited solve uses: the same problem, cut at the injected iteration limit.
        self._limited = Nmpc(replace(nmpc.cfg, max_iter=int(limit)), nmpc.model, nmpc.fins) if limit else None

    @property
    def warm_start(self) -> np.ndarray:
        """The NMPC's warm start (see controllers.nmpc.Nmpc)."""
        return self.inner.warm_start

    @warm_start.setter
    def warm_start(self, z: np.ndarray) -> None:
        self.inner.warm_start = z

    def reset(self) -> None:
        """Forget the warm start."""
        self.inner.reset()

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
    ) -> NmpcResult:
        """One solve with this cycle's fault (controllers.nmpc.Nmpc.solve's arguments)."""
        fault = self.injector(self.clock())
        nmpc = self.inner
        if fault.limited and self._limited is not None:
            nmpc = self._limited
            nmpc.warm_start = self.inner.warm_start  # the same warm start, cut at the limit
        if fault.nan:
            x0 = x0.copy()
            x0[0] = math.nan
        res = nmpc.solve(x0, d_hat, u_prev, xref, obstacles_now, obstacles_pred, r_th, use_prior)
        if nmpc is not self.inner:
            self.inner.warm_start = nmpc.warm_start
        if fault.solve_s is not None:
            res = replace(res, computer_time_s=fault.solve_s)
        return res


def faulty_nmpc(
    injector: SolverFaultInjector, clock: Callable[[], float], base: NmpcFactory | None = None
) -> NmpcFactory | None:
    """What builds the autopilot's NMPC with the injector's faults (``base``, default
    :func:`controllers.autopilot.default_nmpc`, when it injects none: the autopilot's own NMPC,
    untouched). ``clock()`` gives the vehicle's time at each solve."""
    if not injector.any:
        return base

    def make(config: AutopilotConfig) -> FaultyNmpc:
        return FaultyNmpc((base or default_nmpc)(config), injector, clock)

    return make
